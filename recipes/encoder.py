"""Encoder pre-training — the shared ViT learnt by masked autoencoding on the ``base`` suite's RGB frames.

Comes before stage 0: the pre-trained RGB policy is then trained on top of this ViT, frozen
(``model.vit.weights=<out_dir>/vit.safetensors``), and every later stage keeps it frozen, so RGB and
depth go through the same *trained* encoder, as CLIP's does in the paper. Frames of the episodes that
the policy's recipes hold out (``split_episodes`` with the same fraction and seed) are held out here
too, so the policy's validation never scores frames its encoder was trained on.

    di2 collect --suite base --demos 50 --size 64 --layout zstd --out runs/data/base50
    di2 train encoder datasets=[runs/data/base50] out_dir=runs/encoder
    di2 train pretrain datasets=[runs/data/base50] model.vit.weights=runs/encoder/vit.safetensors
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, ClassVar, Literal

import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from di2_trl import keys
from di2_trl.checkpoint import read_tensor_file, write_tensor_file
from di2_trl.config import Config, ConfigError, load_yaml, save_yaml
from di2_trl.data.storage import open_dataset
from di2_trl.data.transforms import shift_images
from di2_trl.data.windows import split_episodes
from di2_trl.io import atomic_write_json, read_json
from di2_trl.modules.config import PreprocessConfig, ViTConfig
from di2_trl.modules.depth_preprocess import RGBNormalize
from di2_trl.modules.mae import MAEConfig, MAELoss
from di2_trl.modules.vit import ENCODER_RECORD, ViT
from di2_trl.recipes.common import check_schedule_keys
from di2_trl.recipes.train_stage import train_loop
from di2_trl.resources import set_torch_threads
from di2_trl.train import TrainConfig
from di2_trl.train.config import OptimConfig, resolve_device
from di2_trl.train.distributed import DistInfo
from di2_trl.train.logging import make_logger
from di2_trl.train.loop import RunState, make_optimizer, make_scheduler
from di2_trl.train.rundir import own_run_dir

STAGE = "encoder"
VIT_FILE = "vit.safetensors"  # what `model.vit.weights` points to
RECORD = ENCODER_RECORD  # the ViT's config, checksums, data and result
RECORD_FORMAT = "di2-encoder/1"
LOAD_BLOCK = 4096  # dataset rows read at once by load_frames
STEP_FILE, STEP_RECORD = "mae.safetensors", "mae.json"  # a step checkpoint's ViT + decoder, its checksums
CONFIG = Path(__file__).parent / "configs" / "encoder.yaml"


def _vit_default() -> ViTConfig:  # the shipped policy's ViT (recipes/configs/pretrain.yaml)
    return ViTConfig(image_size=64, patch=8, width=64, depth=2, heads=2, freeze=False)


def _train_default() -> TrainConfig:
    return TrainConfig(steps=6000, batch_size=128, ckpt_every=500, val_every=500,
                       optim=OptimConfig(lr=1e-3, weight_decay=0.05, betas=(0.9, 0.95), schedule="cosine",
                                         warmup_steps=200))


@dataclasses.dataclass
class EncoderConfig(Config):
    """One masked-autoencoder run. Saved as ``run.yaml`` beside its checkpoints and its ``vit.safetensors``."""

    BOUNDS: ClassVar[dict[str, str]] = {"frame_stride": "[1, inf)", "random_shift": "[0, inf)",
                                        "val_fraction": "[0, 1)"}
    stage: Literal["encoder"] = "encoder"
    datasets: list[str] = dataclasses.field(default_factory=list)
    out_dir: str = "runs/encoder"
    vit: ViTConfig = dataclasses.field(default_factory=_vit_default)
    mae: MAEConfig = dataclasses.field(default_factory=MAEConfig)
    preprocess: PreprocessConfig = dataclasses.field(default_factory=PreprocessConfig)
    cameras: list[str] = dataclasses.field(default_factory=list)  # [] = every camera of the data
    frame_stride: int = 2  # every k-th step of an episode (neighbouring frames are near copies)
    random_shift: int = 4  # px, every image moved by up to this much (edges repeated), as in the policy
    val_fraction: float = 0.1  # = window.val_fraction of the policy's recipes: the same held-out episodes
    split_seed: int = 0  # = window.split_seed
    train: TrainConfig = dataclasses.field(default_factory=_train_default)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.vit.freeze:
            raise ConfigError("vit.freeze=true: the encoder stage trains the ViT (set vit.freeze=false)")
        check_schedule_keys(self.train)
        if self.train.ema_decay:
            # its loop (recipes/encoder.py) keeps no weight average: the key would do nothing
            raise ConfigError(f"train.ema_decay = {self.train.ema_decay}: the encoder stage keeps no weight average "
                              "(set train.ema_decay=0)")


@dataclasses.dataclass
class Frames:
    """The RGB frames of every camera, uint8 [M, 3, S, S], of the training and the held-out episodes."""

    train: torch.Tensor
    val: torch.Tensor
    record: dict[str, Any]


def load_frames(cfg: EncoderConfig) -> Frames:
    """Every ``frame_stride``-th RGB frame of each dataset's episodes, split as the policy's recipes split them."""
    if not cfg.datasets:
        raise ConfigError("datasets: no dataset directory given (datasets=[DIR, ...]); collect one with `di2 collect`")
    parts: dict[str, list[torch.Tensor]] = {"train": [], "val": []}
    record: dict[str, Any] = {"datasets": []}
    for root in cfg.datasets:
        if not Path(root).is_dir():
            raise FileNotFoundError(f"datasets: dataset directory not found: {root}")
        ds = open_dataset(root, verify="auto")
        cams = cfg.cameras or ds.cameras
        unknown = sorted(set(cams) - set(ds.cameras))
        if unknown:
            raise ConfigError(f"cameras: {unknown} are not cameras of {root} (it has {ds.cameras})")
        starts, lengths = ds.episode_bounds()
        train_eps, val_eps = split_episodes(ds, cfg.val_fraction, cfg.split_seed)
        # which rows go where (-1: skipped), then one pass in large blocks: each compressed chunk is decoded once
        split = torch.full((ds.num_steps,), -1, dtype=torch.int8)
        for code, eps in ((0, train_eps), (1, val_eps)):
            for e in eps:
                split[int(starts[e]): int(starts[e] + lengths[e]): cfg.frame_stride] = code
        for lo in tqdm(range(0, ds.num_steps, LOAD_BLOCK), desc=f"frames {Path(root).name}", unit="block",
                       leave=False):
            block = split[lo: lo + LOAD_BLOCK]
            if (block < 0).all():
                continue
            td = ds.rows(slice(lo, lo + len(block)), [keys.rgb(c) for c in cams])
            for code, name in ((0, "train"), (1, "val")):
                rows = (block == code).nonzero().flatten()
                parts[name] += [td.get(keys.rgb(c))[rows] for c in cams]  # a copy (advanced indexing)
        record["datasets"].append({"path": str(root), "manifest_sha256": _manifest_sha(ds.root),
                                   "cameras": cams, "train_episodes": len(train_eps), "val_episodes": len(val_eps)})
    train = torch.cat(parts["train"])
    val = torch.cat(parts["val"]) if parts["val"] else train[:0]
    record.update(train_frames=len(train), val_frames=len(val))
    return Frames(train, val, record)


def _manifest_sha(root: Path) -> str:
    from di2_trl.data.manifest import MANIFEST
    from di2_trl.io import sha256_file

    return sha256_file(root / MANIFEST)


class Batches:
    """Random batches of normalised frames; the draws use torch's global RNG (saved by step checkpoints)."""

    def __init__(self, frames: torch.Tensor, cfg: EncoderConfig, device: torch.device) -> None:
        self.frames, self.cfg, self.device = frames, cfg, device
        self.norm = RGBNormalize(cfg.preprocess, cfg.vit.image_size).to(device)

    def batch(self, index: torch.Tensor, shift: bool) -> TensorDict:
        x = self.frames[index]
        pad = self.cfg.random_shift
        if shift and pad:
            dx, dy = torch.randint(0, 2 * pad + 1, (2, len(x)))
            x = shift_images(x, dx, dy, pad)
        return TensorDict({"image": self.norm(x.to(self.device))}, [len(x)])

    def sample(self) -> TensorDict:
        return self.batch(torch.randint(len(self.frames), (self.cfg.train.batch_size,)), shift=True)

    def fixed(self, n: int) -> list[TensorDict]:
        """``n`` batches spread evenly over the frames, unshifted: the same held-out images every time."""
        if not len(self.frames):
            return []
        idx = torch.linspace(0, len(self.frames) - 1, n * self.cfg.train.batch_size).long()
        return [self.batch(chunk, shift=False) for chunk in idx.chunk(n)]


