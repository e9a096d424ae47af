"""head.pool (max | attention) and model.perceiver.latents end to end: formulas, the default unchanged, stages."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from tensordict import TensorDict

from di2_trl import keys
from di2_trl.checkpoint import load_checkpoint
from di2_trl.config import ConfigError
from di2_trl.data.cache import encoder_key
from di2_trl.modules.config import HeadConfig, tiny_config
from di2_trl.modules.pool import AttentionPool, make_pool
from di2_trl.policies import build_policy, build_vit_encoder, stage_modules, stage_parameters
from di2_trl.recipes.train_stage import run_stage
from tests._di2_batch import frame_batch, window_batch

GOLDEN = Path(__file__).parent / "data" / "default_policy_outputs.safetensors"


def _set_identity(pool: AttentionPool, query: list[float]) -> None:
    with torch.no_grad():
        pool.queries.copy_(torch.tensor([query]))
        for lin in (pool.to_k, pool.to_v):
            lin.weight.copy_(torch.eye(2))
        pool.to_out.weight.copy_(torch.eye(2))
        pool.to_out.bias.zero_()


def test_attention_pool_formula_on_a_hand_computed_input():
    pool = AttentionPool(2, 1)
    _set_identity(pool, [1.0, 0.0])
    hidden = torch.tensor([[1.0, 0.0], [5.0, 5.0]])  # the second text position is padding
    visual = torch.tensor([[0.0, 2.0], [3.0, 1.0]])  # the second visual token was dropped
    tm, vm = torch.tensor([True, False]), torch.tensor([True, False])
    out = pool(hidden, tm, visual, vm)
    # LayerNorm of [a, b] is ±c with c = 0.5 / sqrt(0.25 + eps): h1 → [c, -c], v1 → [-c, c]
    c = 0.5 / math.sqrt(0.25 + 1e-5)
    a1 = 1 / (1 + math.exp(-2 * c / math.sqrt(2)))  # softmax of the scores c/√2 and -c/√2
    expected = torch.tensor([(2 * a1 - 1) * c, -(2 * a1 - 1) * c])
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-6)
    # masked positions do not count, whatever they hold
    other_h = torch.stack([hidden[0], torch.tensor([-9.0, 4.0])])
    other_v = torch.stack([visual[0], torch.tensor([7.0, -3.0])])
    torch.testing.assert_close(pool(other_h, tm, other_v, vm), out)


def test_attention_pool_queries_broadcast_and_empty_rows():
    pool = AttentionPool(8, 3)
    assert pool.to_out.in_features == 24
    hidden = torch.randn(2, 5, 4, 8)  # [B, T, L, D]
    visual = torch.randn(2, 5, 6, 8)
    out = pool(hidden, torch.zeros(2, 5, 4, dtype=torch.bool), visual, torch.zeros(2, 5, 6, dtype=torch.bool))
    assert out.shape == (2, 5, 8) and torch.isfinite(out).all()  # nothing valid: attends to all, never NaN
    with pytest.raises(ValueError, match="width 4"):
        pool(torch.randn(2, 4, 4), torch.ones(2, 4, dtype=torch.bool), visual[:, 0], torch.ones(2, 6, dtype=torch.bool))


def test_pool_config_is_checked():
    with pytest.raises(ConfigError, match="'pool' = 'mean' is not one of"):
        HeadConfig.from_dict({"pool": "mean"})
    with pytest.raises(ConfigError, match="pool_queries = 0"):
        HeadConfig.from_dict({"pool_queries": 0})
    with pytest.raises(ValueError, match="head.pool = 'mean'"):
        make_pool("mean", 8)


def _outputs(variant: str, **head) -> dict[str, torch.Tensor]:
    """As tests/helpers/make_default_outputs.py wrote tests/data/default_policy_outputs.safetensors."""
    torch.manual_seed(0)
    cfg = tiny_config().replace(head={"window": 4, **head})
    ch = build_policy(variant, cfg)
    ch.train.eval()
    ch.deploy.eval()
    out = {}
    with torch.no_grad():
        td = ch.train(window_batch(cfg, B=2, T=4))
        out["train_pose"], out["train_grip"] = td.get(keys.POSE), td.get(keys.GRIPPER_LOGIT)
        f = frame_batch(cfg, B=2, depth=False)
        for s in range(2):
            f = ch.deploy(f)
            out[f"deploy_action_{s}"] = f.get(keys.ACTION).clone()
            out[f"deploy_pose_{s}"] = f.get(keys.POSE).clone()
            nxt = f.get("next")
            f = f.exclude("next")
            f.update(nxt)
    return out


@pytest.mark.parametrize(("name", "variant", "head"),
                         [("rgb", "rgb", {}), ("rgb_proprio", "rgb", {"use_proprio": True}), ("di2", "di2", {})])
def test_default_policy_outputs_are_bit_identical_to_before_the_pool_key(name, variant, head):
    golden = load_file(str(GOLDEN))
    for k, v in _outputs(variant, **head).items():
        assert torch.equal(v, golden[f"{name}.{k}"]), f"{name}.{k}"


def test_default_has_no_pool_module_and_attention_trains_it_with_the_head():
    default = build_policy("di2", tiny_config())
    assert "pool" not in default.modules
    assert all("pool" not in stage_modules(default, s) for s in ("pretrain", "warmup", "finetune"))
    cfg = tiny_config().replace(head={"pool": "attention", "pool_queries": 2})
    ch = build_policy("di2", cfg)
    assert isinstance(ch.modules["pool"], AttentionPool)
    names = {n for n, _ in ch.modules["pool"].named_parameters()}
    assert names == {"queries", "norm.weight", "norm.bias", "to_k.weight", "to_v.weight", "to_out.weight",
                     "to_out.bias"}
    for stage in ("warmup", "finetune"):  # the stages that train the head train the pool
        assert {f"pool.{n}" for n in names} <= set(stage_parameters(ch, stage)), stage
    for stage in ("align", "codebook"):
        assert not any(n.startswith("pool.") for n in stage_parameters(ch, stage)), stage
    rgb = build_policy("rgb", cfg)
    assert {f"pool.{n}" for n in names} <= set(stage_parameters(rgb, "pretrain"))
    # the chain's pooling step reads the visual tokens (in training and deployment)
    for chain in (rgb.train, rgb.deploy):
        assert any(keys.VISUAL_TOKENS in m.in_keys and keys.FUSED in m.out_keys for m in chain)


def test_attention_pool_sees_the_visual_tokens_directly():
    """The max-pool sees the image only through the text positions; the attention pool reads the latents too."""
    torch.manual_seed(0)
    cfg = tiny_config().replace(head={"pool": "attention", "window": 4})
    ch = build_policy("rgb", cfg, from_cache=True)
    pool = [m for m in ch.train if keys.FUSED in m.out_keys][0]
    L = cfg.text.max_len
    base = {keys.LM_HIDDEN: torch.randn(1, 2, L, 32), keys.TEXT_MASK: torch.ones(1, 2, L, dtype=torch.bool),
            keys.VISUAL_TOKENS: torch.randn(1, 2, 8, 32), keys.VISUAL_MASK: torch.ones(1, 2, 8, dtype=torch.bool)}
    td = TensorDict(base, [1, 2])
    a = pool(td.clone()).get(keys.FUSED)
    td[keys.VISUAL_TOKENS] = td[keys.VISUAL_TOKENS] + 1.0
    assert not torch.allclose(a, pool(td).get(keys.FUSED))


@pytest.mark.parametrize("latents", [3, 6])
def test_perceiver_latents_are_honoured_end_to_end(latents):
    cfg = tiny_config().replace(perceiver={"latents": latents}, head={"pool": "attention", "window": 4})
    ch = build_policy("di2", cfg)
    ch.train.eval()
    with torch.no_grad():
        td = ch.train(window_batch(cfg, B=1, T=2))
    cams = cfg.cameras
    for c in cams:
        assert td.get(keys.rgb_tokens(c)).shape[-2] == latents
        assert td.get(keys.depth_tokens(c)).shape[-2] == latents
        assert td.get(keys.depth_pred_tokens(c)).shape[-2] == latents  # dcm.tokens None = the latent count
        assert td.get(keys.depth_q_tokens(c)).shape[-2] == latents
    # fusion slots: one learned embedding per camera and modality, whatever the latent count
    assert td.get(keys.VISUAL_TOKENS).shape[-2] == 2 * len(cams) * latents
    assert ch.modules["visual"].slot_embed.shape[0] == 2 * len(cams)
    assert td.get(keys.FUSED).shape[-1] == cfg.width


def test_feature_cache_key_does_not_depend_on_the_latents():
    """The cache stores the ViT's features, upstream of the perceivers: the latent count must not invalidate it."""
    keys_ = set()
    for latents in (4, 8):
        cfg = tiny_config().replace(perceiver={"latents": latents})
        torch.manual_seed(0)
        keys_.add(encoder_key(build_vit_encoder(cfg, depth=False), cfg.preprocess))
    assert len(keys_) == 1
    other = tiny_config().replace(vit={"init_seed": 1})
    assert encoder_key(build_vit_encoder(other, depth=False), other.preprocess) not in keys_


