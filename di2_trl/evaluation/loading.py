"""Load a checkpoint for evaluation: the deployment chain of the requested input modality and the env
config of the data it was trained on, with clear errors for what cannot be evaluated."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tensordict.nn import TensorDictSequential

from di2_trl import keys
from di2_trl.checkpoint import checkpoint_dir, load_checkpoint, read_header
from di2_trl.checkpoint import resolve_checkpoint as resolve
from di2_trl.policies import PolicyChains

MODALITIES = ("rgb", "rgbd")


def is_depth_key(key: Any) -> bool:
    """Whether a chain input is depth: raw depth images or the cached ViT features of depth."""
    k = (key,) if isinstance(key, str) else tuple(key)
    return k[0] == keys.DEPTH or (len(k) >= 2 and k[0] == keys.FEATURES and k[1] in ("vit_depth", "depth_in"))


@dataclass
class LoadedPolicy:
    path: Path
    header: dict[str, Any]
    chains: PolicyChains
    chain: TensorDictSequential  # the deployment chain of ``modality``
    modality: str
    env: dict[str, Any]  # EnvConfig fields of the training data (checkpoint extra["env"])
    env_recorded: bool

    @property
    def variant(self) -> str:
        return self.chains.variant


def resolve_checkpoint(spec: str | Path) -> Path:
    """The checkpoint directory ``spec`` names, as ``init_from`` reads it: ``"shipped"`` (the packaged
    pre-trained RGB policy), a checkpoint directory, or a run directory (its final ``model/``)."""
    return resolve(str(spec), what="checkpoint")


def check_checkpoint(path: str | Path, modality: str, variant: str | None = None) -> dict[str, Any]:
    """Validate the header (format version, variant) and the modality without building the model."""
    path = Path(path)
    if modality not in MODALITIES:
        raise ValueError(f"modality must be one of {list(MODALITIES)}, got {modality!r}")
    checkpoint_dir(path)  # a weights file given for its directory: CheckpointError naming both
    if not path.is_dir():
        raise FileNotFoundError(f"checkpoint directory not found: {path}")
    header = read_header(path)  # CheckpointError (a ValueError) names the file and the version
    if variant is not None and header["variant"] != variant:
        raise ValueError(f"{path}: checkpoint is of variant '{header['variant']}', expected '{variant}'")
    return header


def load_for_eval(path: str | Path, modality: str, variant: str | None = None, *,
                  trust_code: bool = False) -> LoadedPolicy:
    """The deployment chain of ``modality`` of the checkpoint ``path`` names (``"shipped"``, a checkpoint
    directory or a run directory: see :func:`resolve_checkpoint`) and the env config it was trained in.
    ``trust_code``: import the components the checkpoint's config names by import path (refused otherwise)."""
    if modality not in MODALITIES:
        raise ValueError(f"modality must be one of {list(MODALITIES)}, got {modality!r}")
    path = resolve_checkpoint(path)
    header = check_checkpoint(path, modality, variant)
    # an image-fed model: a checkpoint trained on the feature cache gets the same seeded frozen ViT
    chains = load_checkpoint(path, from_cache=False, trust_code=trust_code)
    if modality == "rgb":
        chain = chains.deploy
        depth_in = [k for k in chain.in_keys if is_depth_key(k)]
        if depth_in:
            raise ValueError(
                f"{path}: variant '{chains.variant}' needs depth at deployment (its chain reads {depth_in}); "
                "it cannot be evaluated with --modality rgb — use --modality rgbd"
            )
    else:
        if chains.deploy_rgbd is None:
            raise ValueError(
                f"{path}: variant '{chains.variant}' has no RGB-D deployment chain (it never uses depth at "
                "test time); evaluate it with --modality rgb"
            )
        chain = chains.deploy_rgbd
    chains.modules.eval()
    extra = header.get("extra") or {}
    env = extra.get("env")
    # the recipes write {} for data that records no env config (e.g. synthetic data)
    recorded = isinstance(env, dict) and bool(env)
    if not recorded:
        size = int(extra.get("image_size") or chains.cfg.vit.image_size)
        warnings.warn(
            f"{path}: the checkpoint does not record the env config of its training data (extra['env']); "
            f"evaluating with the default EnvConfig at {size}x{size}",
            stacklevel=2,
        )
        env = {"height": size, "width": size}
    return LoadedPolicy(path, header, chains, chain, modality, dict(env), recorded)


def make_env_config(env: dict[str, Any], *, max_steps: int | None, cameras: tuple[str, ...], source: str,
                    front_view: str | None = None, allow_front_view_change: bool = False):
    """The EnvConfig to evaluate in: the training data's, with the step limit overridden. ``front_view``: the
    front camera's framing (None: the training data's; another one is refused unless ``allow_front_view_change``,
    :func:`di2_trl.views.eval_front_view`)."""
    from di2_trl.envs import EnvConfig
    from di2_trl.views import eval_front_view

    data = dict(env)
    data["front_view"] = eval_front_view(env, front_view, allow_change=allow_front_view_change, source=source)
    if max_steps is not None:
        data["max_steps"] = int(max_steps)
    try:
        cfg = EnvConfig.from_dict(data, source=f"{source} extra['env']")
    except ValueError as err:
        raise ValueError(f"{source}: cannot build the env config recorded in the checkpoint: {err}") from err
    missing = [c for c in cameras if c not in cfg.cameras]
    if missing:
        raise ValueError(f"{source}: the model uses cameras {list(cameras)} but the env config has {list(cfg.cameras)}")
    return cfg
