"""How the fusion's output reaches the head: one max-pooled vector (the paper's) or a learned-query attention pool.

The fusion (:mod:`di2_trl.modules.fusion`) runs over the *text* positions only: its last hidden states
``LM_HIDDEN [L, D]`` are the instruction tokens after they cross-attended to the visual tokens, and the visual
tokens themselves (the perceiver latents of every camera, ``VISUAL_TOKENS [M, D]``) are not among them. The max-pool
(``head.pool = "max"``) therefore sees the image only through what L text positions picked up. ``head.pool =
"attention"`` lets the head see every latent token: ``Q = head.pool_queries`` learned queries cross-attend over the
text positions' hidden states *and* the visual tokens (a modality dropout's removed tokens and the text padding
masked), and their outputs, concatenated, are projected back to ``FUSED [D]``, so the head's input size does not
change with the choice.

For query q over the context ``c = LayerNorm([h_1..h_L, v_1..v_M])`` (valid positions only):
``a_q = softmax_j(q·W_k c_j / √D)``, ``o_q = Σ_j a_q,j W_v c_j``, ``FUSED = W_o [o_1; …; o_Q] + b_o``.
"""

from __future__ import annotations

import math

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from di2_trl import keys
from di2_trl.modules.head import pool_module


class AttentionPool(nn.Module):
    """``Q`` learned queries over the fusion's text hidden states and the visual tokens → ``[..., D]``."""

    def __init__(self, width: int, queries: int = 1) -> None:
        super().__init__()
        self.width, self.n_queries = width, queries
        self.queries = nn.Parameter(torch.randn(queries, width) * width ** -0.5)
        self.norm = nn.LayerNorm(width)
        self.to_k = nn.Linear(width, width, bias=False)
        self.to_v = nn.Linear(width, width, bias=False)
        self.to_out = nn.Linear(queries * width, width)

    def forward(self, hidden: torch.Tensor, text_mask: torch.Tensor, visual: torch.Tensor,
                visual_mask: torch.Tensor) -> torch.Tensor:
        """hidden [..., L, D], text_mask [..., L], visual [..., M, D], visual_mask [..., M] → [..., D]."""
        for what, x in (("fusion hidden states", hidden), ("visual tokens", visual)):
            if x.shape[-1] != self.width:
                raise ValueError(f"head.pool = 'attention': {what} have width {x.shape[-1]}, the pool was built for "
                                 f"{self.width}; got shape {list(x.shape)}")
        lead = torch.broadcast_shapes(hidden.shape[:-2], visual.shape[:-2])
        ctx = torch.cat([hidden.float().expand(*lead, *hidden.shape[-2:]),
                         visual.float().expand(*lead, *visual.shape[-2:])], -2)
        mask = torch.cat([text_mask.bool().expand(*lead, text_mask.shape[-1]),
                          visual_mask.bool().expand(*lead, visual_mask.shape[-1])], -1)
        # a row with nothing valid would give NaN weights; it attends to every position instead
        mask = mask | ~mask.any(-1, keepdim=True)
        c = self.norm(ctx)
        scores = torch.einsum("qd,...jd->...qj", self.queries, self.to_k(c)) / math.sqrt(self.width)
        attn = scores.masked_fill(~mask.unsqueeze(-2), float("-inf")).softmax(-1)
        out = torch.einsum("...qj,...jd->...qd", attn, self.to_v(c))
        return self.to_out(out.flatten(-2))


def make_pool(kind: str, width: int, queries: int = 1) -> AttentionPool | None:
    """The trained pooling module of ``head.pool`` (none for ``"max"``, which has no parameters)."""
    if kind == "max":
        return None
    if kind == "attention":
        return AttentionPool(width, queries)
    raise ValueError(f"head.pool = {kind!r}: expected 'max' or 'attention'")


def pool_step(pool: nn.Module | None) -> TensorDictModule:
    """The chain's pooling step: ``LM_HIDDEN`` (+ ``VISUAL_TOKENS`` for the attention pool) → ``FUSED``."""
    if pool is None:
        return pool_module()
    return TensorDictModule(pool, in_keys=[keys.LM_HIDDEN, keys.TEXT_MASK, keys.VISUAL_TOKENS, keys.VISUAL_MASK],
                            out_keys=[keys.FUSED])
