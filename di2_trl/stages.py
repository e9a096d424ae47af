"""The training stages: one entry each (METHOD.md's stage table), read by everything that needs a stage fact.

The policy's trainable sets (:func:`di2_trl.policies.stage_modules`), the loss (:func:`di2_trl.objectives.make_loss`),
the one training loop (``recipes/train_stage.py``), the run config's checks, the pipeline, the study, its plan,
the quickstart and ``bench/bench_train.py`` all read :data:`STAGES`. A stage's hyperparameters live in its YAML
(``recipes/configs/<config>.yaml``) only.

This module sits on the bottom floor: it imports nothing of the project, so every other floor may read it.
Conditions on the variant read its :class:`~di2_trl.policies.VariantSpec` flags by name.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Literal

Family = Literal["rgb", "di2", "baseline"]  # which variants a stage trains (policies.VARIANTS_OF)
LossName = Literal["action", "align", "codebook", "variant"]  # "variant": the variant's own (CMKD, CRD, action)
# (spec, model config) -> whether a conditional module is trained
Condition = Callable[[Any, Any], bool]


@dataclasses.dataclass(frozen=True)
class Stage:
    name: str
    summary: str  # one line: what it trains on what
    family: Family
    trains: tuple[str, ...]  # modules trained whenever the chains have them
    # modules trained when the condition on (variant spec, model config) holds
    trains_if: tuple[tuple[str, Condition], ...] = ()
    requires: str | None = None  # the VariantSpec flag a variant needs for this stage ("completion", ...)
    forbids: tuple[str, ...] = ()  # VariantSpec flags a variant of this stage must not have
    lm_frozen: bool = False  # the fusion's LM-side parts stay frozen inside it (unless model.finetune_lm)
    train_depth: str | None = None  # depth tokens the training chain fuses in place of the variant's own
    loss: LossName = "action"
    depth_data: bool = True  # its windows (and feature cache) carry depth
    config: str = ""  # recipes/configs/<config>.yaml, its one source of hyperparameters

    def __post_init__(self) -> None:
        if not self.config:
            object.__setattr__(self, "config", self.name)

    def modules(self, spec: Any, model_cfg: Any) -> set[str]:
        """The module names this stage trains for a variant of ``spec`` (before intersecting with the chains')."""
        return set(self.trains) | {name for name, cond in self.trains_if if cond(spec, model_cfg)}


# "pool": the attention pool of head.pool = "attention" (absent from the chains, hence untrained, with "max")
_LM_SIDE = ("text", "visual", "fusion", "head", "pool")
RGB_PARTS = ("proj_rgb", *_LM_SIDE)  # the trainable parts of an RGB policy
# what a stage that requires a VariantSpec flag trains, for its error message
FLAG_PARTS = {"depth_branch": "the depth branch", "completion": "the DCM", "codebook": "the codebook"}


def _vit_trainable(spec: Any, cfg: Any) -> bool:
    return not cfg.vit.freeze


def _warmup_rgb(spec: Any, cfg: Any) -> bool:
    return bool(cfg.warmup_train_rgb_perceiver)  # the release's choice; false is the paper's


def _own_depth_branch(spec: Any, cfg: Any) -> bool:
    return bool(spec.depth_branch and not spec.teacher)  # a distillation teacher stays frozen


STAGES: dict[str, Stage] = {s.name: s for s in (
    Stage("pretrain", "the RGB policy on RGB (+ proprio, instruction), multi-task over the base suite", "rgb",
          ("proj_rgb", *_LM_SIDE), (("vit", _vit_trainable),), depth_data=False),
    # warm-up trains the fusion on RGB + *real, unquantised* depth tokens (METHOD.md stage 1), before the DCM and
    # the codebook are trained
    Stage("warmup", "the new depth perceiver, fusion and head on RGB + real depth (action loss)", "di2",
          ("proj_depth", *_LM_SIDE), (("proj_rgb", _warmup_rgb),), requires="depth_branch", lm_frozen=True,
          train_depth="real"),
    Stage("align", "the Depth Completion Module only: MSE to the frozen depth branch's tokens", "di2", ("dcm",),
          requires="completion", loss="align"),
    Stage("codebook", "the Depth-Aware Codebook only: VQ loss with CVQ re-initialisation", "di2", ("codebook",),
          requires="codebook", loss="codebook"),
    Stage("finetune", "fusion and head on RGB + the variant's (predicted, quantised) depth tokens", "di2",
          _LM_SIDE, lm_frozen=True),
    Stage("baseline", "a baseline fine-tuned from the pre-trained policy on the same data and budget", "baseline",
          ("proj_rgb", *_LM_SIDE), (("proj_depth", _own_depth_branch),),
          forbids=("completion", "codebook", "di2_schedule"),
          lm_frozen=True, loss="variant"),
)}


def get_stage(name: str) -> Stage:
    """The table's entry for ``name``; an unknown name is an error listing the stages (closest first)."""
    if name not in STAGES:
        import difflib

        close = difflib.get_close_matches(name, list(STAGES), n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise ValueError(f"unknown stage '{name}'{hint}; stages: {list(STAGES)}")
    return STAGES[name]


def stage_names(family: Family | None = None) -> tuple[str, ...]:
    """The stages in training order, or those of one family."""
    return tuple(n for n, s in STAGES.items() if family is None or s.family == family)


def variant_stages(spec: Any) -> list[str]:
    """The stages a DI² variant of ``spec`` runs, in order (a stage whose ``requires`` flag it lacks is skipped).
    An RGB policy on DI²'s schedule (``spec.di2_schedule``) runs the DI² stages that train a part it has (the
    warm-up and the fine-tuning, with their steps and learning rates); the align and codebook stages train only
    the DCM and the codebook, with DI²'s fusion and head frozen, so for a policy without them they are no-ops."""
    if getattr(spec, "di2_schedule", False):
        return [n for n in stage_names("di2") if set(STAGES[n].trains) & set(RGB_PARTS)]
    return [n for n in stage_names("di2") if STAGES[n].requires is None or getattr(spec, STAGES[n].requires)]


__all__ = ["FLAG_PARTS", "RGB_PARTS", "STAGES", "Stage", "get_stage", "stage_names", "variant_stages"]
