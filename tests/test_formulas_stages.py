"""Each training stage's exact trainable set (METHOD.md's stage table), by parameter name, for every variant.

The expected names are written out here for the tiny config (one layer per block), not taken from
``stage_modules``: a change of what a stage trains — a module added or dropped, or one parameter of it —
fails this test. Where the release and the paper differ the release is the default (warm-up trains the
RGB perceiver; ``warmup_train_rgb_perceiver=False`` is the paper's frozen RGB model). After pre-training the
fusion's LM blocks and final norm stay frozen inside the trained fusion (the release's frozen MPT: only its
gated cross-attention, embeddings and head train); ``finetune_lm=True`` trains them again.
"""

from __future__ import annotations

import pytest

from di2_trl.modules import tiny_config
from di2_trl.policies import VARIANTS, build_policy, set_trainable, stage_modules

CFG = tiny_config()

_LN = ("weight", "bias")
_ATTN = ("attn.to_q.weight", "attn.to_kv.weight", "attn.to_out.weight")
_FF = tuple(f"net.{i}.{w}" for i in (0, 1, 3) for w in _LN)  # LayerNorm, Linear, (GELU), Linear


def _resampler(first: str) -> list[str]:
    """Perceiver / DCM: the learned queries, one layer (cross-attention block, FFN), the final norm."""
    layer = [f"layers.0.0.norm_media.{w}" for w in _LN] + [f"layers.0.0.norm_latents.{w}" for w in _LN]
    layer += [f"layers.0.0.{a}" for a in _ATTN] + [f"layers.0.1.{f}" for f in _FF]
    return [first, *layer, *(f"norm.{w}" for w in _LN)]


def _block(prefix: str) -> list[str]:
    return [f"{prefix}.norm.{w}" for w in _LN] + [f"{prefix}.{a}" for a in _ATTN] + [f"{prefix}.ff.{f}" for f in _FF]


PARAMS: dict[str, list[str]] = {
    "vit": ["pos", *(f"patch_embed.{w}" for w in _LN), *(f"pre_norm.{w}" for w in _LN), *_block("blocks.0"),
            *(f"norm.{w}" for w in _LN)],
    "text": ["pos", "embed.weight"],  # the hashed text encoder of the tiny config
    "proj_rgb": _resampler("latents"),
    "proj_depth": _resampler("latents"),
    "dcm": _resampler("queries"),
    "mlp": [f"net.{i}.{w}" for i in (0, 2) for w in _LN],  # the release's MLP: Linear d → d/2, (ReLU), Linear
    "codebook": ["embed"],
    "visual": ["slot_embed"],
    "fusion": ["xattn.0.attn_gate", "xattn.0.ff_gate", *_block("xattn.0"), *_block("lm.0"),
               *(f"norm.{w}" for w in _LN)],
    "head": ["lstm.weight_ih_l0", "lstm.weight_hh_l0", "lstm.bias_ih_l0", "lstm.bias_hh_l0",
             *(f"{h}.{i}.{w}" for h in ("pose", "gripper") for i in (0, 2) for w in _LN)],
}
LM_SIDE = ("text", "visual", "fusion", "head")
BASELINES = ("rgb", "rgbd", "data_aug", "mm_prompt", "cmkd", "crd")
DI2 = ("di2", "di2_mlp", "di2_no_dac", "di2_mlp_no_dac", "di2_gt", "di2_shuffled_depth", "di2_mean_depth")
SCHEDULE = "rgb_di2_schedule"  # RGB-RF on DI²'s schedule: its warm-up and fine-tuning train the RGB parts
MLP = ("di2_mlp", "di2_mlp_no_dac")
# inside the fusion, what pre-training alone trains: the LM blocks and the final norm
LM_PARTS = (*(f"fusion.{n}" for n in _block("lm.0")), *(f"fusion.norm.{w}" for w in _LN))
LM_FROZEN_STAGES = ("warmup", "finetune", "baseline")

