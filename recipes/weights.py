"""Where a stage's weights come from: resolving ``init_from`` (the shipped policy, a checkpoint or a
run directory), the model config it implies and copying a checkpoint's modules into the stage's chains."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import torch
import yaml

import di2_trl
from di2_trl.checkpoint import HEADER, checkpoint_dir, read_header, read_weights
from di2_trl.io import read_json
from di2_trl.modules.config import ModelConfig
from di2_trl.policies import PolicyChains, UntrustedCodeError, import_paths

if TYPE_CHECKING:
    from di2_trl.recipes.common import RunConfig

ASSETS = Path(di2_trl.__file__).resolve().parent / "assets"
SHIPPED = "shipped"  # init_from value naming the packaged pre-trained RGB policy
SHIPPED_DIR = ASSETS / "pretrained_rgb"
MODEL_DIR = "model"  # <out_dir>/model: the run's final checkpoint, what the next stage starts from
RGB_SLOTS = "visual.slot_embed"  # the fusion's slot embeddings: rgb/<cam>... (then depth/<cam>... with depth)
PROMPTS = "visual.prompts"  # MM Prompt's missing-modality prompts (no other variant has them)


def resolve_checkpoint(spec: str, what: str = "init_from") -> Path:
    """A checkpoint directory from ``spec``: "shipped", a checkpoint dir, or a run dir (its model/)."""
    path = SHIPPED_DIR if spec == SHIPPED else Path(spec)
    try:
        checkpoint_dir(path)
    except ValueError as err:
        raise ValueError(f"{what} = '{spec}': {err}") from err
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
    """The checkpoint's weights, verified against its header (:func:`di2_trl.checkpoint.read_weights`)."""
    return read_weights(ckpt)


def effective_model_config(cfg: RunConfig) -> ModelConfig:
    if not cfg.init_from:
        model = cfg.model
    else:
        header = read_header(resolve_checkpoint(cfg.init_from))
        model = ModelConfig.from_dict(header["config"], source=f"{cfg.init_from}/{HEADER}")
    if cfg.stage != "pretrain":
        # only pre-training may train the ViT (model.vit.freeze=false); every later stage keeps it frozen
        model = model.replace(vit={**model.vit.to_dict(), "freeze": True})
    return model.with_overrides(cfg.model_overrides, source="model_overrides")


def _override_slots(overrides: list[str]) -> set[str]:
    """The ``components`` slots that ``model_overrides`` set (``components={dcm: ...}`` or ``components.dcm=...``)."""
    slots: set[str] = set()
    for item in overrides:
        key, _, raw = item.partition("=")
        key = key.strip()
        if key == "components":
            value = yaml.safe_load(raw) if raw else {}
            slots |= set(value) if isinstance(value, dict) else set()
        elif key.startswith("components."):
            slots.add(key.split(".")[1])  # components.dcm=... or components.dcm.target=...
    return slots


def check_init_code(cfg: RunConfig, model: ModelConfig, trust_code: bool) -> None:
    """Refuse import paths that the model config inherits from the ``init_from`` checkpoint (a file, not the
    user's config) unless ``trust_code``. The run's own ``model`` and ``model_overrides`` are the user's:
    the paths they set are imported without the opt-in."""
    if trust_code or not cfg.init_from:
        return
    user = _override_slots(cfg.model_overrides)
    inherited = {slot: path for slot, path in import_paths(model).items() if slot not in user}
    if inherited:
        source = resolve_checkpoint(cfg.init_from) / HEADER
        raise UntrustedCodeError(inherited, f"init_from = '{cfg.init_from}' ({source})")


def init_weights(chains: PolicyChains, ckpt: Path, *, only: set[str] | None = None) -> list[str]:
    """Copy the checkpoint's weights (verified, :func:`read_state`) into every module of ``chains`` it has
    (``only``: these modules); returns the names of the modules loaded.

    A module present in both must match exactly; a module the checkpoint lacks starts fresh — that is how
    a stage starts from the previous one (the DI² stages all build the same ``di2`` chains, so nothing is
    converted) and a variant from the pre-trained RGB policy. The one rule across variants: an RGB policy's
    ``visual.slot_embed`` (rows ``rgb/<cam>...``) initialises the RGB slots of a variant that also fuses depth
    (rows ``rgb/<cam>...`` then ``depth/<cam>...``); the depth slots, and MM Prompt's ``visual.prompts``, keep
    their fresh initialisation."""
    state = read_state(ckpt)
    own = chains.modules.state_dict()
    loaded: set[str] = set()
    take: dict[str, torch.Tensor] = {}
    for k, v in state.items():
        mod = k.split(".", 1)[0]
        if (only is not None and mod not in only) or mod not in chains.modules:
            continue
        if k not in own:
            raise ValueError(f"{ckpt}: tensor '{k}' has no counterpart in variant '{chains.variant}'")
        if k == RGB_SLOTS and v.shape[0] < own[k].shape[0] and v.shape[1:] == own[k].shape[1:]:
            v = torch.cat([v, own[k][v.shape[0]:]])  # an RGB policy's slots into an RGB-D variant's
        if own[k].shape != v.shape:
            raise ValueError(f"{ckpt}: '{k}' is {list(v.shape)} in the checkpoint, {list(own[k].shape)} in the model "
                             "(model config differs from the checkpoint's)")
        take[k] = v
        loaded.add(mod)
    for mod in loaded:
        missing = [k for k in own if k.startswith(mod + ".") and k not in take and k != PROMPTS]
        if missing:
            raise ValueError(f"{ckpt}: module '{mod}' is incomplete in the checkpoint (missing {missing[:5]})")
    chains.modules.load_state_dict(take, strict=False)
    return sorted(loaded)
