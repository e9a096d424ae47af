"""A stage's data: the datasets on disk (combined when several), the frozen-feature cache, and the
train / held-out window replay buffers (TorchRL) with their resumable sampler state."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs.transforms import Transform

from di2_trl import keys
from di2_trl.config import ConfigError
from di2_trl.data.windows import WindowReplayBuffer, make_window_buffer, split_episodes
from di2_trl.modules.config import ModelConfig
from di2_trl.train.config import resolve_device
from di2_trl.train.distributed import DistInfo, barrier
from di2_trl.train.loop import bars_enabled

if TYPE_CHECKING:
    from di2_trl.recipes.run_config import RunConfig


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
    # the held-out split, as checkpoints record it (extra["split"]; read by evaluation's analyses)
    split: dict[str, Any] = dataclasses.field(default_factory=dict)
    train_episodes: list[int] = dataclasses.field(default_factory=list)  # the episodes ``train`` samples from

    def train_episode_lengths(self) -> dict[int, int]:
        """{episode: frames} of the training episodes (CRD's memory bank has a slot per training frame)."""
        lengths = self.dataset.episode_bounds()[1]
        return {int(e): int(lengths[e]) for e in self.train_episodes}


def open_run_dataset(cfg: RunConfig, dist: DistInfo) -> Any:
    from di2_trl.data.combine import combine_datasets
    from di2_trl.data.storage import open_dataset

    if not cfg.datasets:
        raise ConfigError("datasets: no dataset directory given (datasets=[DIR, ...]); collect one with `di2 collect`")
    for d in cfg.datasets:
        if not Path(d).is_dir():
            raise FileNotFoundError(f"datasets: dataset directory not found: {d}")
    if len(cfg.datasets) == 1:
        return open_dataset(cfg.datasets[0], verify="auto")  # fully verified once, then by size
    # several suites: one combined dataset, made once beside the run, stored as its sources are (their
    # zstd frames are 17x smaller than raw ones)
    out = Path(cfg.out_dir) / "combined_data"
    if dist.is_main and not (out / "manifest.json").is_file():
        combine_datasets(cfg.datasets, out, layout=None)
    barrier(dist)
    return open_dataset(out, verify="auto")


def feature_cache(ds: Any, model_cfg: ModelConfig, vit: nn.Module, dist: DistInfo, batch_size: int,
                  depth: bool = True, device: str = "cpu", num_threads: int = 0) -> TensorDictBase:
    """The dataset's frozen-ViT features for this ViT, built by rank 0 on first use (``num_threads``: the
    build's torch threads, 0: :func:`di2_trl.resources.torch_threads`'s rule)."""
    from di2_trl.data.cache import build_feature_cache, load_feature_cache
    from di2_trl.policies import build_vit_encoder

    # pre-training reads RGB only; every later stage shares one RGB-D cache per dataset
    encoder = build_vit_encoder(model_cfg, depth=depth, vit=vit)
    if dist.is_main:
        build_feature_cache(ds, encoder, batch_size=batch_size, device=resolve_device(device),
                            progress=bars_enabled(), num_threads=num_threads)
    barrier(dist)
    return load_feature_cache(ds, encoder)


def pose_range(cfg: RunConfig) -> tuple[list[float], list[float]]:
    """Per-dimension (min, max) of the pose labels over the run's datasets (their manifests' action statistics):
    the bounds of the head's action normalisation (``head.normalize``)."""
    from di2_trl.data.storage import open_dataset

    if not cfg.datasets:
        raise ConfigError("head.normalize: no dataset to take the action statistics from (datasets=[DIR, ...])")
    stats = [open_dataset(d).action_stats() for d in cfg.datasets]
    low = [min(s["min"][i] for s in stats) for i in range(keys.POSE_DIM)]
    high = [max(s["max"][i] for s in stats) for i in range(keys.POSE_DIM)]
    return low, high


def proprio_range(cfg: RunConfig, select: tuple[int, ...], dim: int) -> tuple[list[float], list[float]]:
    """Per-dimension (min, max) of the selected proprio dims over the run's datasets (their manifests' proprio
    statistics, computed for a dataset written before them): the bounds of ``head.proprio_normalize``."""
    from di2_trl.data.storage import open_dataset

    if not cfg.datasets:
        raise ConfigError("head.proprio_normalize: no dataset to take the proprio statistics from "
                          "(datasets=[DIR, ...])")
    stats = []
    for d in cfg.datasets:
        s = open_dataset(d).proprio_stats()
        if len(s["min"]) != dim:
            raise ConfigError(f"head.proprio_normalize: dataset '{d}' has {len(s['min'])}-D proprio, the model reads "
                              f"head.proprio_dim = {dim}")
        stats.append(s)
    idx = list(select) or list(range(dim))
    return [min(s["min"][i] for s in stats) for i in idx], [max(s["max"][i] for s in stats) for i in idx]


def sample_seed(cfg: RunConfig, rank: int = 0) -> int:
    """The seed of a rank's window sampler (order, augmentations): ``window.sample_seed``, moved by the rank and
    by ``train.seed``."""
    return cfg.window.sample_seed + 1000 * rank + 1_000_003 * cfg.train.seed


def make_data(cfg: RunConfig, ds: Any, features: TensorDictBase | None, dist: DistInfo, *,
              action_chunk: int = 1) -> RunData:
    # the train config's batch size is the one that counts; each rank draws its own windows, and the
    # training seed picks them too (with train.seed 0 the order is the one of earlier runs): without it a
    # run whose every module is pre-trained, such as RGB-RF, came out bit-identical at every seed
    wcfg = cfg.window.replace(batch_size=cfg.train.batch_size, sample_seed=sample_seed(cfg, dist.rank))
    if features is None:
        # images feed the ViT: keep RGB uint8 (the model normalises it; 4x fewer bytes to gather) and
        # leave depth out when the policy reads none — 2-3x more windows/s (docs/BENCHMARKS.md)
        from di2_trl.policies import VARIANTS

        wcfg = wcfg.replace(rgb_float=False, depth=VARIANTS[cfg.variant].depth_branch)
    train_eps, val_eps = split_episodes(ds, wcfg.val_fraction, wcfg.split_seed)
    extra = [FeaturesToFloat()] if features is not None else []
    kw = {"features": features, "extra_transforms": extra, "action_chunk": action_chunk,  # k > 1: a chunk head's
          **depth_control_data(cfg, ds, features, train_eps)}
    tr = make_window_buffer(ds, train_eps, wcfg, **kw)
    va = make_window_buffer(ds, val_eps, wcfg, shuffle=False, **kw) if val_eps else None
    return RunData(ds, tr, va, dict(ds.manifest.get("env") or {}),
                   split_record(ds, wcfg.val_fraction, wcfg.split_seed, val_eps), list(train_eps))


def depth_control_data(cfg: RunConfig, ds: Any, features: TensorDictBase | None,
                       train_eps: list[int]) -> dict[str, Any]:
    """The window buffers' depth of a depth control at a stage that reads depth (:mod:`di2_trl.data.depth_controls`):
    ``depth_rows`` (shuffled: seeded by ``window.split_seed``, so every stage and seed pairs the same episodes) or
    ``depth_values`` (mean: over the training split); nothing for any other variant or stage."""
    from di2_trl.data import depth_controls
    from di2_trl.policies import VARIANTS
    from di2_trl.stages import get_stage

    control = VARIANTS[cfg.variant].depth_control
    if control is None or not get_stage(cfg.stage).depth_data:
        return {}
    if control == "shuffled":
        return {"depth_rows": depth_controls.shuffled_rows(ds, seed=cfg.window.split_seed)}
    if control == "mean":
        return {"depth_values": depth_controls.mean_depth_values(ds, features, train_eps)}
    raise ValueError(f"variant '{cfg.variant}': unknown depth control {control!r}; controls: "
                     f"{list(depth_controls.CONTROLS)}")


def split_record(ds: Any, val_fraction: float, split_seed: int, heldout: list[int]) -> dict[str, Any]:
    """What a checkpoint records of its held-out split (``extra["split"]``): the episodes that
    ``split_episodes(ds, val_fraction, split_seed)`` held out of the dataset whose ``manifest.json`` has
    sha256 ``dataset_sha256`` — so that evaluation never recomputes it from the run's config."""
    from di2_trl.data.manifest import MANIFEST
    from di2_trl.io import sha256_file

    return {"function": "di2_trl.data.windows.split_episodes", "val_fraction": float(val_fraction),
            "split_seed": int(split_seed), "dataset_sha256": sha256_file(Path(ds.root) / MANIFEST),
            "heldout_episodes": [int(e) for e in heldout]}


def val_batches(data: RunData, n: int) -> Iterator[TensorDictBase]:
    if data.val is None:
        return iter(())
    sampler = data.val.sampler
    sampler.load_state_dict({**sampler.state_dict(), "cursor": 0})  # the same held-out windows every time

    def gen() -> Iterator[TensorDictBase]:
        for _ in range(min(n, max(1, -(-sampler.num_windows // data.val.windows_per_batch)))):
            yield data.val.sample()

    return gen()


def image_size(ds: Any) -> int:
    cams = ds.manifest.get("cameras") or {}
    first = next(iter(cams.values()), {})
    return int(first.get("height", 0))


def _random_transforms(buf: WindowReplayBuffer) -> list[Any]:
    """The buffer's transforms that draw from their own RNG (random shift, depth noise), in order."""
    return [t for t in getattr(buf, "_transform", None) or () if isinstance(getattr(t, "generator", None),
                                                                                 torch.Generator)]


def sampler_state(buf: WindowReplayBuffer) -> dict[str, Any]:
    s = buf.sampler.state_dict()
    return {"rng": s["rng"].tolist(), "cursor": int(s["cursor"]),
            "transforms": [t.generator.get_state().tolist() for t in _random_transforms(buf)]}


def load_sampler_state(buf: WindowReplayBuffer, s: dict[str, Any]) -> None:
    buf.sampler.load_state_dict({"rng": torch.tensor(s["rng"], dtype=torch.uint8), "cursor": s["cursor"]})
    states = s.get("transforms", [])  # absent in states saved before the transforms' RNGs were
    for t, st in zip(_random_transforms(buf), states, strict=False):
        t.generator.set_state(torch.tensor(st, dtype=torch.uint8))
