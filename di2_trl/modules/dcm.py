"""Depth Completion Module: learnable tokens P query [Q_i ‖ f_rgb] through N cross-attention + FFN layers.

``P = Q_0``; ``Q_N`` are the predicted depth tokens. The ablation replaces it by a token-wise MLP.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from di2_trl.modules.common import FeedForward, PerKey, check_last_dims, flatten_batch
from di2_trl.modules.config import DCMConfig
from di2_trl.modules.perceiver import PerceiverAttention


class DCM(nn.Module):
    """``[..., N, dim_in]`` RGB tokens → ``[..., k, width]`` predicted depth tokens."""

    def __init__(self, cfg: DCMConfig, dim_in: int, width: int, tokens: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.dim_in = dim_in
        self.in_proj = nn.Identity() if dim_in == width else nn.Linear(dim_in, width)
        self.queries = nn.Parameter(torch.randn(tokens, width) * 0.02)
        self.layers = nn.ModuleList(
            nn.ModuleList([PerceiverAttention(width, cfg.heads, cfg.dim_head), FeedForward(width, cfg.ff_mult)])
            for _ in range(cfg.layers)
        )
        # Proj_depth ends with a LayerNorm: predicting in the same normalised space eases the MSE
        self.norm = nn.LayerNorm(width)

    def forward(self, rgb_tokens: torch.Tensor) -> torch.Tensor:
        check_last_dims(rgb_tokens, (None, self.dim_in), "DCM input (RGB tokens)")
        if self.cfg.detach_input:
            rgb_tokens = rgb_tokens.detach()
        f, lead = flatten_batch(rgb_tokens.float(), 2)
        f = self.in_proj(f)
        q = self.queries.expand(f.shape[0], -1, -1)
        for attn, ff in self.layers:
            q = q + attn(f, q)  # keys/values = [Q_i ‖ f_rgb]
            q = q + ff(q)
        out = self.norm(q)
        return out.reshape(*lead, *out.shape[1:])


class MLPCompletion(nn.Module):
    """Ablation (no DCM): a token-wise MLP from RGB tokens to depth tokens (needs k = N).

    ``shape="release"`` is the release's (``pred_depth.py``, ``pred_type="linear"``): d → d/2, ReLU, → d, on
    the Proj_rgb tokens, no norm. ``"wide"`` is this project's earlier one (LayerNorm, d → d·ff_mult, GELU,
    → d, LayerNorm), kept as the ``mlp_wide`` component for checkpoints trained with it."""

    def __init__(self, cfg: DCMConfig, dim_in: int, width: int, tokens: int,
                 shape: Literal["release", "wide"] = "release") -> None:
        super().__init__()
        self.cfg = cfg
        self.dim_in = dim_in
        if shape == "release":
            hidden = max(1, width // 2)
            self.net = nn.Sequential(nn.Linear(dim_in, hidden), nn.ReLU(), nn.Linear(hidden, width))
        elif shape == "wide":
            self.net = nn.Sequential(
                nn.LayerNorm(dim_in), nn.Linear(dim_in, width * cfg.ff_mult), nn.GELU(),
                nn.Linear(width * cfg.ff_mult, width), nn.LayerNorm(width),
            )
        else:
            raise ValueError(f"MLPCompletion: shape must be 'release' or 'wide', got {shape!r}")

    def forward(self, rgb_tokens: torch.Tensor) -> torch.Tensor:
        check_last_dims(rgb_tokens, (None, self.dim_in), "MLP completion input (RGB tokens)")
        if self.cfg.detach_input:
            rgb_tokens = rgb_tokens.detach()
        return self.net(rgb_tokens.float())


def dcm_module(core: nn.Module, in_keys: Sequence, out_keys: Sequence) -> TensorDictModule:
    return TensorDictModule(PerKey(core), in_keys=list(in_keys), out_keys=list(out_keys))
