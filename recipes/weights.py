"""Where a stage's weights come from: resolving ``init_from`` (the shipped policy, a checkpoint or a
run directory), the model config it implies and copying a checkpoint's modules into the stage's chains."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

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
from di2_trl.config import ConfigError
from di2_trl.modules.config import ModelConfig
from di2_trl.policies import PolicyChains, UntrustedCodeError, import_paths
from di2_trl.recipes.run_config import RunConfig

RGB_SLOTS = "visual.slot_embed"  # the fusion's slot embeddings: rgb/<cam>... (then depth/<cam>... with depth)
PROMPTS = "visual.prompts"  # MM Prompt's missing-modality prompts (no other variant has them)


def read_state(ckpt: Path) -> dict[str, torch.Tensor]:
    """The checkpoint's weights, verified against its header (:func:`di2_trl.checkpoint.read_weights`)."""
    return read_weights(ckpt)


# model.* keys that only set the first values of a module's weights: with that module loaded from init_from they
# would change nothing, so they are refused there (the walk over every key, tests/test_config_keys_applied.py)
INIT_ONLY = {"vit.init_seed": "vit", "fusion.gate_init": "fusion"}
# model.* keys whose module then does not come from init_from: the user's component, or the ViT's own weights file
SWAPS = {"vit.weights": "vit"}
_UNSET = object()  # a key one config has and the other has not (a components slot)


@dataclasses.dataclass(frozen=True)
class ModelPlan:
    """The stage's model config and how it was made: ``applied`` — the run's own ``model.*`` keys that differ from
    the defaults and from the ``init_from`` checkpoint's config, merged over it (``{dotted key: value}``);
    ``fresh`` — modules not loaded from ``init_from`` because one of them swapped the module's component
    (``components.<slot>``) or weights (``vit.weights``)."""

    config: ModelConfig
    applied: dict[str, Any]
    fresh: frozenset[str]


def model_leaves(model: ModelConfig) -> dict[str, Any]:
    """``model`` as dotted keys (``head.dropout``); each ``components.<slot>`` entry is one key."""
    out: dict[str, Any] = {}

    def walk(node: dict[str, Any], prefix: str) -> None:
        for key, value in node.items():
            dotted = f"{prefix}{key}"
            if isinstance(value, dict) and dotted != "components":
                walk(value, f"{dotted}.")
            elif dotted == "components":
                out.update({f"components.{slot}": v for slot, v in value.items()})
            else:
                out[dotted] = value

    walk(model.to_dict(), "")
    return out


def _set(data: dict[str, Any], dotted: str, value: Any) -> None:
    *parents, last = dotted.split(".")
    for part in parents:
        data = data.setdefault(part, {})
    data[last] = value


