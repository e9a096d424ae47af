"""The attention formulas of Proj_rgb / Proj_depth (Perceiver Resampler) and of the DCM, against plain torch.

METHOD.md: the perceivers' latents, and the DCM's learnable tokens P = Q_0, are the queries; the keys and
values are the concatenation of the input tokens and the current queries ([f_rgb ‖ Q_i]; the order of the
keys does not change attention); N layers of cross-attention + FFN; Q_N (after a final LayerNorm) is the
output. Every weight (LayerNorm gains included) is randomised so that a swapped norm or a dropped term shows.
"""

from __future__ import annotations

import pytest
import torch
from torch import nn

from di2_trl.modules.common import Attention, FeedForward, PerKey, check_last_dims
from di2_trl.modules.config import DCMConfig, PerceiverConfig, ViTConfig
from di2_trl.modules.dcm import DCM, MLPCompletion
from di2_trl.modules.fusion import VisualTokens
from di2_trl.modules.perceiver import PerceiverAttention, PerceiverResampler
from di2_trl.modules.vit import ViT
from tests._formulas import attention, gelu, layer_norm, linear, randomise, resampler_layer

HEADS, DIM_HEAD = 2, 3


def _close(a: torch.Tensor, b: torch.Tensor) -> None:
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_attention_is_scaled_dot_product_per_head_with_a_key_mask():
    torch.manual_seed(0)
    attn = randomise(Attention(8, HEADS, DIM_HEAD, kv_dim=5))
    assert attn.to_q.weight.shape == (HEADS * DIM_HEAD, 8) and attn.to_kv.weight.shape == (2 * HEADS * DIM_HEAD, 5)
    assert attn.to_out.weight.shape == (8, HEADS * DIM_HEAD)
    x, ctx = torch.randn(2, 3, 8), torch.randn(2, 4, 5)
    mask = torch.tensor([[True, False, True, True], [False, False, True, False]])
    _close(attn(x, ctx, mask), attention(x, ctx, attn, HEADS, mask))
    _close(attn(x, ctx), attention(x, ctx, attn, HEADS))


def test_feed_forward_is_pre_ln_gelu_with_the_width_multiplier():
    ff = randomise(FeedForward(6, mult=3))
    ln, lin1, _, lin2 = ff.net
    assert (lin1.in_features, lin1.out_features, lin2.out_features) == (6, 18, 6)
    x = torch.randn(2, 4, 6)
    _close(ff(x), linear(gelu(linear(layer_norm(x, ln), lin1)), lin2))


def test_perceiver_latents_attend_to_the_media_and_themselves():
    block = randomise(PerceiverAttention(8, HEADS, DIM_HEAD))
    media, lat = torch.randn(2, 5, 8), torch.randn(2, 3, 8)
    lat_n = layer_norm(lat, block.norm_latents)
    kv = torch.cat([layer_norm(media, block.norm_media), lat_n], 1)
    _close(block(media, lat), attention(lat_n, kv, block.attn, HEADS))
    # the latents' own keys matter: attention over the media alone is another value
    media_only = attention(lat_n, layer_norm(media, block.norm_media), block.attn, HEADS)
    assert (block(media, lat) - media_only).abs().max() > 1e-2


@pytest.mark.parametrize("dim_in", [6, 8])  # 6: a Linear input projection to the width; 8: none
def test_perceiver_resampler_is_flamingos(dim_in):
    cfg = PerceiverConfig(layers=2, latents=3, heads=HEADS, dim_head=DIM_HEAD, ff_mult=2)
    p = randomise(PerceiverResampler(cfg, dim_in, 8), seed=1)
    assert p.latents.shape == (3, 8) and len(p.layers) == 2
    assert isinstance(p.in_proj, nn.Identity) == (dim_in == 8)
    media = torch.randn(2, 3, 7, dim_in).half()  # [B, T, N, D_vit] as cached (fp16)
    out = p(media)
    assert out.dtype == torch.float32 and out.shape == (2, 3, 3, 8)
    x = media.float().reshape(6, 7, dim_in)
    x = x if dim_in == 8 else linear(x, p.in_proj)
    lat = p.latents.expand(6, -1, -1)
    for block, ff in p.layers:
        assert ff.net[1].out_features == 2 * 8
        lat = resampler_layer(x, lat, block, ff, HEADS)
    _close(out, layer_norm(lat, p.norm).reshape(2, 3, 3, 8))


