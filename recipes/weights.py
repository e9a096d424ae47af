"""Where a stage's weights come from: resolving ``init_from`` (the shipped policy, a checkpoint or a
run directory), the model config it implies and copying a checkpoint's modules into the stage's chains."""

from __future__ import annotations

from pathlib import Path

import torch
import yaml

from di2_trl.checkpoint import (  # noqa: F401 - re-exported: where init_from's checkpoint is
    HEADER,
    MODEL_DIR,
    SHIPPED,
    SHIPPED_DIR,
    load_into,
    read_header,
    read_weights,
    resolve_checkpoint,
)
from di2_trl.modules.config import ModelConfig
from di2_trl.policies import PolicyChains, UntrustedCodeError, import_paths
from di2_trl.recipes.run_config import RunConfig

RGB_SLOTS = "visual.slot_embed"  # the fusion's slot embeddings: rgb/<cam>... (then depth/<cam>... with depth)
PROMPTS = "visual.prompts"  # MM Prompt's missing-modality prompts (no other variant has them)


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

    def rgb_slots(key: str, saved: torch.Tensor, own: torch.Tensor) -> torch.Tensor:
        if key == RGB_SLOTS and saved.shape[0] < own.shape[0] and saved.shape[1:] == own.shape[1:]:
            return torch.cat([saved, own[saved.shape[0]:]])  # an RGB policy's slots into an RGB-D variant's
        return saved

    return load_into(chains.modules, read_state(ckpt), source=ckpt, what=f"variant '{chains.variant}'", only=only,
                     partial=True, adapt=rgb_slots, may_lack=lambda k: k == PROMPTS, error=ValueError)
