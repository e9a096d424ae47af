"""Perceiver Resampler (Flamingo): learned latents attend to concat(media, latents); Proj_rgb / Proj_depth."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from di2_trl.modules.common import Attention, FeedForward, PerKey, check_last_dims, flatten_batch
from di2_trl.modules.config import PerceiverConfig


class PerceiverAttention(nn.Module):
    """Pre-LN cross-attention whose keys/values are the media followed by the latents themselves."""

    def __init__(self, dim: int, heads: int, dim_head: int) -> None:
        super().__init__()
        self.norm_media = nn.LayerNorm(dim)
        self.norm_latents = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, dim_head)

    def forward(self, media: torch.Tensor, latents: torch.Tensor) -> torch.Tensor:
        lat = self.norm_latents(latents)
        return self.attn(lat, torch.cat([self.norm_media(media), lat], dim=1))


class PerceiverResampler(nn.Module):
    """``[..., N, dim_in]`` media tokens → ``[..., latents, width]`` tokens."""

    def __init__(self, cfg: PerceiverConfig, dim_in: int, width: int) -> None:
        super().__init__()
        self.dim_in = dim_in
        self.in_proj = nn.Identity() if dim_in == width else nn.Linear(dim_in, width)
        self.latents = nn.Parameter(torch.randn(cfg.latents, width) * 0.02)
        self.layers = nn.ModuleList(
            nn.ModuleList([PerceiverAttention(width, cfg.heads, cfg.dim_head), FeedForward(width, cfg.ff_mult)])
            for _ in range(cfg.layers)
        )
        self.norm = nn.LayerNorm(width)

    def forward(self, media: torch.Tensor) -> torch.Tensor:
        check_last_dims(media, (None, self.dim_in), "perceiver input tokens")
        x, lead = flatten_batch(media.float(), 2)  # cached ViT features are fp16
        x = self.in_proj(x)
        lat = self.latents.expand(x.shape[0], -1, -1)
        for attn, ff in self.layers:
            lat = lat + attn(x, lat)
            lat = lat + ff(lat)
        out = self.norm(lat)
        return out.reshape(*lead, *out.shape[1:])


def perceiver_module(core: nn.Module, in_keys: Sequence, out_keys: Sequence) -> TensorDictModule:
    return TensorDictModule(PerKey(core), in_keys=list(in_keys), out_keys=list(out_keys))
