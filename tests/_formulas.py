"""Plain-torch reference formulas for the formula tests (tests/test_formulas_*.py).

Each is written from the equations (METHOD.md, Flamingo's Perceiver Resampler, standard multi-head
attention), never by calling the module under test: the tests compare a module's output with these,
computed from the module's own weights.
"""

from __future__ import annotations

import math

import torch
from torch import nn

EPS = 1e-5  # nn.LayerNorm's default


def randomise(module: nn.Module, seed: int = 0) -> nn.Module:
    """Give every parameter a distinct random value (LayerNorm gains around 1, so that swapping two norms,
    dropping a bias or a gain changes the output; the default init would hide it)."""
    g = torch.Generator().manual_seed(seed)
    gains = {id(m.weight) for m in module.modules() if isinstance(m, nn.LayerNorm)}
    with torch.no_grad():
        for p in module.parameters():
            noise = torch.randn(p.shape, generator=g)
            p.copy_(1.0 + 0.3 * noise if id(p) in gains else 0.3 * noise)
    return module


def layer_norm(x: torch.Tensor, ln: nn.LayerNorm) -> torch.Tensor:
    mu = x.mean(-1, keepdim=True)
    var = ((x - mu) ** 2).mean(-1, keepdim=True)
    return (x - mu) / torch.sqrt(var + EPS) * ln.weight + ln.bias


def linear(x: torch.Tensor, lin: nn.Linear) -> torch.Tensor:
    out = x @ lin.weight.t()
    return out if lin.bias is None else out + lin.bias


def gelu(x: torch.Tensor) -> torch.Tensor:
    return 0.5 * x * (1.0 + torch.erf(x / math.sqrt(2.0)))


def feed_forward(x: torch.Tensor, ff: nn.Module) -> torch.Tensor:
    """Pre-LN FFN: LN → Linear (×mult) → GELU → Linear; ``ff.net`` = (LayerNorm, Linear, GELU, Linear)."""
    ln, lin1, _, lin2 = ff.net
    return linear(gelu(linear(layer_norm(x, ln), lin1)), lin2)


def attention(x: torch.Tensor, context: torch.Tensor, attn: nn.Module, heads: int,
              key_mask: torch.Tensor | None = None) -> torch.Tensor:
    """softmax(q kᵀ / √d_head) v per head, heads concatenated, then the output projection.

    q = x W_q, [k ‖ v] = context W_kv (first half of W_kv's rows: keys, second half: values)."""
    inner = attn.to_q.weight.shape[0]
    dh = inner // heads
    q = x @ attn.to_q.weight.t()
    kv = context @ attn.to_kv.weight.t()
    k, v = kv[..., :inner], kv[..., inner:]
    outs = []
    for h in range(heads):
        sl = slice(h * dh, (h + 1) * dh)
        scores = q[..., sl] @ k[..., sl].transpose(-1, -2) / math.sqrt(dh)
        if key_mask is not None:
            scores = scores.masked_fill(~key_mask[:, None, :], float("-inf"))
        w = torch.exp(scores - scores.amax(-1, keepdim=True))
        w = w / w.sum(-1, keepdim=True)
        outs.append(w @ v[..., sl])
    return torch.cat(outs, -1) @ attn.to_out.weight.t()


def resampler_layer(media: torch.Tensor, latents: torch.Tensor, attn_block: nn.Module, ff: nn.Module,
                    heads: int) -> torch.Tensor:
    """One Perceiver-Resampler layer (Flamingo): the latents (queries) attend to [media ‖ latents], both
    layer-normed (media with its own norm); residual; pre-LN FFN; residual."""
    lat_n = layer_norm(latents, attn_block.norm_latents)
    kv = torch.cat([layer_norm(media, attn_block.norm_media), lat_n], 1)
    latents = latents + attention(lat_n, kv, attn_block.attn, heads)
    return latents + feed_forward(latents, ff)