def validate(loss: MAELoss, batches: list[TensorDict]) -> dict[str, float]:
    """The mean held-out loss, with the masks drawn from a fixed seed (the RNG stream is left as it was)."""
    if not batches:
        return {}
    loss.eval()
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        value = sum(float(loss(b)["loss_mae"]) for b in batches) / len(batches)
    loss.train()
    return {"val/loss": value}


def save_vit(out: Path, vit: ViT, cfg: EncoderConfig, summary: dict[str, Any], frames: Frames) -> Path:
    """``<out>/vit.safetensors`` (loadable as ``model.vit.weights``) and ``<out>/encoder.json`` beside it."""
    state = {k: v.detach().cpu().contiguous() for k, v in vit.state_dict().items()}
    sums = write_tensor_file(out / VIT_FILE, state, {"format": RECORD_FORMAT})
    atomic_write_json(out / RECORD, {"format": RECORD_FORMAT, "file": VIT_FILE, **sums,
                                     "vit": cfg.vit.replace(freeze=True).to_dict(), "objective": "mae",
                                     "mae": cfg.mae.to_dict(), "data": frames.record, "summary": summary})
    return out / VIT_FILE


def main(cfg: EncoderConfig, resume: bool = False, overwrite: bool = False) -> Path:
    """Train the ViT by masked autoencoding; returns ``<out_dir>/vit.safetensors``."""
    set_torch_threads(cfg.train.num_threads)  # 0: one per free core (di2_trl.resources.torch_threads)
    dist = DistInfo()
    out = Path(cfg.out_dir)
    with own_run_dir(cfg.out_dir, resume=resume, overwrite=overwrite, is_main=True):
        device = resolve_device(cfg.train.device)
        # data: RGB frames of the training episodes (the policy's held-out episodes validate)
        frames = load_frames(cfg)
        train, val = Batches(frames.train, cfg, device), Batches(frames.val, cfg, device)
        # model: the ViT (trainable) and MAE's decoder, owned by the loss
        torch.manual_seed(cfg.train.seed)
        vit = ViT(cfg.vit)
        loss = MAELoss(vit, cfg.mae).to(device)
        params = [p for p in loss.parameters() if p.requires_grad]
        optimizer = make_optimizer(params, cfg.train)
        scheduler = make_scheduler(optimizer, cfg.train)

        def save_model(d: Path) -> None:  # the ViT and the decoder, with their checksums
            sums = write_tensor_file(d / STEP_FILE, {k: v.detach().cpu() for k, v in loss.state_dict().items()})
            atomic_write_json(d / STEP_RECORD, sums)
            save_yaml(cfg, d / "run.yaml")

        def load_model(d: Path) -> None:
            sums = read_json(d / STEP_RECORD, "encoder step checkpoint record")
            loss.load_state_dict(read_tensor_file(d / STEP_FILE, sums, recorded_in=d / STEP_RECORD,
                                                  what="encoder step checkpoint"))

        if resume and (out / "run.yaml").is_file():
            diff = [d for d in load_yaml(EncoderConfig, out / "run.yaml").diff(cfg)
                    if not d.startswith(("train.steps", "train.ckpt_every", "train.val_every", "train.log_every"))]
            if diff:
                raise ConfigError(f"{out / 'run.yaml'}: --resume with another config:\n  " + "\n  ".join(diff))
        out.mkdir(parents=True, exist_ok=True)
        save_yaml(cfg, out / "run.yaml")
        run = RunState(out, optimizer, scheduler, save_model, load_model, dist, cfg.train.keep_checkpoints)

        # --- the loop (the stages' one loop): sample, mask, reconstruct, step; validated on fixed masks --------
        val_batches = val.fixed(cfg.train.val_batches)
        logger = make_logger(cfg.train.logger, out / "logs", STAGE)
        summary, _ = train_loop(run, loss, params, train.sample, lambda: val_batches, cfg.train, STAGE, dist, logger,
                                resume=resume, evaluate=lambda: validate(loss, val_batches))
        return save_vit(out, vit, cfg, summary, frames)


def load_config(path: str | Path | None, overrides: list[str]) -> EncoderConfig:
    return load_yaml(EncoderConfig, path or CONFIG, overrides)
