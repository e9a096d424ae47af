"""What every recipe shares: the run config, data (window replay buffers over datasets on disk, the
frozen-feature cache), model initialisation from a checkpoint, and the checkpoint format of a run.

A recipe is ``main(cfg, resume) -> Path``: it calls :func:`run_stage` with its stage; this module
does the rest so the recipe files stay short and readable.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import torch
from safetensors.torch import load_file, save_file
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs.transforms import Transform

import di2_trl
from di2_trl import keys
from di2_trl.checkpoint import HEADER, WEIGHTS, read_header, save_checkpoint
from di2_trl.config import Config, ConfigError, load_yaml, save_yaml
from di2_trl.data.windows import WindowConfig, WindowReplayBuffer, make_window_buffer, split_episodes
from di2_trl.io import atomic_dir, read_json
from di2_trl.modules.config import ModelConfig
from di2_trl.policies import VARIANTS, PolicyChains, build_policy, set_trainable, stage_modules
from di2_trl.train import TrainConfig, Trainer
from di2_trl.train.distributed import DistInfo, barrier, init_distributed

Stage = Literal["pretrain", "warmup", "align", "codebook", "finetune", "baseline"]
STAGES: tuple[str, ...] = ("pretrain", "warmup", "align", "codebook", "finetune", "baseline")
CONFIG_DIR = Path(__file__).parent / "configs"
ASSETS = Path(di2_trl.__file__).resolve().parent / "assets"
SHIPPED = "shipped"  # init_from value naming the packaged pre-trained RGB policy
SHIPPED_DIR = ASSETS / "pretrained_rgb"
MODEL_DIR = "model"  # <out_dir>/model: the run's final checkpoint, what the next stage starts from
RUN_YAML = "run.yaml"  # the full RunConfig, beside every checkpoint
LOSS_STATE = "loss_state.safetensors"  # parameters owned by the loss (CRD projections), for resume

DI2_VARIANTS = ("di2", "di2_mlp", "di2_no_dac", "di2_gt")
BASELINE_VARIANTS = ("rgb", "rgbd", "data_aug", "mm_prompt", "cmkd", "crd")


@dataclasses.dataclass
class LossConfig(Config):
    pose_loss: Literal["huber", "mse"] = "huber"  # release: Huber; paper: MSE
    gripper_weight: float = 0.01
    kd_weight: float = 1.0  # CMKD: weight of MSE(rgb tokens, depth tokens)
    crd_weight: float = 1.0  # CRD: weight of the InfoNCE term
    crd_temperature: float = 0.07


@dataclasses.dataclass
class RunConfig(Config):
    """One training run of one stage. Saved as ``run.yaml`` beside every checkpoint."""

    stage: Stage = "pretrain"
    variant: str = "rgb"
    datasets: list[str] = dataclasses.field(default_factory=list)  # dataset directories
    window: WindowConfig = dataclasses.field(default_factory=WindowConfig)
    # used as is when init_from is empty; otherwise the init checkpoint's config + model_overrides
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    model_overrides: list[str] = dataclasses.field(default_factory=list)  # "codebook.num_codes=64", ...
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    loss: LossConfig = dataclasses.field(default_factory=LossConfig)
    # checkpoint (dir with checkpoint.json, or a run dir) to start from; "shipped" = the packaged
    # pre-trained RGB policy; "" = random init (pretraining)
    init_from: str = SHIPPED
    teacher_from: str = ""  # cmkd / crd: checkpoint whose trained depth branch is the teacher (a warmup run)
    use_cache: bool = True  # read frozen-ViT features from the dataset's cache (built on first use)
    cache_batch_size: int = 64
    out_dir: str = "runs/train"

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant '{self.variant}' is not one of {sorted(VARIANTS)}")
        if self.stage in ("warmup", "align", "codebook", "finetune") and self.variant not in DI2_VARIANTS:
            raise ValueError(f"stage '{self.stage}' is a DI² stage: variant must be one of {list(DI2_VARIANTS)}, "
                             f"got '{self.variant}' (baselines use stage 'baseline')")
        if self.stage == "baseline" and self.variant not in BASELINE_VARIANTS:
            raise ValueError(f"stage 'baseline' trains one of {list(BASELINE_VARIANTS)}, got '{self.variant}'")
        if self.stage == "pretrain" and self.variant != "rgb":
            raise ValueError(f"stage 'pretrain' trains the RGB policy: variant must be 'rgb', got '{self.variant}'")


def load_run_config(path: str | Path | None, overrides: list[str] | tuple[str, ...] = (),
                    stage: str | None = None) -> RunConfig:
    """``path`` (default: the stage's packaged YAML) + ``key=value`` overrides. The stage given on the
    command line wins over the file's."""
    if path is None:
        if stage is None:
            raise ConfigError("no config file and no stage given")
        path = default_config_path(stage)
    over = list(overrides)
    if stage is not None:
        over = [f"stage={stage}", *over]
    return load_yaml(RunConfig, path, over)


def default_config_path(stage: str) -> Path:
    path = CONFIG_DIR / f"{stage}.yaml"
    if not path.is_file():
        have = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))
        raise ConfigError(f"no packaged config for '{stage}' ({path}); packaged: {have}")
    return path


