"""Building blocks shared by the components: attention, FFN, per-camera application."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn


def check_last_dims(x: torch.Tensor, expected: Sequence[int | None], what: str) -> None:
    """Raise a ValueError naming ``what`` when the trailing dims of ``x`` differ from ``expected``."""
    n = len(expected)
    got = tuple(x.shape[-n:]) if x.dim() >= n else tuple(x.shape)
    if x.dim() < n or any(e is not None and g != e for g, e in zip(got, expected, strict=True)):
        want = ", ".join("*" if e is None else str(e) for e in expected)
        raise ValueError(f"{what}: expected trailing shape [{want}], got {list(x.shape)}")


class FreezableEncoder(nn.Module):
    """An image encoder that can be frozen; a frozen one stays in eval mode, so its output equals the
    features cached from it (the ``vit`` slot's built-in components share this)."""

    def freeze(self) -> FreezableEncoder:
        self.requires_grad_(False)
        return self.eval()

    @property
    def frozen(self) -> bool:
        return not any(p.requires_grad for p in self.parameters())

    def train(self, mode: bool = True) -> FreezableEncoder:
        return super().train(mode and not self.frozen)


class FeedForward(nn.Module):
    """Pre-LN FFN (×ff_mult, GELU) as in the Perceiver Resampler of Flamingo."""

    def __init__(self, dim: int, mult: int = 4) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(dim), nn.Linear(dim, dim * mult), nn.GELU(), nn.Linear(dim * mult, dim)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class Attention(nn.Module):
    """Multi-head attention on ``F.scaled_dot_product_attention``; queries and keys may differ."""

    def __init__(self, dim: int, heads: int, dim_head: int, kv_dim: int | None = None) -> None:
        super().__init__()
        inner = heads * dim_head
        self.heads = heads
        self.to_q = nn.Linear(dim, inner, bias=False)
        self.to_kv = nn.Linear(kv_dim or dim, 2 * inner, bias=False)
        self.to_out = nn.Linear(inner, dim, bias=False)

    def forward(self, x: torch.Tensor, context: torch.Tensor, key_mask: torch.Tensor | None = None) -> torch.Tensor:
        # x [B, Nq, D], context [B, Nk, Dk], key_mask bool [B, Nk] (True = attend)
        b, nq, _ = x.shape
        q = self.to_q(x).view(b, nq, self.heads, -1).transpose(1, 2)
        k, v = self.to_kv(context).view(b, context.shape[1], 2, self.heads, -1).permute(2, 0, 3, 1, 4)
        mask = None if key_mask is None else key_mask[:, None, None, :]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.to_out(out.transpose(1, 2).reshape(b, nq, -1))


def flatten_batch(x: torch.Tensor, event_dims: int) -> tuple[torch.Tensor, torch.Size]:
    """Fold any leading batch dims into one; return the folded tensor and the leading shape."""
    lead = x.shape[: x.dim() - event_dims]
    return x.reshape(-1, *x.shape[x.dim() - event_dims :]), lead


class PerKey(nn.Module):
    """Apply one core to several inputs (one per camera) with shared weights.

    Inputs of equal shape are stacked on a new leading dim and run through the core in one call (fewer kernel launches
    at batch 1, which dominates the control-step latency on a CPU).
    """

    def __init__(self, core: nn.Module) -> None:
        super().__init__()
        self.core = core

    def forward(self, *xs: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, ...]:
        if len(xs) > 1 and all(x.shape == xs[0].shape for x in xs):
            outs = tuple(self.core(torch.stack(xs, 0)).unbind(0))
        else:
            outs = tuple(self.core(x) for x in xs)
        return outs[0] if len(outs) == 1 else outs
