"""The written contract of every component slot: everything the pipeline calls on a component.

A policy is built from eight slots (:data:`SLOTS`); ``cfg.components`` may put any module in any of
them. A component is either

- a *core* ``nn.Module`` with the slot's ``forward`` below: the chain wraps it with the slot's keys
  (:mod:`di2_trl.keys`); nothing else of it is called or read unless listed here; or
- a ``TensorDictModule`` (``TensorDictModuleBase``) with exactly the slot's ``in_keys`` and at least
  its required ``out_keys`` (those the chain gives a core in that slot, :mod:`di2_trl.keys`), used as is.

Shapes use ``*B`` for the leading batch dims (``[B, T]`` in training, ``[B]`` or none in deployment),
``C`` cameras (``cfg.cameras``, in that order), ``S = cfg.vit.image_size``, ``D_vit = cfg.vit.width``,
``D = cfg.width``. Tokens may arrive as fp16 (the feature cache); a core returns float32.

These are ``typing.Protocol`` classes: a component need not inherit from them, and the runtime-checkable
ones are checked with ``isinstance`` when a chain is built (:func:`check_component`), so a missing
attribute or method is a clear error at build time rather than an ``AttributeError`` in a later stage.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import torch
from torch import nn

SLOTS: tuple[str, ...] = ("vit", "text", "proj_rgb", "proj_depth", "dcm", "codebook", "fusion", "head")


@runtime_checkable
class ViTSlot(Protocol):
    """Frozen image encoder shared by RGB and (preprocessed, 3-channel) depth.

    ``forward(images [*B, 3, S, S]) -> patch tokens [*B, N, D_vit]``, float32. The pipeline calls it on
    ``rgb_in(c)`` and ``depth_in(c)``; with ``vit.freeze`` (every stage after pre-training) its outputs
    are cached per frame, so it must be deterministic in eval mode. The same instance encodes both
    modalities (the feature cache hashes its class, ``repr`` and state)."""

    def forward(self, images: torch.Tensor) -> torch.Tensor: ...


@runtime_checkable
class TextSlot(Protocol):
    """Instruction encoder. Core form: ``forward(strings: list[str]) -> (tokens [N, L, D], mask bool [N, L])``
    for the N *unique* instructions of the batch (the chain flattens the batch's strings, encodes each
    once and scatters the result to ``TEXT_TOKENS [*B, L, D]`` / ``TEXT_MASK [*B, L]``). TensorDictModule
    form: reads ``"instruction"`` (a str, a list or nested lists of ``*B`` strings) and writes both keys."""

    def forward(self, strings: list[str]) -> tuple[torch.Tensor, torch.Tensor]: ...


@runtime_checkable
class ProjectorSlot(Protocol):
    """Proj_rgb / Proj_depth: ``forward(vit_tokens [*B, N, D_vit]) -> tokens [*B, K, D]``. One call per
    camera, or one call on the cameras stacked as a leading dim when their shapes are equal."""

    def forward(self, vit_tokens: torch.Tensor) -> torch.Tensor: ...


@runtime_checkable
class DCMSlot(Protocol):
    """Depth completion: ``forward(rgb_tokens [*B, N, D_in]) -> predicted depth tokens [*B, K, D]``.
    ``D_in = D`` (``dcm.input = proj_rgb``, release) or ``D_vit`` (``dcm.input = vit``); ``K`` must equal
    Proj_depth's K when the codebook or the align loss compares the two. The align loss stops the
    gradient on the target only: a DCM that should not train the RGB side detaches its input."""

    def forward(self, rgb_tokens: torch.Tensor) -> torch.Tensor: ...


@runtime_checkable
class CodebookSlot(Protocol):
    """Quantiser shared by all cameras, called once on every camera's tokens:

    ``forward(*tokens) -> (*quantised, *indices, loss_vq, stats)`` with, per camera ``c``,
    ``tokens[c] [*B, K, D]``, ``quantised[c] [*B, K, D]`` (what the fusion sees; straight-through if it
    should pass gradients), ``indices[c]`` int64 ``[*B, K]``; ``loss_vq`` a scalar tensor (the loss the
    codebook stage minimises — whatever the quantiser defines, e.g. β‖z − sg(z_q)‖² + ‖z_q − sg(z)‖²);
    ``stats`` a ``Mapping[str, Tensor]`` of scalar statistics to log (may be empty; the DAC reports
    ``perplexity``, ``used_codes``, ``dead_codes``; :func:`usage_stats` computes the first two).

    The chain writes ``depth_q_tokens(c)``, ``codebook_index(c)``, ``CODEBOOK_LOSS`` and
    ``CODEBOOK_STATS`` (the scalars broadcast over the batch dims); ``CodebookLoss`` reads them. Any
    state update (EMA, re-initialisation) happens inside ``forward``; a quantiser must not update
    itself in eval mode or while its parameters are frozen (``set_trainable`` does both)."""

    def forward(self, *tokens: torch.Tensor) -> tuple[Any, ...]: ...


@runtime_checkable
class FusionSlot(Protocol):
    """``forward(text [*B, L, D], text_mask bool [*B, L], visual [*B, M, D], visual_mask bool [*B, M])
    -> hidden [*B, L, D]``. A row may have no visible visual token (modality dropout); the hidden states
    at masked text positions are ignored (max-pooled over ``text_mask``).

    Optional (release fidelity, :func:`di2_trl.policies.stage_frozen_parameters` /
    :func:`~di2_trl.policies.decayed_parameters`): ``LM_PARTS: tuple[str, ...]`` — the submodules that stand
    for the frozen pre-trained language model (they stay frozen after pre-training); ``XATTN: str`` — the
    submodule of the gated cross-attention, whose linear weights get weight decay. A fusion without them
    trains whole and gets no weight decay."""

    def forward(self, text: torch.Tensor, text_mask: torch.Tensor, visual: torch.Tensor,
                visual_mask: torch.Tensor) -> torch.Tensor: ...


@runtime_checkable
class HeadSlot(Protocol):
    """Policy head over a history window of per-frame features ``x [B, T, in_dim]``.

    - ``in_dim: int`` — the per-frame feature size (``cfg.width`` + ``head.proprio_inputs`` with ``use_proprio``);
      the deployment primer allocates the rolling window ``[T, in_dim]`` from it.
    - ``forward(x [*B, T, in_dim], mask bool [*B, T] | None) -> (pose [*B, T, 6] in [-1, 1],
      gripper_logit [*B, T, 1])``. Training windows start with padding at episode starts
      (``mask`` False there, valid frames after); the output at a valid frame may only depend on the
      valid frames up to it (causal).
    - optional ``last(window [B, T, in_dim], n int64 [B, 1]) -> (pose [B, 6], gripper_logit [B, 1])``:
      the output at frame ``n - 1`` of a window whose ``n`` valid frames are at the front (the
      deployment's rolling window). Without it the deployment head shifts the valid frames to the end,
      calls ``forward`` with the matching mask and takes the last frame (:func:`last_from_forward`).
    """

    in_dim: int

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]: ...


SLOT_PROTOCOLS: dict[str, type] = {
    "vit": ViTSlot, "text": TextSlot, "proj_rgb": ProjectorSlot, "proj_depth": ProjectorSlot, "dcm": DCMSlot,
    "codebook": CodebookSlot, "fusion": FusionSlot, "head": HeadSlot,
}


def check_component(slot: str, module: nn.Module, where: str) -> None:
    """Raise ``TypeError`` naming ``where`` when a core module lacks what ``slot``'s contract needs
    (a ``forward``; the head's ``in_dim``)."""
    if slot not in SLOT_PROTOCOLS:
        raise KeyError(f"unknown component slot '{slot}'; slots: {list(SLOTS)}")
    if type(module).forward is nn.Module.forward:
        raise TypeError(f"{where}: {type(module).__name__} defines no forward(); the '{slot}' slot calls "
                        f"{SLOT_PROTOCOLS[slot].__name__}.forward (see di2_trl/modules/contracts.py)")
    if slot == "head" and (isinstance(getattr(module, "in_dim", None), bool)
                           or not isinstance(getattr(module, "in_dim", None), int)):
        raise TypeError(f"{where}: {type(module).__name__} has no int attribute 'in_dim' (the per-frame feature "
                        f"size the deployment window is allocated with; HeadSlot), got "
                        f"{getattr(module, 'in_dim', None)!r}")


def usage_stats(indices: torch.Tensor) -> dict[str, torch.Tensor]:
    """``perplexity`` exp(−Σ p log p) of the code frequencies ``p`` of ``indices``, and ``used_codes``."""
    flat = indices.reshape(-1)
    p = torch.bincount(flat).float() / max(1, flat.numel())
    return {"perplexity": torch.exp(-(p * torch.log(p + 1e-10)).sum()),
            "used_codes": torch.tensor(float(torch.unique(flat).numel()))}


def last_from_forward(head: nn.Module, window: torch.Tensor, n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The head's output at frame ``n - 1`` of a front-aligned window, through its training ``forward``:
    the ``n`` valid frames are moved to the end (padding first, as in a training window) and masked."""
    b, t, _ = window.shape
    shift = (t - n).reshape(b, 1)  # number of padding frames at the front
    pos = torch.arange(t, device=window.device).unsqueeze(0)
    src = (pos - shift).clamp(min=0)
    shifted = window.gather(1, src.unsqueeze(-1).expand_as(window))
    mask = pos >= shift
    pose, logit = head(shifted, mask)
    return pose[:, -1], logit[:, -1]


def batch_scalar(value: torch.Tensor, key: Any, who: str) -> torch.Tensor:
    """The scalar a component wrote broadcast over the batch dims (any element: they are one value)."""
    flat = value.reshape(-1)
    if flat.numel() == 0:
        raise ValueError(f"{who}: {key!r} is empty (an empty batch has no {key!r})")
    return flat[0]


def broadcast_scalars(values: Mapping[str, torch.Tensor], batch_size: torch.Size) -> dict[str, torch.Tensor]:
    """Scalars as tensors of ``batch_size`` (expanded views), so they can live in a batched TensorDict."""
    out = {}
    for name, v in values.items():
        v = torch.as_tensor(v)
        if v.numel() != 1:
            raise ValueError(f"codebook statistic '{name}' must be a scalar, got shape {list(v.shape)}")
        out[name] = v.reshape(()).expand(batch_size)
    return out


__all__ = [
    "SLOTS", "SLOT_PROTOCOLS", "CodebookSlot", "DCMSlot", "FusionSlot", "HeadSlot", "ProjectorSlot", "TextSlot",
    "ViTSlot", "batch_scalar", "broadcast_scalars", "check_component", "last_from_forward",
    "usage_stats",
]