# ------------------------------------------------------------------------------------ checkpoints
def resolve_checkpoint(spec: str, what: str = "init_from") -> Path:
    """A checkpoint directory from ``spec``: "shipped", a checkpoint dir, or a run dir (its model/)."""
    path = SHIPPED_DIR if spec == SHIPPED else Path(spec)
    for cand in (path, path / MODEL_DIR):
        if (cand / HEADER).is_file():
            return cand
    if (path / "checkpoints" / "latest.json").is_file():
        latest = read_json(path / "checkpoints" / "latest.json", "checkpoint pointer")
        return path / "checkpoints" / latest["path"]
    hint = " (the shipped policy is missing: see di2_trl/assets/pretrained_rgb/MODEL_CARD.md)" * (spec == SHIPPED)
    raise FileNotFoundError(f"{what} = '{spec}': no checkpoint at {path} (no {HEADER} there nor in {path / MODEL_DIR})"
                            f"{hint}")


def read_state(ckpt: Path) -> dict[str, torch.Tensor]:
    f = ckpt / WEIGHTS
    if not f.is_file():
        raise FileNotFoundError(f"checkpoint weights not found: {f}")
    return load_file(str(f))


def effective_model_config(cfg: RunConfig) -> ModelConfig:
    if not cfg.init_from:
        return cfg.model.with_overrides(cfg.model_overrides, source="model_overrides")
    header = read_header(resolve_checkpoint(cfg.init_from))
    base = ModelConfig.from_dict(header["config"], source=f"{cfg.init_from}/{HEADER}")
    return base.with_overrides(cfg.model_overrides, source="model_overrides")


def init_weights(chains: PolicyChains, ckpt: Path, vit: nn.Module | None, *, only: set[str] | None = None) -> list[str]:
    """Copy the checkpoint's weights into every module of ``chains`` it has (``only``: these modules).
    A stage adds modules (a depth perceiver, the DCM, the codebook): those start fresh. A module present
    in both must match exactly. Returns the names of the modules loaded."""
    state = read_state(ckpt)
    own = chains.modules.state_dict()
    loaded: set[str] = set()
    take: dict[str, torch.Tensor] = {}
    for k, v in state.items():
        mod = k.split(".", 1)[0]
        if mod == "vit" or (only is not None and mod not in only) or mod not in chains.modules:
            continue
        if k not in own:
            if k == "visual.prompts":  # an MM-Prompt checkpoint into a variant without prompts
                continue
            raise ValueError(f"{ckpt}: tensor '{k}' has no counterpart in variant '{chains.variant}'")
        if k == "visual.slot_embed" and v.shape[0] < own[k].shape[0] and v.shape[1:] == own[k].shape[1:]:
            # an RGB policy into an RGB-D one: slots are ordered rgb/<cam>... then depth/<cam>..., so the
            # checkpoint's rows are the RGB slots; the depth slots keep their fresh init
            v = torch.cat([v, own[k][v.shape[0]:]])
        if own[k].shape != v.shape:
            raise ValueError(f"{ckpt}: '{k}' is {list(v.shape)} in the checkpoint, {list(own[k].shape)} in the model "
                             "(model config differs from the checkpoint's)")
        take[k] = v
        loaded.add(mod)
    for mod in loaded:
        missing = [k for k in own if k.startswith(mod + ".") and k not in take and k != "visual.prompts"]
        if missing:
            raise ValueError(f"{ckpt}: module '{mod}' is incomplete in the checkpoint (missing {missing[:5]})")
    chains.modules.load_state_dict(take, strict=False)
    if vit is not None:
        vstate = {k.split(".", 1)[1]: v for k, v in state.items() if k.startswith("vit.")}
        if vstate:
            vit.load_state_dict(vstate)
    return sorted(loaded)


