"""Every variant's chains: keys, shapes, RGB-only deployment, per-stage gradients, overrides, seeding."""

from __future__ import annotations

import textwrap

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from di2_trl import keys, policies
from di2_trl.modules import tiny_config
from di2_trl.objectives import make_loss, total_loss
from di2_trl.policies import (
    VARIANTS,
    UntrustedCodeError,
    build_component,
    build_policy,
    register_component,
    set_trainable,
    stage_modules,
    stage_parameters,
)
from tests._di2_batch import ToyEnv, frame_batch, open_gates, window_batch

CFG = tiny_config()
DEPTH_KEYS = {keys.depth(c) for c in CFG.cameras} | {keys.vit_depth(c) for c in CFG.cameras}


def _is_depth(key) -> bool:
    key = (key,) if isinstance(key, str) else tuple(key)
    return key[0] == keys.DEPTH or (len(key) > 1 and key[1] in ("vit_depth", "depth_in"))


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_variant_shapes_and_keys(variant):
    torch.manual_seed(0)
    ch = build_policy(variant, CFG)
    B, T = 2, CFG.head.window
    out = ch.train(window_batch(CFG, B, T))
    assert out[keys.POSE].shape == (B, T, 6) and out[keys.GRIPPER_LOGIT].shape == (B, T, 1)
    assert out[keys.POSE].abs().max() <= 1
    assert out[keys.FUSED].shape == (B, T, CFG.width)
    n_slots = 2 * len(CFG.cameras) if VARIANTS[variant].train_depth or variant.startswith("di2") else len(CFG.cameras)
    n_vis = n_slots * CFG.perceiver.latents + (1 if variant == "mm_prompt" else 0)
    assert out[keys.VISUAL_TOKENS].shape == (B, T, n_vis, CFG.width)
    spec = VARIANTS[variant]
    deploy_in = ch.deploy.in_keys
    assert any(_is_depth(k) for k in deploy_in) == (not spec.rgb_only)
    if spec.rgb_only:
        frame = frame_batch(CFG, 1, depth=False)
        act = ch.deploy(frame)[keys.ACTION]
        assert act.shape == (1, 7)
    if ch.deploy_rgbd is not None:
        assert any(_is_depth(k) for k in ch.deploy_rgbd.in_keys)
        assert ch.deploy_rgbd(frame_batch(CFG, 1))[keys.ACTION].shape == (1, 7)
    assert any(_is_depth(k) for k in ch.train.in_keys) == (variant not in ("rgb", "rgb_di2_schedule"))


def test_rgb_only_deploy_lists_no_depth_key_for_all_variants():
    for variant, spec in VARIANTS.items():
        for from_cache in (False, True):
            ch = build_policy(variant, CFG, from_cache=from_cache)
            if spec.rgb_only:
                bad = [k for k in ch.deploy.in_keys if _is_depth(k)]
                assert not bad, f"{variant} (from_cache={from_cache}) deploy reads depth keys {bad}"