def model_plan(cfg: RunConfig, keys: list[str] | None = None) -> ModelPlan:
    """The stage's model config: ``cfg.model`` for a fresh model; with ``init_from``, the checkpoint's config with
    the run's own ``model.*`` keys merged in (those that differ from :class:`ModelConfig`'s defaults: the others
    cannot be told from a key left unset), then ``model_overrides``. ``keys``: merge only these (which key a
    refusal is due to). A key the stage cannot apply is a :class:`ConfigError` naming it."""
    applied: dict[str, Any] = {}
    if not cfg.init_from:
        model = cfg.model
    else:
        source = f"{cfg.init_from}/{HEADER}"
        header = read_header(resolve_checkpoint(cfg.init_from))
        inherited = ModelConfig.from_dict(header["config"], source=source)
        own, default, theirs = model_leaves(cfg.model), model_leaves(ModelConfig()), model_leaves(inherited)
        applied = {k: v for k, v in own.items() if v != default.get(k, _UNSET) and v != theirs.get(k, _UNSET)
                   and (keys is None or k in keys)}
        overridden = [item.partition("=")[0].strip() for item in cfg.model_overrides]
        clash = [k for k in applied for o in overridden if k == o or k.startswith(f"{o}.") or o.startswith(f"{k}.")]
        if clash:
            raise ConfigError(f"model.{', model.'.join(clash)}: set both in model and by model_overrides "
                              f"{cfg.model_overrides}, which would win; set it in one place")
        merged = inherited.to_dict()
        for key, value in applied.items():
            _set(merged, key, value)
        try:
            model = ModelConfig.from_dict(merged, source=f"model (over the config of init_from = '{cfg.init_from}')")
        except ConfigError as err:
            raise ConfigError(f"model.{', model.'.join(applied)}: cannot be applied over the config of init_from = "
                              f"'{cfg.init_from}': {err}") from err
    if cfg.stage != "pretrain":
        if not cfg.model.vit.freeze:
            raise ConfigError(f"model.vit.freeze = false: only pre-training trains the ViT; stage '{cfg.stage}' "
                              "keeps it frozen (drop the key)")
        # only pre-training may train the ViT (model.vit.freeze=false); every later stage keeps it frozen
        model = model.replace(vit={**model.vit.to_dict(), "freeze": True})
    model = model.with_overrides(cfg.model_overrides, source="model_overrides")
    if cfg.stage != "pretrain" and not model.vit.freeze:
        raise ConfigError(f"model_overrides {cfg.model_overrides}: vit.freeze = false, but only pre-training trains "
                          f"the ViT; stage '{cfg.stage}' keeps it frozen")
    fresh = {SWAPS[k] for k in applied if k in SWAPS} | {k.split(".", 1)[1] for k in applied
                                                          if k.startswith("components.")}
    for key, module in INIT_ONLY.items():
        if key in applied and module not in fresh:
            raise ConfigError(f"model.{key} = {applied[key]!r}: it sets the first weights of a fresh {module}, but "
                              f"the {module} comes from init_from = '{cfg.init_from}' (drop the key, or start "
                              "from init_from='')")
    return ModelPlan(model, applied, frozenset(fresh))


def effective_model_config(cfg: RunConfig) -> ModelConfig:
    """The stage's model config (:func:`model_plan`)."""
    return model_plan(cfg).config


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


def check_init_code(cfg: RunConfig, model: ModelConfig, trust_code: bool,
                    user_slots: set[str] | frozenset[str] = frozenset()) -> None:
    """Refuse import paths that the model config inherits from the ``init_from`` checkpoint (a file, not the
    user's config) unless ``trust_code``. The run's own ``model`` (``user_slots``: the slots it set over the
    checkpoint's) and ``model_overrides`` are the user's: the paths they set are imported without the opt-in."""
    if trust_code or not cfg.init_from:
        return
    user = _override_slots(cfg.model_overrides) | set(user_slots)
    inherited = {slot: path for slot, path in import_paths(model).items() if slot not in user}
    if inherited:
        source = resolve_checkpoint(cfg.init_from) / HEADER
        raise UntrustedCodeError(inherited, f"init_from = '{cfg.init_from}' ({source})")


def init_weights(chains: PolicyChains, ckpt: Path, *, only: set[str] | None = None,
                 exclude: frozenset[str] | set[str] = frozenset()) -> list[str]:
    """Copy the checkpoint's weights (verified, :func:`read_state`) into every module of ``chains`` it has
    (``only``: these modules); returns the names of the modules loaded.

    A module present in both must match exactly; a module the checkpoint lacks starts fresh — that is how
    a stage starts from the previous one (the DI² stages all build the same ``di2`` chains, so nothing is
    converted) and a variant from the pre-trained RGB policy. The one rule across variants: an RGB policy's
    ``visual.slot_embed`` (rows ``rgb/<cam>...``) initialises the RGB slots of a variant that also fuses depth
    (rows ``rgb/<cam>...`` then ``depth/<cam>...``); the depth slots, and MM Prompt's ``visual.prompts``, keep
    their fresh initialisation. ``exclude``: modules that keep their own weights (a component the run swapped)."""
    if exclude:
        only = (set(chains.modules) if only is None else set(only)) - set(exclude)

    def rgb_slots(key: str, saved: torch.Tensor, own: torch.Tensor) -> torch.Tensor:
        if key == RGB_SLOTS and saved.shape[0] < own.shape[0] and saved.shape[1:] == own.shape[1:]:
            return torch.cat([saved, own[saved.shape[0]:]])  # an RGB policy's slots into an RGB-D variant's
        return saved

    return load_into(chains.modules, read_state(ckpt), source=ckpt, what=f"variant '{chains.variant}'", only=only,
                     partial=True, adapt=rgb_slots, may_lack=lambda k: k == PROMPTS, error=ValueError)