def full_chains(chains: PolicyChains, vit: nn.Module) -> PolicyChains:
    """The chains as saved: cache-fed training chains plus the frozen ViT, so a checkpoint runs on images."""
    if "vit" in chains.modules:
        return chains
    mods = nn.ModuleDict({"vit": vit, **dict(chains.modules.items())})
    return dataclasses.replace(chains, modules=mods, from_cache=False)


# ------------------------------------------------------------------------------------------ data
class FeaturesToFloat(Transform):
    """The cache stores fp16; the modules compute in fp32."""

    def __init__(self) -> None:
        super().__init__(in_keys=[], out_keys=[])

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        feats = td.get(keys.FEATURES, None)
        if feats is not None:
            td.set(keys.FEATURES, feats.apply(lambda t: t.float() if t.is_floating_point() else t))
        return td

    _call = forward


@dataclasses.dataclass
class RunData:
    dataset: Any  # di2_trl.data.storage.Dataset
    train: WindowReplayBuffer
    val: WindowReplayBuffer | None
    env: dict[str, Any]


def open_run_dataset(cfg: RunConfig, dist: DistInfo) -> Any:
    from di2_trl.data.combine import combine_datasets
    from di2_trl.data.storage import open_dataset

    if not cfg.datasets:
        raise ConfigError("datasets: no dataset directory given (datasets=[DIR, ...]); collect one with `di2 collect`")
    for d in cfg.datasets:
        if not Path(d).is_dir():
            raise FileNotFoundError(f"datasets: dataset directory not found: {d}")
    if len(cfg.datasets) == 1:
        return open_dataset(cfg.datasets[0], verify="size")
    # several suites: one combined dataset, made once beside the run
    out = Path(cfg.out_dir) / "combined_data"
    if dist.is_main and not (out / "manifest.json").is_file():
        combine_datasets(cfg.datasets, out)
    barrier(dist)
    return open_dataset(out, verify="size")


def feature_cache(ds: Any, model_cfg: ModelConfig, vit: nn.Module, dist: DistInfo, batch_size: int,
                  depth: bool = True) -> TensorDictBase:
    """The dataset's frozen-ViT features for this ViT, built by rank 0 on first use."""
    from di2_trl.data.cache import build_feature_cache, load_feature_cache
    from di2_trl.policies import build_vit_encoder

    # pre-training reads RGB only; every later stage shares one RGB-D cache per dataset
    encoder = build_vit_encoder(model_cfg, depth=depth, vit=vit)
    if dist.is_main:
        build_feature_cache(ds, encoder, batch_size=batch_size)
    barrier(dist)
    return load_feature_cache(ds, encoder)


def make_data(cfg: RunConfig, ds: Any, features: TensorDictBase | None, dist: DistInfo) -> RunData:
    # the train config's batch size is the one that counts; each rank draws its own windows
    wcfg = cfg.window.replace(batch_size=cfg.train.batch_size, sample_seed=cfg.window.sample_seed + 1000 * dist.rank)
    train_eps, val_eps = split_episodes(ds, wcfg.val_fraction, wcfg.split_seed)
    extra = [FeaturesToFloat()] if features is not None else []
    tr = make_window_buffer(ds, train_eps, wcfg, features=features, extra_transforms=extra)
    va = (make_window_buffer(ds, val_eps, wcfg, features=features, shuffle=False, extra_transforms=extra)
          if val_eps else None)
    return RunData(ds, tr, va, dict(ds.manifest.get("env") or {}))