def test_tiny_pretrain_with_the_attention_pool_and_more_latents(tmp_path):
    from di2_trl.data.synthetic import make_synthetic_dataset
    from tests.test_recipes import tiny_run

    data = make_synthetic_dataset(tmp_path / "d", episodes_per_task=2, tasks=2, size=16)
    model = tiny_config().replace(head={"use_proprio": True, "window": 4, "hidden": 32, "layers": 1,
                                        "pool": "attention", "pool_queries": 2},
                                  perceiver={"latents": 6}, codebook={"num_codes": 16})
    out = run_stage(tiny_run(data, tmp_path / "pre", model=model.to_dict()))
    ch = load_checkpoint(out)
    assert ch.cfg.head.pool == "attention" and ch.cfg.perceiver.latents == 6
    state = load_file(str(out / "weights.safetensors"))
    fresh = build_policy("rgb", ch.cfg)
    # the pool was trained (moved from its initialisation) and travels in the checkpoint
    assert not torch.equal(state["pool.queries"], fresh.modules["pool"].queries.detach()) or \
        not torch.equal(state["pool.to_out.weight"], fresh.modules["pool"].to_out.weight.detach())
    assert ch.modules["proj_rgb"].latents.shape[0] == 6


def test_a_pool_mismatch_between_checkpoint_and_config_is_named(tmp_path):
    from di2_trl.checkpoint import CheckpointError, save_checkpoint

    attn = tiny_config().replace(head={"pool": "attention", "window": 4})
    save_checkpoint(tmp_path / "attn", build_policy("rgb", attn))
    assert "pool" in load_checkpoint(tmp_path / "attn").modules
    with pytest.raises(CheckpointError, match=r"head.pool: 'attention' != 'max'"):
        load_checkpoint(tmp_path / "attn", cfg=attn.replace(head={**attn.head.to_dict(), "pool": "max"}))
