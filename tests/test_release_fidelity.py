"""Release fidelity: Table III's first row (the release's MLP, no codebook), the LM side frozen after
pre-training, weight decay on the gated cross-attention only, RGB and depth shifted by one offset, and the
codebook size of the DI² configs."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from di2_trl import keys
from di2_trl.modules import tiny_config
from di2_trl.modules.dcm import MLPCompletion
from di2_trl.policies import (
    DI2_VARIANTS,
    VARIANTS,
    build_policy,
    decayed_parameters,
    set_trainable,
    stage_frozen_parts,
    stage_parameters,
)
from di2_trl.recipes.pipeline import stages_of
from di2_trl.train.config import TrainConfig
from di2_trl.train.loop import make_optimizer

CFG = tiny_config()


def test_table_iii_first_row_is_the_releases_mlp_without_codebook():
    spec = VARIANTS["di2_mlp_no_dac"]
    assert spec.completion and not spec.codebook and spec.deploy_depth == "pred" and spec.rgb_only
    assert "di2_mlp_no_dac" in DI2_VARIANTS and stages_of("di2_mlp_no_dac") == ["warmup", "align", "finetune"]
    ch = build_policy("di2_mlp_no_dac", CFG)
    assert "codebook" not in ch.modules and not [k for k in ch.deploy.in_keys if "depth" in str(k)]
    mlp = ch.modules["dcm"]
    assert isinstance(mlp, MLPCompletion)
    # the release's pred_type="linear": d -> d/2, ReLU, -> d (token-wise, no norm)
    w = CFG.width
    assert [type(m) for m in mlp.net] == [nn.Linear, nn.ReLU, nn.Linear]
    assert (mlp.net[0].in_features, mlp.net[0].out_features, mlp.net[2].out_features) == (w, w // 2, w)
    x = torch.randn(3, 5, w)
    want = torch.relu(x @ mlp.net[0].weight.T + mlp.net[0].bias) @ mlp.net[2].weight.T + mlp.net[2].bias
    torch.testing.assert_close(mlp(x), want)
    # the extra row keeps the codebook with the same MLP; the previous MLP stays available as mlp_wide
    assert "codebook" in build_policy("di2_mlp", CFG).modules
    wide = build_policy("di2_mlp", CFG.replace(components={"dcm": "mlp_wide"})).modules["dcm"]
    assert isinstance(wide.net[0], nn.LayerNorm) and wide.net[1].out_features == w * CFG.dcm.ff_mult


@pytest.mark.parametrize("stage", ["warmup", "finetune"])
def test_lm_side_stays_frozen_after_pretraining(stage):
    ch = build_policy("di2", CFG)
    assert stage_frozen_parts(ch, stage) == ["fusion.lm", "fusion.norm"]
    trained = set(stage_parameters(ch, stage))
    params = {id(p) for p in set_trainable(ch, stage)}
    for name, p in ch.modules.named_parameters():
        lm_side = name.startswith(("fusion.lm.", "fusion.norm."))
        assert (name in trained) == (not lm_side and name.split(".")[0] in
                                     ({"text", "visual", "fusion", "head"} | ({"proj_rgb", "proj_depth"}
                                                                             if stage == "warmup" else set())))
        assert p.requires_grad == (name in trained) and (id(p) in params) == (name in trained)
    # the gated cross-attention (gates included), the text embeddings and the head train
    assert {"fusion.xattn.0.attn_gate", "fusion.xattn.0.attn.to_q.weight"} <= trained
    assert any(n.startswith("text.") for n in trained) and any(n.startswith("head.") for n in trained)
    # finetune_lm=true restores the old behaviour: the whole fusion trains
    old = build_policy("di2", CFG.replace(finetune_lm=True))
    assert stage_frozen_parts(old, stage) == []
    assert any(n.startswith("fusion.lm.") for n in stage_parameters(old, stage))


def test_pretraining_and_the_baselines_train_what_they_did():
    rgb = build_policy("rgb", CFG)
    assert stage_frozen_parts(rgb, "pretrain") == []  # pre-training trains the LM side: it is the "pre-trained LM"
    assert any(n.startswith("fusion.lm.") for n in stage_parameters(rgb, "pretrain"))
    assert stage_frozen_parts(rgb, "baseline") == ["fusion.lm", "fusion.norm"]  # every method alike
    di2 = build_policy("di2", CFG)
    assert stage_frozen_parts(di2, "align") == [] and set(stage_parameters(di2, "align")) == {
        n for n, _ in di2.modules.named_parameters() if n.startswith("dcm.")}


def test_weight_decay_only_on_the_gated_cross_attention_weights():
    ch = build_policy("di2", CFG)
    params = set_trainable(ch, "finetune")
    names = {id(p): n for n, p in ch.modules.named_parameters()}
    decayed = {names[id(p)] for p in decayed_parameters(ch)}
    # the xattn blocks' linear weights; not their tanh gates, LayerNorms or biases
    assert decayed and all(n.startswith("fusion.xattn.") and n.endswith(".weight") for n in decayed)
    assert not any("gate" in n or ".norm." in n for n in decayed)
    xattn_linear = {f"fusion.xattn.{m}.weight" for m, mod in ch.modules["fusion"].xattn.named_modules()
                    if isinstance(mod, nn.Linear)}
    assert decayed == xattn_linear
    train = TrainConfig.from_dict({"optim": {"name": "adamw", "weight_decay": 0.1}})
    opt = make_optimizer(params, train, decay=decayed_parameters(ch))
    assert [g["weight_decay"] for g in opt.param_groups] == [0.1, 0.0]
    assert {names[id(p)] for p in opt.param_groups[0]["params"]} == decayed
    assert len(opt.param_groups[0]["params"]) + len(opt.param_groups[1]["params"]) == len(params)
    # optim.decay=all: one group, every parameter decayed (the behaviour before)
    every = make_optimizer(params, train.replace(optim=train.optim.replace(decay="all")), decay=decayed_parameters(ch))
    assert len(every.param_groups) == 1 and every.param_groups[0]["weight_decay"] == 0.1
    # a decayed parameter's update: AdamW's decoupled shrinkage lr·wd·θ on top of the Adam step
    p = next(q for q in opt.param_groups[0]["params"])
    frozen = next(q for q in opt.param_groups[1]["params"])
    before, before_f = p.detach().clone(), frozen.detach().clone()
    for q in params:
        q.grad = torch.zeros_like(q)
    opt.step()  # zero gradients: only the decay moves a parameter
    torch.testing.assert_close(p.detach(), before * (1 - train.optim.lr * 0.1))
    torch.testing.assert_close(frozen.detach(), before_f)


def test_rgb_and_depth_of_a_camera_shift_by_one_offset_through_the_buffer(tmp_path):
    from di2_trl.data.storage import open_dataset
    from di2_trl.data.synthetic import make_synthetic_dataset
    from di2_trl.data.transforms import shift_images
    from di2_trl.data.windows import WindowConfig, make_window_buffer

    ds = open_dataset(make_synthetic_dataset(tmp_path / "d", episodes_per_task=2, tasks=1, size=12))
    pads = {"front": 2, "wrist": 1}
    plain = make_window_buffer(ds, cfg=WindowConfig(window=3, batch_size=2, sample_seed=5)).sample()
    shifted = make_window_buffer(ds, cfg=WindowConfig(window=3, batch_size=2, sample_seed=5,
                                                      random_shift=pads)).sample()
    moved = 0
    for cam, pad in pads.items():
        rgb0, rgb1 = plain[keys.rgb(cam)].flatten(0, 1), shifted[keys.rgb(cam)].flatten(0, 1)
        d0, d1 = plain[keys.depth(cam)].flatten(0, 1), shifted[keys.depth(cam)].flatten(0, 1)
        for i in range(rgb0.shape[0]):
            offsets = [(dx, dy) for dx in range(2 * pad + 1) for dy in range(2 * pad + 1)
                       if torch.equal(shift_images(rgb0[i:i + 1], torch.tensor([dx]), torch.tensor([dy]), pad),
                                      rgb1[i:i + 1])]
            assert len(offsets) == 1  # random texture: the RGB frame's offset is unique
            (dx, dy), = offsets
            assert torch.equal(shift_images(d0[i:i + 1], torch.tensor([dx]), torch.tensor([dy]), pad), d1[i:i + 1])
            moved += (dx, dy) != (pad, pad)
    assert moved >= 6  # 12 frames, each drawn its own offset


def test_the_di2_configs_use_512_codes(tmp_path):
    from di2_trl.recipes.common import load_run_config
    from di2_trl.recipes.pipeline import PipelineConfig
    from di2_trl.study.config import ReproduceConfig

    assert load_run_config(None, stage="pretrain").model.codebook.num_codes == 512
    assert "codebook.num_codes=512" in load_run_config(None, stage="warmup").model_overrides
    from di2_trl.recipes.pipeline import stage_config

    p = PipelineConfig()
    assert p.codebook_codes == 512 and ReproduceConfig().codebook_codes == 512
    rc = stage_config(p, "warmup", "di2", p.train_of("warmup"), "shipped", tmp_path)
    assert rc.model_overrides[0] == "codebook.num_codes=512"