def test_from_cache_starts_from_vit_features():
    ch = build_policy("di2", CFG, from_cache=True)
    # the ViT is always a module of the chains (and saved); a cache-fed chain only skips running it
    assert "vit" in ch.modules and not any(m is ch.modules["vit"] for m in ch.train.modules())
    assert keys.vit_rgb("front") in ch.train.in_keys and keys.rgb("front") not in ch.train.in_keys
    assert keys.vit_depth("front") in ch.train.in_keys
    B, T, n = 2, 3, (CFG.vit.image_size // CFG.vit.patch) ** 2
    td = TensorDict({}, batch_size=[B, T])
    for c in CFG.cameras:
        td[keys.vit_rgb(c)] = torch.randn(B, T, n, CFG.vit.width).half()
        td[keys.vit_depth(c)] = torch.randn(B, T, n, CFG.vit.width).half()
    td[keys.INSTRUCTION] = "open the drawer"
    assert ch.train(td)[keys.POSE].shape == (B, T, 6)
    assert keys.vit_rgb("front") in ch.deploy.in_keys


def test_deploy_rolling_history_and_primer():
    ch = build_policy("di2", CFG)
    ch.deploy.eval()
    td = frame_batch(CFG, 1, depth=False)
    for step in range(CFG.head.window + 2):
        out = ch.deploy(td)
        n = out["next", *keys.HISTORY_LEN].item()
        assert n == min(step + 1, CFG.head.window)
        td = frame_batch(CFG, 1, depth=False, seed=step + 1)
        td[keys.HISTORY_FEATURES] = out["next", *keys.HISTORY_FEATURES]
        td[keys.HISTORY_LEN] = out["next", *keys.HISTORY_LEN]
    assert ch.make_tensordict_primer().primers[keys.HISTORY_FEATURES].shape == (CFG.head.window, CFG.width)


def _grads_match_stage(ch, variant: str, stage: str) -> None:
    open_gates(ch)
    ch.train.train()
    params = set_trainable(ch, stage)
    loss_mod = make_loss(variant, stage, ch)
    out = loss_mod(window_batch(CFG, 6, 4))  # 6 windows: modality dropout keeps both modalities somewhere
    total_loss(out).backward()
    trained = stage_modules(ch, stage)
    trainable = set(stage_parameters(ch, stage))  # the trained modules less the frozen LM side
    ids = {id(p) for p in params}
    for name, p in ch.modules.named_parameters():
        if name in trainable:
            assert p.requires_grad and id(p) in ids, f"{variant}/{stage}: {name} not trained"
        else:
            assert p.grad is None and id(p) not in ids, f"{variant}/{stage}: frozen {name} got a gradient"
    for name, mod in ch.modules.items():
        grads = [p.grad for p in mod.parameters()]
        if name in trained:
            assert any(g is not None and g.abs().sum() > 0 for g in grads), f"{variant}/{stage}: {name} got no grad"


STAGE_CASES = [("rgb", "pretrain"), ("rgb", "baseline"), ("rgbd", "baseline"), ("data_aug", "baseline"),
               ("mm_prompt", "baseline"), ("cmkd", "baseline"), ("crd", "baseline"), ("di2", "warmup"),
               ("di2", "align"), ("di2", "codebook"), ("di2", "finetune"), ("di2_mlp", "align"),
               ("di2_no_dac", "finetune"), ("di2_gt", "finetune")]


@pytest.mark.parametrize("variant, stage", STAGE_CASES)
def test_gradients_reach_exactly_the_stage_parameters(variant, stage):
    torch.manual_seed(0)
    _grads_match_stage(build_policy(variant, CFG), variant, stage)


def test_warmup_rgb_perceiver_option_and_stage_errors():
    ch = build_policy("di2", CFG)
    assert "proj_rgb" in stage_modules(ch, "warmup")
    ch2 = build_policy("di2", CFG.replace(warmup_train_rgb_perceiver=False))
    assert "proj_rgb" not in stage_modules(ch2, "warmup")
    with pytest.raises(ValueError, match="align"):
        set_trainable(build_policy("rgb", CFG), "align")
    with pytest.raises(ValueError, match="unknown stage"):
        set_trainable(ch, "bogus")
    with pytest.raises(KeyError, match="variants"):
        build_policy("nope", CFG)


def test_stop_gradients_in_align_without_freezing():
    # even with every parameter trainable, the align loss reaches only the DCM
    ch = build_policy("di2", CFG)
    out = make_loss("di2", "align", ch)(window_batch(CFG, 2, 4))
    out["loss_align"].backward()
    for name, mod in ch.modules.items():
        has = any(p.grad is not None and p.grad.abs().sum() > 0 for p in mod.parameters())
        assert has == (name == "dcm"), name


def test_same_seed_same_outputs():
    outs = []
    for _ in range(2):
        torch.manual_seed(123)
        ch = build_policy("mm_prompt", CFG)
        ch.train.train()
        torch.manual_seed(7)
        outs.append(ch.train(window_batch(CFG, 3, 4))[keys.POSE])
    torch.testing.assert_close(outs[0], outs[1])


def test_component_override_by_import_path(tmp_path, monkeypatch):
    pkg = tmp_path / "my_pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "my_mod.py").write_text(textwrap.dedent("""
        import torch
        from torch import nn

        class MyDCM(nn.Module):
            # any module mapping RGB tokens [..., K, D] to depth tokens [..., K, D]
            def __init__(self, cfg):
                super().__init__()
                self.lin = nn.Linear(cfg.width, cfg.width)

            def forward(self, rgb_tokens):
                return self.lin(rgb_tokens.detach())
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    ch = build_policy("di2", CFG.replace(components={"dcm": "my_pkg.my_mod:MyDCM"}), trust_code=True)
    assert type(ch.modules["dcm"]).__name__ == "MyDCM"
    assert ch.train(window_batch(CFG, 2, 4))[keys.depth_pred_tokens("front")].shape == (2, 4, 4, CFG.width)
    with pytest.raises(ImportError, match="no attribute"):
        build_policy("di2", CFG.replace(components={"dcm": "my_pkg.my_mod:Missing"}), trust_code=True)


def test_import_paths_need_trust_code(tmp_path, monkeypatch):
    from tests.helpers.untrusted import MODULE, marker_module

    marker = marker_module(tmp_path, monkeypatch)

    def no_import(path):
        raise AssertionError(f"imported {path} without trust_code")

    monkeypatch.setattr(policies, "_import", no_import)
    cfg = CFG.replace(components={"head": "builtins:print", "fusion": f"{MODULE}:fusion", "text": "hashed"})
    with pytest.raises(UntrustedCodeError) as err:
        build_policy("rgb", cfg)
    msg = str(err.value)
    # every import path is listed (the registry name is not), with how to opt in
    assert "components.head = 'builtins:print'" in msg and f"components.fusion = '{MODULE}:fusion'" in msg
    assert "hashed" not in msg and "trust_code=True" in msg and "--trust-code" in msg
    assert err.value.paths == {"head": "builtins:print", "fusion": f"{MODULE}:fusion"}
    assert isinstance(err.value, ValueError)
    with pytest.raises(UntrustedCodeError, match="components.head = 'builtins:print'"):
        build_component("head", cfg)
    assert not marker.exists()
    monkeypatch.undo()
    marker = marker_module(tmp_path, monkeypatch)
    ch = build_policy("rgb", cfg.replace(components={"head": f"{MODULE}:head"}), trust_code=True)
    assert marker.exists() and type(ch.modules["head"]).__name__ == "ActionHead"


def test_component_override_by_registry_and_tensordict_module():
    class Shift(torch.nn.Module):
        def forward(self, x):
            return x.detach() + 1.0

    cams = list(CFG.cameras)

    def tdm_factory(cfg):
        core = torch.nn.ModuleList([Shift()])

        def fn(*xs):
            return tuple(core[0](x) for x in xs)

        mod = TensorDictModule(_Fn(fn), in_keys=[keys.rgb_tokens(c) for c in cams],
                               out_keys=[keys.depth_pred_tokens(c) for c in cams])
        return mod

    register_component("dcm", "shift_td", tdm_factory)
    ch = build_policy("di2_no_dac", CFG.replace(components={"dcm": "shift_td"}))
    out = ch.train(window_batch(CFG, 2, 4))
    torch.testing.assert_close(out[keys.depth_pred_tokens("front")], out[keys.rgb_tokens("front")] + 1)

    def wrong_keys(cfg):
        return TensorDictModule(Shift(), in_keys=[keys.vit_rgb("front")], out_keys=[keys.depth_pred_tokens("front")])

    register_component("dcm", "wrong", wrong_keys)
    with pytest.raises(ValueError, match="in_keys"):
        build_policy("di2", CFG.replace(components={"dcm": "wrong"}))
    with pytest.raises(KeyError, match="registered"):
        build_policy("di2", CFG.replace(components={"dcm": "unknown"}))


class _Fn(torch.nn.Module):
    def __init__(self, fn):
        super().__init__()
        self.fn = fn

    def forward(self, *xs):
        return self.fn(*xs)


def test_default_and_release_sizes():
    from di2_trl.modules import ModelConfig, release_config

    d, r = ModelConfig(), release_config()
    assert (d.vit.image_size // d.vit.patch) ** 2 == 64 and d.codebook.num_codes == 512
    assert (r.perceiver.layers, r.perceiver.latents, r.dcm.tokens, r.dcm.layers) == (6, 64, 64, 6)
    assert (r.head.hidden, r.head.layers, r.head.window) == (1024, 4, 12)


def test_cached_features_give_the_image_chain_outputs():
    from di2_trl.policies import build_vit_encoder

    torch.manual_seed(0)
    img = build_policy("di2", CFG)
    torch.manual_seed(0)
    cached = build_policy("di2", CFG, from_cache=True)
    cached.modules.load_state_dict(img.modules.state_dict())  # the same modules, the ViT included
    enc = build_vit_encoder(CFG)  # seeded ViT init: the same encoder the image chain holds
    for a, b in zip(enc.parameters(), img.modules["vit"].parameters(), strict=True):
        torch.testing.assert_close(a, b)
    for ch in (img, cached):
        ch.train.eval()
    td = window_batch(CFG, 2, 4)
    feats = enc(td.clone())
    out_img = img.train(td.clone())
    out_cache = cached.train(feats.exclude(*[k for k in feats.keys(True, True) if k[0] in ("rgb", "depth")]))
    torch.testing.assert_close(out_img[keys.POSE], out_cache[keys.POSE])


def test_deploy_in_a_torchrl_rollout_with_primer_and_init_tracker():
    from torchrl.envs import Compose, InitTracker, TransformedEnv

    ch = build_policy("di2", CFG)
    ch.deploy.eval()
    env = TransformedEnv(ToyEnv(CFG, horizon=6), Compose(InitTracker(), ch.make_tensordict_primer()))
    with torch.no_grad():
        ro = env.rollout(14, policy=ch.deploy, break_when_any_done=False)
    T = CFG.head.window
    # the window grows to T, stays full, and restarts at every (auto-)reset
    assert ro[keys.HISTORY_LEN].view(-1).tolist() == [0, 1, 2, 3, T, T] * 2 + [0, 1]
    assert ro[keys.ACTION].shape == (14, 7)


@pytest.mark.parametrize("change", [
    {"head": {"use_proprio": True}}, {"dcm": {"input": "vit"}}, {"codebook": {"distance": "l2", "anchor": "random"}},
    {"di2_train_depth": "pred"},
])
def test_config_options_build_and_run(change):
    cfg = tiny_config().from_dict({**tiny_config().to_dict(), **{
        k: ({**tiny_config().to_dict()[k], **v} if isinstance(v, dict) else v) for k, v in change.items()}})
    ch = build_policy("di2", cfg)
    assert ch.train(window_batch(cfg, 2, 4))[keys.POSE].shape == (2, 4, 6)
    assert ch.deploy(frame_batch(cfg, 1, depth=False))[keys.ACTION].shape == (1, 7)
    assert (keys.PROPRIO in ch.deploy.in_keys) == cfg.head.use_proprio
    if cfg.di2_train_depth == "pred":
        ch.train.eval()  # no codebook update between the two calls
        out = ch.train(window_batch(cfg, 2, 4))
        # the codebook quantises the predicted tokens in training too
        torch.testing.assert_close(out[keys.depth_q_tokens("front")],
                                   ch.modules["codebook"](out[keys.depth_pred_tokens("front")])[0])


def test_one_rule_selects_each_slot():
    import warnings

    from di2_trl.config import ConfigError
    from di2_trl.policies import VARIANTS, component_choice

    # the variant's default, overridden by components (string or mapping form)
    assert component_choice("dcm", CFG, VARIANTS["di2"]) == ("dcm", {})
    assert component_choice("dcm", CFG, VARIANTS["di2_mlp"]) == ("mlp", {})
    assert component_choice("dcm", CFG.replace(components={"dcm": "dcm"}), VARIANTS["di2_mlp"]) == ("dcm", {})
    assert component_choice("dcm", CFG.replace(components={"dcm": {"target": "p.m:X", "hidden": 4}}),
                            VARIANTS["di2"]) == ("p.m:X", {"hidden": 4})
    assert component_choice("text", CFG.replace(text={"kind": "minilm"}), VARIANTS["rgb"]) == ("minilm", {})
    assert type(build_policy("di2_mlp", CFG).modules["dcm"]).__name__ == "MLPCompletion"
    # the deprecated dcm.kind is mapped to components.dcm in one place, with a warning; a conflict is an error
    with pytest.warns(DeprecationWarning, match="components: {dcm: mlp}"):
        old = CFG.replace(dcm={**CFG.dcm.to_dict(), "kind": "mlp"})
    assert old.components == {"dcm": "mlp"} and old.dcm.kind is None
    assert type(build_policy("di2", old).modules["dcm"]).__name__ == "MLPCompletion"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        legacy_default = CFG.replace(dcm={**CFG.dcm.to_dict(), "kind": "dcm"})  # the old default: "unset"
    assert legacy_default.components == {} and legacy_default == CFG
    assert type(build_policy("di2_mlp", legacy_default).modules["dcm"]).__name__ == "MLPCompletion"
    with pytest.raises(ConfigError, match="dcm.kind = 'mlp' .* conflicts with components.dcm"):
        CFG.replace(dcm={**CFG.dcm.to_dict(), "kind": "mlp"}, components={"dcm": "my.mod:DCM"})
    with pytest.raises(ConfigError, match="unknown component slot"):
        CFG.replace(components={"dmc": "dcm"})
    with pytest.raises(ConfigError, match="needs 'target'"):
        CFG.replace(components={"dcm": {"hidden": 3}})


def test_the_mapping_form_passes_arguments_and_its_target_needs_trust(tmp_path, monkeypatch):
    from tests.helpers.untrusted import MODULE, marker_module

    marker = marker_module(tmp_path, monkeypatch)
    cfg = CFG.replace(components={"dcm": {"target": "tests.helpers.user_components:TinyDCM", "hidden": 5},
                                  "head": {"target": f"{MODULE}:head"}})
    monkeypatch.setattr(policies, "_import", lambda p: pytest.fail(f"imported {p} without trust_code"))
    with pytest.raises(UntrustedCodeError) as err:
        build_policy("di2", cfg)
    assert err.value.paths == {"dcm": "tests.helpers.user_components:TinyDCM", "head": f"{MODULE}:head"}
    assert not marker.exists()
    monkeypatch.undo()
    marker_module(tmp_path, monkeypatch)
    ch = build_policy("di2", cfg, trust_code=True)
    assert ch.modules["dcm"].net[0].out_features == 5 and marker.exists()
    assert policies.import_paths(cfg) == err.value.paths