def val_batches(data: RunData, n: int) -> Iterator[TensorDictBase]:
    if data.val is None:
        return iter(())
    sampler = data.val.sampler
    sampler.load_state_dict({**sampler.state_dict(), "cursor": 0})  # the same held-out windows every time

    def gen() -> Iterator[TensorDictBase]:
        for _ in range(min(n, max(1, -(-sampler.num_windows // data.val.windows_per_batch)))):
            yield data.val.sample()

    return gen()


# ------------------------------------------------------------------------------------------ model
def chains_variant(cfg: RunConfig) -> str:
    """The variant whose training chain a stage runs. Warm-up trains on RGB + *real* depth tokens
    (METHOD.md), which is the rgbd chain over the same modules (the di2 chain quantises the depth
    tokens with a codebook that is not trained yet)."""
    return "rgbd" if cfg.stage == "warmup" else cfg.variant


class StageLoss(nn.Module):
    """The stage's loss; ``train()``/``eval()`` reach the policy (which the TorchRL loss does not own)
    and keep the frozen modules in eval mode (no dropout, no codebook updates)."""

    def __init__(self, loss: nn.Module, chains: PolicyChains, stage: str) -> None:
        super().__init__()
        self.loss = loss
        self._chains = [chains]
        self.trainable = stage_modules(chains, stage)

    def train(self, mode: bool = True) -> StageLoss:
        super().train(mode)
        chains = self._chains[0]
        chains.train.train(mode)
        for name, mod in chains.modules.items():
            if name not in self.trainable:
                mod.eval()
        return self

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        return self.loss(td)


def make_stage_loss(cfg: RunConfig, chains: PolicyChains) -> StageLoss:
    from di2_trl.objectives import make_loss

    kw: dict[str, Any] = {}
    if cfg.stage not in ("align", "codebook"):
        kw = {"pose_loss": cfg.loss.pose_loss, "gripper_weight": cfg.loss.gripper_weight}
        if chains.variant == "cmkd":
            kw["weight"] = cfg.loss.kd_weight
        if chains.variant == "crd":
            kw |= {"weight": cfg.loss.crd_weight, "temperature": cfg.loss.crd_temperature}
    return StageLoss(make_loss(chains.variant, cfg.stage, chains, **kw), chains, cfg.stage)


def check_config(cfg: RunConfig, model_cfg: ModelConfig) -> None:
    if cfg.window.window != model_cfg.head.window:
        raise ConfigError(f"window.window = {cfg.window.window} but the policy's history is "
                          f"model.head.window = {model_cfg.head.window}; they must be equal")
    if cfg.window.pad >= cfg.window.window:
        # a window would be padding only: no frame to learn from (and NaN in CRD's contrastive term)
        raise ConfigError(f"window.pad = {cfg.window.pad} must be < window.window = {cfg.window.window}")
    if cfg.use_cache and not model_cfg.vit.freeze:
        raise ConfigError("use_cache=true needs a frozen ViT (model.vit.freeze=true); "
                          "set use_cache=false to train the ViT on images")
    if cfg.variant in ("cmkd", "crd") and not cfg.teacher_from:
        raise ConfigError(f"variant '{cfg.variant}' distils from a trained depth branch: set teacher_from to a "
                          "warm-up run (e.g. teacher_from=runs/di2/warmup)")


# ------------------------------------------------------------------------------------------- run
RESUME_MAY_CHANGE = ("train.steps", "train.ckpt_every", "train.val_every", "train.log_every", "train.logger",
                     "train.keep_checkpoints", "cache_batch_size")


def check_resume_config(cfg: RunConfig, out: Path, resume: bool) -> None:
    """Resuming continues the same run: only the length and the bookkeeping may change."""
    saved = out / RUN_YAML
    if not (resume and saved.is_file()):
        return
    old = load_yaml(RunConfig, saved)
    diff = [d for d in old.diff(cfg) if not d.startswith(RESUME_MAY_CHANGE)]
    if diff:
        raise ConfigError(f"{saved}: --resume with another config than the run's:\n  " + "\n  ".join(diff)
                          + "\n(use another out_dir, or drop --resume to start over)")


@dataclasses.dataclass
class StageSetup:
    """Everything a stage trains with (also what bench/bench_train.py times)."""

    chains: PolicyChains
    vit: nn.Module
    data: RunData
    loss: StageLoss
    params: list[nn.Parameter]
    loss_params: list[nn.Parameter]
    extra: dict[str, Any]
    saved: PolicyChains


def prepare_stage(cfg: RunConfig, dist: DistInfo | None = None) -> StageSetup:
    """Build the stage's model (initialised from ``init_from``), data and loss."""
    dist = dist or DistInfo()
    if cfg.train.num_threads:
        torch.set_num_threads(cfg.train.num_threads)
    model_cfg = effective_model_config(cfg)
    check_config(cfg, model_cfg)
    variant = chains_variant(cfg)
    init = resolve_checkpoint(cfg.init_from) if cfg.init_from else None

    torch.manual_seed(cfg.train.seed)  # fresh modules start the same on every rank and every run
    from di2_trl.modules.vit import make_vit

    vit = make_vit(model_cfg.vit)
    chains = build_policy(variant, model_cfg, from_cache=cfg.use_cache)
    if not cfg.use_cache:
        vit = chains.modules["vit"]
    loaded = init_weights(chains, init, vit) if init is not None else []
    if cfg.teacher_from:
        init_weights(chains, resolve_checkpoint(cfg.teacher_from, "teacher_from"), None, only={"proj_depth"})

    ds = open_run_dataset(cfg, dist)
    features = (feature_cache(ds, model_cfg, vit, dist, cfg.cache_batch_size, depth=cfg.stage != "pretrain")
                if cfg.use_cache else None)
    data = make_data(cfg, ds, features, dist)

    chains.train.train()
    params = set_trainable(chains, cfg.stage)
    loss = make_stage_loss(cfg, chains)
    loss_params = list(loss.loss.parameters())  # CRD's projections
    params += loss_params

    extra = {
        "stage": cfg.stage,
        "variant": cfg.variant,
        "env": data.env,
        "tasks": list(ds.task_names),
        "instructions": list(ds.instructions),
        "datasets": [str(Path(d)) for d in cfg.datasets],
        "init_from": str(init) if init is not None else "",
        "init_modules": loaded,
        "trained_modules": sorted(stage_modules(chains, cfg.stage)),
        "image_size": _image_size(ds),
        "run_config": cfg.to_dict(),
    }
    return StageSetup(chains, vit, data, loss, params, loss_params, extra, full_chains(chains, vit))


def run_stage(cfg: RunConfig, resume: bool = False) -> Path:
    """Train one stage; returns ``<out_dir>/model``, the final checkpoint (also under checkpoints/)."""
    dist = init_distributed()
    out = Path(cfg.out_dir)
    st = prepare_stage(cfg, dist)
    chains, data, loss, params, loss_params, extra, saved = (st.chains, st.data, st.loss, st.params,
                                                             st.loss_params, st.extra, st.saved)

    def save_model(d: Path) -> None:
        save_checkpoint(d, saved, extra=extra)
        save_yaml(cfg, d / RUN_YAML)
        if loss_params:
            save_file({k: v.detach().contiguous() for k, v in loss.loss.state_dict().items()}, str(d / LOSS_STATE))

    def load_model(d: Path) -> None:
        state = read_state(d)
        chains.modules.load_state_dict({k: v for k, v in state.items() if not k.startswith("vit.")}, strict=False)
        if loss_params:
            loss.loss.load_state_dict(load_file(str(d / LOSS_STATE)))

    trainer = Trainer(
        loss, params, data.train.sample, cfg.train, out, save_model=save_model, load_model=load_model,
        val_batches=lambda: val_batches(data, cfg.train.val_batches), dist_info=dist,
        name=f"{cfg.stage}-{cfg.variant}",
        sampler_state=lambda: _sampler_state(data.train),
        load_sampler_state=lambda s: _load_sampler_state(data.train, s),
    )
    if dist.is_main:
        check_resume_config(cfg, out, resume)
        out.mkdir(parents=True, exist_ok=True)
        save_yaml(cfg, out / RUN_YAML)
    summary = trainer.fit(resume=resume)
    final = out / MODEL_DIR
    if dist.is_main:
        extra["summary"] = summary
        extra["steps"] = trainer.step
        if final.exists():
            import shutil

            shutil.rmtree(final)
        with atomic_dir(final) as tmp:
            save_checkpoint(tmp, saved, extra=extra)
            save_yaml(cfg, tmp / RUN_YAML)
    barrier(dist)
    return final


def _image_size(ds: Any) -> int:
    cams = ds.manifest.get("cameras") or {}
    first = next(iter(cams.values()), {})
    return int(first.get("height", 0))


def _sampler_state(buf: WindowReplayBuffer) -> dict[str, Any]:
    s = buf.sampler.state_dict()
    return {"rng": s["rng"].tolist(), "cursor": int(s["cursor"])}


def _load_sampler_state(buf: WindowReplayBuffer, s: dict[str, Any]) -> None:
    buf.sampler.load_state_dict({"rng": torch.tensor(s["rng"], dtype=torch.uint8), "cursor": s["cursor"]})


def cli(stage: str, argv: list[str] | None = None) -> Path:
    """The ``python recipes/<stage>.py [--config FILE] [--resume] [key=value ...]`` entry point."""
    import argparse

    p = argparse.ArgumentParser(prog=f"recipes/{stage}.py", description=f"train the '{stage}' stage")
    p.add_argument("--config", default=None, help=f"YAML run config (default: recipes/configs/{stage}.yaml)")
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint in out_dir")
    p.add_argument("overrides", nargs="*", help="key=value overrides, e.g. train.steps=100")
    args = p.parse_args(argv)
    cfg = load_run_config(args.config, args.overrides, stage=stage)
    return run_stage(cfg, resume=args.resume)