# (variant, stage) → the modules it trains; a pair not listed is an error
TRAINS: dict[tuple[str, str], tuple[str, ...]] = {
    ("rgb", "pretrain"): ("proj_rgb", *LM_SIDE),
    ("rgb", "baseline"): ("proj_rgb", *LM_SIDE),
    **{(v, "baseline"): ("proj_rgb", "proj_depth", *LM_SIDE) for v in ("rgbd", "data_aug", "mm_prompt")},
    # CMKD / CRD: the depth branch is a frozen teacher
    **{(v, "baseline"): ("proj_rgb", *LM_SIDE) for v in ("cmkd", "crd")},
    **{(v, "warmup"): ("proj_rgb", "proj_depth", *LM_SIDE) for v in (*BASELINES[1:], *DI2)},
    **{(v, "align"): ("dcm",) for v in ("di2", "di2_mlp", "di2_no_dac", "di2_mlp_no_dac", *DI2[5:])},
    **{(v, "codebook"): ("codebook",) for v in ("di2", "di2_mlp", "di2_gt", *DI2[5:])},
    (SCHEDULE, "pretrain"): ("proj_rgb", *LM_SIDE), (SCHEDULE, "warmup"): ("proj_rgb", *LM_SIDE),
    (SCHEDULE, "finetune"): LM_SIDE,
    **{(v, "finetune"): LM_SIDE for v in DI2},
    **{(v, "pretrain"): ("proj_rgb", *LM_SIDE) for v in (*BASELINES[1:], *DI2)},
    **{(v, "finetune"): LM_SIDE for v in BASELINES},
}
ERRORS = {("rgb", "warmup"), *((v, "align") for v in (*BASELINES, "di2_gt", SCHEDULE)),
          *((v, "codebook") for v in (*BASELINES, "di2_no_dac", "di2_mlp_no_dac", SCHEDULE)),
          *((v, "baseline") for v in (*DI2, SCHEDULE))}


def _names(variant: str, modules: tuple[str, ...]) -> set[str]:
    out = set()
    for m in modules:
        names = PARAMS["mlp" if m == "dcm" and variant in MLP else m]
        out |= {f"{m}.{n}" for n in names}
        if m == "visual" and variant == "mm_prompt":
            out.add("visual.prompts")  # the three missing-modality prompt tokens
    return out


def _trained(variant: str, stage: str) -> set[str]:
    out = _names(variant, TRAINS[variant, stage])
    return out - set(LM_PARTS) if stage in LM_FROZEN_STAGES else out


def test_every_module_is_listed():
    for variant in VARIANTS:
        ch = build_policy(variant, CFG)
        assert {n for n, _ in ch.modules.named_parameters()} == _names(variant, tuple(ch.modules)), variant


@pytest.mark.parametrize("variant", sorted(VARIANTS))
@pytest.mark.parametrize("stage", ["pretrain", "warmup", "align", "codebook", "finetune", "baseline"])
def test_exact_trainable_parameters(variant, stage):
    ch = build_policy(variant, CFG)
    ch.train.train()
    if (variant, stage) in ERRORS:
        with pytest.raises(ValueError, match=stage):
            set_trainable(ch, stage)
        return
    params = set_trainable(ch, stage)
    want = _trained(variant, stage)
    named = list(ch.modules.named_parameters())
    assert {n for n, p in named if p.requires_grad} == want
    assert [id(p) for p in params] == [id(p) for n, p in named if n in want]  # the optimiser's list, in order
    # frozen modules are in eval mode (no dropout, no codebook update); trained ones keep training mode
    for name, mod in ch.modules.items():
        if name != "vit":  # a frozen encoder stays in eval mode whatever the chain's mode
            assert mod.training == (name in TRAINS[variant, stage]), (name, mod.training)
    assert not ch.modules["vit"].training


def test_paper_options_change_the_sets():
    ch = build_policy("di2", CFG.replace(warmup_train_rgb_perceiver=False))  # the paper: the RGB model frozen
    set_trainable(ch, "warmup")
    assert {n for n, p in ch.modules.named_parameters() if p.requires_grad} == (
        _names("di2", ("proj_depth", *LM_SIDE)) - set(LM_PARTS))
    ch = build_policy("di2", CFG.replace(finetune_lm=True))  # the LM side trained after pre-training too
    for stage in LM_FROZEN_STAGES[:2]:
        set_trainable(ch, stage)
        assert {n for n, p in ch.modules.named_parameters() if p.requires_grad} == _names("di2", TRAINS["di2", stage])
    ch = build_policy("rgb", CFG.replace(vit={**CFG.vit.to_dict(), "freeze": False}))
    set_trainable(ch, "pretrain")
    assert {n for n, p in ch.modules.named_parameters() if p.requires_grad} == _names("rgb", ("vit", "proj_rgb",
                                                                                             *LM_SIDE))
    assert stage_modules(ch, "finetune") == set(LM_SIDE)


def test_setting_a_stage_again_unfreezes_nothing_else():
    ch = build_policy("di2", CFG)
    ch.train.train()
    set_trainable(ch, "warmup")
    set_trainable(ch, "align")
    assert {n for n, p in ch.modules.named_parameters() if p.requires_grad} == _names("di2", ("dcm",))
    assert all(p.grad is None for p in ch.modules.parameters())