@pytest.mark.parametrize("dim_in", [6, 8])  # 6: dcm.input = vit (ViT width ≠ token width); 8: proj_rgb
def test_dcm_queries_attend_to_the_rgb_tokens_and_themselves(dim_in):
    cfg = DCMConfig(layers=2, heads=HEADS, dim_head=DIM_HEAD, ff_mult=2)
    dcm = randomise(DCM(cfg, dim_in, 8, tokens=5), seed=2)
    assert dcm.queries.shape == (5, 8) and len(dcm.layers) == 2  # P = Q_0: k = 5 learnable tokens
    assert isinstance(dcm.in_proj, nn.Identity) == (dim_in == 8)
    f_rgb = torch.randn(2, 3, 4, dim_in)  # [B, T, N, D]: k (5) need not equal N (4)
    out = dcm(f_rgb)
    assert out.shape == (2, 3, 5, 8)
    f = f_rgb.reshape(6, 4, dim_in)
    f = f if dim_in == 8 else linear(f, dcm.in_proj)
    q = dcm.queries.expand(6, -1, -1)
    for block, ff in dcm.layers:  # Q_{i+1} = Q_i + Attn(Q_i, [f_rgb ‖ Q_i]); Q_{i+1} += FFN(Q_{i+1})
        assert ff.net[1].out_features == 2 * 8
        q = resampler_layer(f, q, block, ff, HEADS)
    _close(out, layer_norm(q, dcm.norm).reshape(2, 3, 5, 8))


def test_mlp_completion_is_token_wise():
    # the release's (pred_depth.py, pred_type="linear"): d → d/2, ReLU, → d on each token, no norm
    mlp = randomise(MLPCompletion(DCMConfig(), 6, 8, tokens=4), seed=3)
    lin1, _, lin2 = mlp.net
    assert (lin1.in_features, lin1.out_features, lin2.out_features) == (6, 4, 8)
    x = torch.randn(2, 4, 6, requires_grad=True)
    out = mlp(x)
    _close(out, linear(torch.relu(linear(x, lin1)), lin2))
    out.sum().backward()
    assert x.grad is None  # detach_input: sg(f_rgb)
    with pytest.raises(ValueError, match=r"MLP completion input.*\[\*, 6\].*\[2, 4, 8\]"):
        mlp(torch.randn(2, 4, 8))
    # the project's earlier, wider one: LayerNorm, d → d·ff_mult, GELU, → d, LayerNorm
    wide = randomise(MLPCompletion(DCMConfig(ff_mult=2), 6, 8, tokens=4, shape="wide"), seed=4)
    ln_in, lin1, _, lin2, ln_out = wide.net
    assert (lin1.in_features, lin1.out_features, lin2.out_features) == (6, 16, 8)
    _close(wide(x), layer_norm(linear(gelu(linear(layer_norm(x, ln_in), lin1)), lin2), ln_out))


def test_per_key_applies_one_core_to_every_camera():
    lin = randomise(nn.Linear(3, 2))
    a, b, c = torch.randn(4, 3), torch.randn(4, 3), torch.randn(5, 3)
    for xs in ((a, b), (a, c)):  # equal shapes run stacked, unequal ones one by one
        outs = PerKey(lin)(*xs)
        assert len(outs) == 2
        for out, x in zip(outs, xs, strict=True):
            _close(out, linear(x, lin))
    _close(PerKey(lin)(a), linear(a, lin))  # one input: the tensor itself, not a tuple


def test_learned_queries_start_small():
    torch.manual_seed(0)
    visual = VisualTokens([f"rgb/{i}" for i in range(64)], 128, prompts=True)
    for q in (PerceiverResampler(PerceiverConfig(latents=64), 128, 128).latents,
              DCM(DCMConfig(), 128, 128, tokens=64).queries, visual.slot_embed, visual.prompts):
        q = q.detach()
        assert q.shape[-1] == 128 and 0.016 < float(q.std()) < 0.024 and abs(float(q.mean())) < 0.004


def test_input_checks_name_the_module_and_the_shapes():
    cases = [(PerceiverResampler(PerceiverConfig(), 6, 8), "perceiver input tokens"),
             (DCM(DCMConfig(), 6, 8, tokens=3), r"DCM input \(RGB tokens\)"),
             (MLPCompletion(DCMConfig(), 6, 8, tokens=3), r"MLP completion input \(RGB tokens\)")]
    for module, what in cases:
        with pytest.raises(ValueError, match=rf"^{what}: expected trailing shape \[\*, 6\], got \[2, 7, 8\]$"):
            module(torch.randn(2, 7, 8))
    with pytest.raises(ValueError, match=r"^x: expected trailing shape \[\*, 6\], got \[6\]$"):
        check_last_dims(torch.zeros(6), (None, 6), "x")  # fewer dims than expected


def test_feed_forward_default_width_and_freezable_encoders():
    assert FeedForward(6).net[1].out_features == 24  # ×4, Flamingo's
    vit = ViT(ViTConfig(image_size=16, patch=8, width=8, depth=1, heads=2, freeze=False))
    assert vit.train().training and not vit.frozen  # a trainable encoder trains
    assert not vit.freeze().train().training  # a frozen one stays in eval mode
