"""The fusion ("VLM") and policy-head formulas against plain torch: Flamingo's tanh-gated cross-attention,
the LM-side blocks, the visual-token assembly (slot embeddings, MM Prompt's prompts, modality masks), the
max-pool over the text and the LSTM head (pose through tanh, gripper logit)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from di2_trl import keys
from di2_trl.modules.config import FusionConfig, HeadConfig
from di2_trl.modules.fusion import (
    DEPTH_ONLY,
    RGB_ONLY,
    RGBD,
    GatedCrossAttentionBlock,
    GatedFusion,
    LMBlock,
    ModalityDropout,
    VisualTokens,
    VisualTokensModule,
)
from di2_trl.modules.head import ActionHead, HeadInput, MaskedMaxPool, RecurrentActionHead
from tests._formulas import attention, feed_forward, layer_norm, linear, randomise

HEADS = 2


def _close(a: torch.Tensor, b: torch.Tensor) -> None:
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def _xattn(x, media, mask, blk):
    """Flamingo: x += tanh(α_attn)·Attn(LN(x), media); x += tanh(α_ff)·FFN(x)."""
    x = x + attention(layer_norm(x, blk.norm), media, blk.attn, HEADS, mask) * torch.tanh(blk.attn_gate)
    return x + feed_forward(x, blk.ff) * torch.tanh(blk.ff_gate)


def _lm(x, mask, blk):
    h = layer_norm(x, blk.norm)
    x = x + attention(h, h, blk.attn, HEADS, mask)
    return x + feed_forward(x, blk.ff)


def test_gated_cross_attention_block():
    blk = randomise(GatedCrossAttentionBlock(8, HEADS, 3, 2, gate_init=0.0))
    assert blk.attn_gate.item() != 0 and blk.ff_gate.item() != 0
    x, media = torch.randn(2, 4, 8), torch.randn(2, 5, 8)
    mask = torch.tensor([[True, True, False, True, False], [False, True, True, True, True]])
    _close(blk(x, media, mask), _xattn(x, media, mask, blk))
    # the gates start at gate_init: 0 (Flamingo) leaves the text unchanged
    closed = GatedCrossAttentionBlock(8, HEADS, 3, 2, gate_init=0.0)
    assert closed.attn_gate.item() == 0.0 and closed.ff_gate.item() == 0.0
    torch.testing.assert_close(closed(x, media, mask), x)
    assert blk.ff.net[1].out_features == 16  # ff_mult = 2
    assert GatedCrossAttentionBlock(8, HEADS, 3, 2).attn_gate.item() == 0.0  # the default is Flamingo's
    opened = GatedCrossAttentionBlock(8, HEADS, 3, 2, gate_init=0.7)
    assert opened.attn_gate.item() == opened.ff_gate.item() == pytest.approx(0.7)


def test_lm_block_is_pre_ln_self_attention_over_the_text():
    blk = randomise(LMBlock(8, HEADS, 3, 2), seed=1)
    x = torch.randn(2, 4, 8)
    mask = torch.tensor([[True, True, True, False], [True, False, False, False]])
    _close(blk(x, mask), _lm(x, mask, blk))
    assert blk.ff.net[1].out_features == 16  # ff_mult = 2


def test_gated_fusion_alternates_cross_attention_and_lm_blocks():
    cfg = FusionConfig(layers=2, heads=HEADS, dim_head=3, ff_mult=2)
    f = randomise(GatedFusion(cfg, 8), seed=2)
    assert len(f.xattn) == len(f.lm) == 2
    text, tm = torch.randn(2, 3, 4, 8), torch.ones(2, 3, 4, dtype=torch.bool)
    tm[..., 3] = False
    vis = torch.randn(2, 3, 5, 8)
    vm = torch.ones(2, 3, 5, dtype=torch.bool)
    vm[0, 0, 1:] = False
    vm[1, 2] = False  # no visible token: that row attends to all of them (not NaN)
    out = f(text, tm, vis, vm)
    x, tmf, v = text.reshape(6, 4, 8), tm.reshape(6, 4), vis.reshape(6, 5, 8)
    vmf = vm.reshape(6, 5).clone()
    vmf[5] = True
    for xa, lm in zip(f.xattn, f.lm, strict=True):
        x = _lm(_xattn(x, v, vmf, xa), tmf, lm)
    _close(out, layer_norm(x, f.norm).reshape(2, 3, 4, 8))


def test_visual_tokens_slot_embeddings_prompts_and_masks():
    core = randomise(VisualTokens(["rgb/front", "rgb/wrist", "depth/front", "depth/wrist"], 3, prompts=True))
    g = {n: torch.randn(2, 2, 3) for n in ("rgb/front", "rgb/wrist", "depth/wrist")}
    # a chain may feed fewer slots, in its own order: each group gets its own slot's embedding
    names = ["depth/wrist", "rgb/front"]
    mod = torch.tensor([RGB_ONLY, DEPTH_ONLY])
    tok, mask = core(names, [g[n] for n in names], mod, RGBD)
    emb = {n: core.slot_embed[i] for i, n in enumerate(core.slots)}
    expect = torch.cat([core.prompts[mod], g["depth/wrist"] + emb["depth/wrist"], g["rgb/front"] + emb["rgb/front"]], 1)
    _close(tok, expect)
    # RGB only drops the depth slots, depth only the RGB slots; the prompt is always visible
    assert mask.tolist() == [[True, False, False, True, True], [True, True, True, False, False]]
    tok, mask = core(["rgb/wrist"], [g["rgb/wrist"]], None, RGB_ONLY)  # deployment: the default modality's prompt
    _close(tok, torch.cat([core.prompts[[RGB_ONLY, RGB_ONLY]], g["rgb/wrist"] + emb["rgb/wrist"]], 1))
    assert mask.all()
    # a chain without the modality dropout ignores a modality key in the tensordict
    vt = VisualTokensModule(core, {"rgb/front": keys.rgb_tokens("front"), "depth/front": keys.depth_tokens("front")},
                            default_modality=RGBD)
    td = TensorDict({keys.rgb_tokens("front"): g["rgb/front"], keys.depth_tokens("front"): g["depth/wrist"],
                     keys.MODALITY: torch.tensor([RGB_ONLY, DEPTH_ONLY])}, batch_size=[2])
    vt(td)
    assert td[keys.VISUAL_MASK].all()
    _close(td[keys.VISUAL_TOKENS][:, 0], core.prompts[[RGBD, RGBD], 0])
    plain = VisualTokens(["rgb/front"], 3)
    assert plain.prompts is None
    _close(plain(["rgb/front"], [g["rgb/front"]], None, RGBD)[0], g["rgb/front"] + plain.slot_embed[0])


def test_masked_max_pool_and_head_input():
    h = torch.tensor([[[1.0, -5.0], [9.0, 2.0], [3.0, 4.0]]])
    mask = torch.tensor([[True, False, True]])
    torch.testing.assert_close(MaskedMaxPool()(h, mask), torch.tensor([[3.0, 4.0]]))
    fused, proprio = torch.randn(2, 4), torch.randn(2, 3)
    torch.testing.assert_close(HeadInput()(fused, proprio), torch.cat([fused, proprio], -1))
    torch.testing.assert_close(HeadInput()(fused), fused)


def _lstm(x, lstm):
    """One-layer LSTM (PyTorch's gate order i, f, g, o), zero initial state."""
    w_ih, w_hh, b = lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0 + lstm.bias_hh_l0
    hdim = w_hh.shape[1]
    h = c = x.new_zeros(x.shape[0], hdim)
    outs = []
    for t in range(x.shape[1]):
        i, f, g, o = (x[:, t] @ w_ih.t() + h @ w_hh.t() + b).split(hdim, -1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
        outs.append(h)
    return torch.stack(outs, 1)


def test_action_head_lstm_then_pose_tanh_and_gripper_logit():
    head = randomise(ActionHead(HeadConfig(hidden=8, layers=1, window=3), 5), seed=3).eval()
    assert head.lstm.hidden_size == 8 and head.lstm.dropout == 0.0
    assert [m.out_features for m in head.pose if hasattr(m, "out_features")] == [4, 6]
    x = torch.randn(2, 3, 5)
    pose, grip = head(x)
    h = _lstm(x, head.lstm)
    (p1, _, p2, _), (g1, _, g2) = head.pose, head.gripper
    _close(pose, torch.tanh(linear(torch.relu(linear(h, p1)), p2)))
    _close(grip, linear(torch.relu(linear(h, g1)), g2))
    deep = ActionHead(HeadConfig(hidden=8, layers=2, dropout=0.1), 5)
    assert deep.lstm.num_layers == 2 and deep.lstm.dropout == 0.1  # dropout between stacked layers only


def test_deployed_action_is_pose_and_the_gripper_sign():
    head = randomise(ActionHead(HeadConfig(hidden=8, layers=1, window=3), 5), seed=4).eval()
    rec = RecurrentActionHead(head, 3)
    x = torch.randn(6, 5)
    with torch.no_grad():  # centre the logits: both gripper signs occur
        head.gripper[2].bias -= head(x.unsqueeze(1))[1].mean()
    out = rec(TensorDict({keys.HEAD_IN: x}, batch_size=[6]))
    pose, logit = head(x.unsqueeze(1))
    _close(out[keys.POSE], pose[:, 0])
    grip = torch.where(logit[:, 0] > 0, 1.0, -1.0)
    assert (logit > 0).any() and (logit < 0).any()
    torch.testing.assert_close(out[keys.ACTION], torch.cat([pose[:, 0], grip], -1), rtol=1e-4, atol=1e-5)


def test_modality_dropout_defaults_and_thresholds():
    drop = ModalityDropout()
    assert (drop.p_rgb, drop.p_depth) == (0.3, 0.3)  # METHOD.md: u < 0.3 RGB only, u < 0.6 depth only, else both
    drop = ModalityDropout(0.2, 0.5, like=keys.rgb_tokens("front"))
    td = TensorDict({keys.rgb_tokens("front"): torch.zeros(7, 2, 1, 1)}, batch_size=[7, 2])
    torch.manual_seed(3)
    u = torch.rand(7)
    torch.manual_seed(3)
    mod = drop(td)[keys.MODALITY]
    expect = torch.where(u < 0.2, RGB_ONLY, torch.where(u < 0.7, DEPTH_ONLY, RGBD))
    assert mod.dtype == torch.long and mod.tolist() == expect[:, None].expand(7, 2).tolist()
    assert len(set(expect.tolist())) == 3  # all three cases occur in this draw


def test_fusion_config_reaches_its_blocks_and_inputs_are_checked():
    f = GatedFusion(FusionConfig(layers=1, heads=HEADS, dim_head=3, gate_init=0.5), 8)
    assert f.xattn[0].attn_gate.item() == f.xattn[0].ff_gate.item() == 0.5
    text, tm = torch.randn(2, 4, 8), torch.ones(2, 4, dtype=torch.bool)
    vis, vm = torch.randn(2, 5, 8), torch.ones(2, 5, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"^fusion text tokens: expected trailing shape \[\*, 8\], got \[2, 4, 6\]$"):
        f(torch.randn(2, 4, 6), tm, vis, vm)
    with pytest.raises(ValueError, match=r"^fusion visual tokens: expected trailing shape \[\*, 8\], got \[2, 5, 6\]$"):
        f(text, tm, torch.randn(2, 5, 6), vm)
    core = VisualTokens(["rgb/front"], 8)
    src = {"rgb/front": keys.rgb_tokens("front")}
    assert VisualTokensModule(core, src).in_keys == [keys.rgb_tokens("front")]
    assert VisualTokensModule(core, src, use_modality=True).in_keys == [keys.rgb_tokens("front"), keys.MODALITY]
    with pytest.raises(KeyError, match=r"^[\"']visual tokens: missing input key \('tokens', 'rgb', 'front'\) "
                                       r"\(slot rgb/front\)"):
        VisualTokensModule(core, src)(TensorDict({}, batch_size=[2]))


def test_visual_tokens_and_modality_dropout_stay_on_the_inputs_device():
    dev = torch.device("meta")  # an accelerator's stand-in on a CPU-only machine (see test_formulas_objectives.py)
    core = VisualTokens(["rgb/front", "depth/front"], 4, prompts=True).to(dev)
    assert core.prompts.shape == (3, 1, 4)  # one prompt per case: RGB, D, RGB-D
    groups = [torch.zeros(2, 3, 4, device=dev)] * 2
    for mod in (torch.tensor([RGB_ONLY, RGBD], device=dev), None):
        tok, mask = core(["rgb/front", "depth/front"], groups, mod, RGBD)
        assert tok.device == dev and mask.device == dev and mask.dtype == torch.bool
    drop = ModalityDropout(like=keys.rgb_tokens("front"))
    # a TensorDict without a device of its own: it would not move a CPU tensor to the inputs' device
    td = TensorDict({keys.rgb_tokens("front"): torch.zeros(5, 2, 3, 4, device=dev)}, batch_size=[5, 2])
    for training in (True, False):
        mod = drop.train(training)(td)[keys.MODALITY]
        assert mod.device == dev and mod.dtype == torch.long
