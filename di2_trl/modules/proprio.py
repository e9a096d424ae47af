"""The proprioception the head reads (``head.use_proprio``): a subset of ``keys.PROPRIO``, normalised with the
training data's per-dimension range, with whole-vector dropout in training against copycat behaviour.

- **Selection** (``head.proprio_select``): the indices of ``PROPRIO [proprio_dim]`` the head reads; empty = all.
  ``PROPRIO_EE_GRIPPER`` (0..7) is the end-effector position (3), quaternion wxyz (4) and the gripper opening (1).
- **Normalisation** (``head.proprio_low`` / ``head.proprio_high``, one value per selected dim): min/max of the
  training data to [−1, 1], as the action normalisation (:class:`~di2_trl.modules.head.PoseNorm`):
  ``(p − (high + low) / 2) / ((high − low) / 2)``. A dimension with no spread (``high = low``: a gripper that never
  moves) keeps scale 1, so it maps to ``p − low`` (0 on the data) and never to inf/NaN. Empty bounds: raw values
  (every config before these keys). The bounds live in the model config, so checkpoints carry them.
- **Dropout** (``head.proprio_dropout = p``): in training mode each frame's whole selected vector is replaced by
  zeros (the middle of the data's range) with probability p — the policy cannot rely on copying its own state
  (the copycat problem of behaviour cloning with history, Wen et al. 2020). Eval mode and every deployment chain
  never drop.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from di2_trl import keys
from di2_trl.modules.config import HeadConfig
from di2_trl.modules.head import MinMaxNorm


class ProprioInput(nn.Module):
    """``PROPRIO [..., proprio_dim]`` → the selected, normalised, (in training) dropped-out ``[..., P_sel]``."""

    def __init__(self, dim: int, select: Sequence[int] = (), low: Sequence[float] = (), high: Sequence[float] = (),
                 dropout: float = 0.0) -> None:
        super().__init__()
        self.dim, self.select = int(dim), [int(i) for i in select]
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"head.proprio_dropout = {dropout} must be in [0, 1)")
        # one bound per selected dimension (per proprio dimension when none is selected)
        self.norm = MinMaxNorm(low, high, dim=len(self.select) or self.dim, name="head.proprio")
        self.normalized, self.p = self.norm.enabled, float(dropout)

    @classmethod
    def from_config(cls, head: HeadConfig, *, training: bool) -> ProprioInput:
        """The head's proprio step; a deployment chain's (``training=False``) has no dropout at all."""
        return cls(head.proprio_dim, head.proprio_select, head.proprio_low, head.proprio_high,
                   head.proprio_dropout if training else 0.0)

    @property
    def is_identity(self) -> bool:
        """Whether it passes the raw vector through unchanged (the chain before these keys: no step)."""
        return not self.select and not self.normalized and self.p == 0.0

    def forward(self, proprio: torch.Tensor) -> torch.Tensor:
        if proprio.shape[-1] != self.dim:
            raise ValueError(f"{keys.PROPRIO!r}: last dim {proprio.shape[-1]} != head.proprio_dim = {self.dim}; "
                             f"got shape {list(proprio.shape)}")
        x = proprio.float()
        if self.select:
            x = x[..., self.select]
        x = self.norm.normalize(x)
        if self.training and self.p > 0:
            keep = torch.rand(x.shape[:-1], device=x.device) >= self.p
            x = x * keep.unsqueeze(-1).to(x.dtype)
        return x


def proprio_module(head: HeadConfig, *, training: bool) -> TensorDictModule | None:
    """``PROPRIO`` → ``PROPRIO_IN``; None where the head reads the raw vector unchanged (no step, as before)."""
    core = ProprioInput.from_config(head, training=training)
    if core.is_identity:
        return None
    return TensorDictModule(core, in_keys=[keys.PROPRIO], out_keys=[keys.PROPRIO_IN])
