"""The CNN peer in the ``vit`` slot (issue 34 item 7): its two forms' shapes, eval determinism, the spatial softmax's
keypoints (hand-computed), end-to-end pre-training with a random shift and the chunk head, the frozen CNN encoding
depth in a DI² chain and in the next stage, and its bad inputs."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from di2_trl import keys
from di2_trl.checkpoint import load_checkpoint, read_header, save_checkpoint
from di2_trl.config import ConfigError
from di2_trl.data.synthetic import make_synthetic_dataset
from di2_trl.modules import tiny_config
from di2_trl.modules.cnn import CNNConfig, CNNEncoder, KeypointTokens, cnn_component, spatial_softmax
from di2_trl.modules.depth_preprocess import DepthPreprocess
from di2_trl.policies import build_policy
from di2_trl.recipes.train_stage import run_stage
from di2_trl.tensors import write_tensor_file
from tests._di2_batch import frame_batch
from tests.test_recipes import tiny_run

SMALL = {"widths": [8, 16], "blocks": 1, "stem_stride": 2, "groups": 4}  # stride 4: 8 × 8 tokens at 32 px
CFG = tiny_config()  # vit.image_size 32, vit.width 32


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def cnn_cfg(cfg=CFG, **args):
    return cfg.replace(components={**cfg.components, "vit": {"target": "cnn", **SMALL, **args}})


@pytest.mark.parametrize(("form", "tokens"), [("resnet", 64), ("spatial_softmax", 5)])
def test_both_forms_give_the_slot_tokens_at_the_perceivers_width(form, tokens):
    cfg = cnn_cfg(CFG.replace(vit={**CFG.vit.to_dict(), "width": 48, "heads": 2, "freeze": False}), form=form,
                  keypoints=5)
    enc = cnn_component(cfg, **{k: v for k, v in cfg.components["vit"].items() if k != "target"})
    assert enc.training
    x = torch.randn(2, 3, 3, 32, 32)  # [B, T, C, H, W]: any leading dims
    out = enc(x)
    assert out.shape == (2, 3, tokens, 48) and out.dtype == torch.float32
    # in training too, one image alone gives its tokens in the batch: nothing mixes the frames of a batch (GroupNorm;
    # BatchNorm's batch statistics would)
    torch.testing.assert_close(enc(x[1, 2]), out[1, 2], rtol=0, atol=1e-5)
    # the perceivers read vit.width: the whole chain runs on them
    chains = build_policy("rgb", cfg)
    assert chains.deploy(frame_batch(cfg, B=2, depth=False))[keys.ACTION].shape == (2, 7)


def test_frozen_it_is_deterministic_in_eval_and_seeded():
    cfg = cnn_cfg()
    enc = build_policy("rgb", cfg).modules["vit"]
    assert isinstance(enc, CNNEncoder) and enc.frozen and not enc.training
    enc.train()
    assert not enc.training  # a frozen encoder stays in eval mode: its output equals the features cached from it
    x = torch.randn(4, 3, 32, 32)
    assert torch.equal(enc(x), enc(x))
    again = build_policy("rgb", cfg).modules["vit"]  # the same seeded init (vit.init_seed), whatever else is built
    assert torch.equal(again(x), enc(x))
    other = build_policy("rgb", cfg.replace(vit={**cfg.vit.to_dict(), "init_seed": 1})).modules["vit"]
    assert not torch.equal(other(x), enc(x))
    trainable = build_policy("rgb", cfg.replace(vit={**cfg.vit.to_dict(), "freeze": False})).modules["vit"]
    assert not trainable.frozen and trainable.training


def test_spatial_softmax_keypoints_by_hand():
    h, w = 5, 7
    f = torch.zeros(1, 3, h, w)
    f[0, 0, 1, 5] = 1000.0  # one hot pixel at row 1, column 5: x = -1 + 2·5/6, y = -1 + 2·1/4
    f[0, 2, 4, 0] = f[0, 2, 0, 6] = 1000.0  # two equal hot pixels: the midpoint of the corners (-1, 1), (1, -1)
    kp = spatial_softmax(f)
    assert kp.shape == (1, 3, 2)
    torch.testing.assert_close(kp[0, 0], torch.tensor([2 / 3, -0.5]))
    torch.testing.assert_close(kp[0, 1], torch.zeros(2), atol=1e-6, rtol=0)  # a flat map: the centre
    torch.testing.assert_close(kp[0, 2], torch.zeros(2), atol=1e-6, rtol=0)
    # the softmax's weights: one row [0, ln 3] -> 1/4, 3/4 -> x = -1/4 + 3/4; at temperature 2: 1 : √3
    g = torch.tensor([[[[0.0, math.log(3.0)]]]])
    assert float(spatial_softmax(g)[0, 0, 0]) == pytest.approx(0.5)
    r = math.sqrt(3.0)
    assert float(spatial_softmax(g, temperature=2.0)[0, 0, 0]) == pytest.approx((r - 1) / (r + 1))
    assert float(spatial_softmax(g)[0, 0, 1]) == -1.0  # one row sits at linspace(-1, 1, 1) = [-1], as in numpy
    # robomimic's flatten + Linear(2K -> D) is the sum of the K keypoint tokens
    tok = KeypointTokens(4, 6)
    p = torch.randn(2, 4, 2)
    flat = p.reshape(2, 8) @ tok.weight.reshape(8, 6) + tok.bias.sum(0)
    torch.testing.assert_close(tok(p).sum(1), flat)


def test_the_frozen_cnn_encodes_preprocessed_depth_in_a_di2_chain():
    cfg = cnn_cfg()
    chains = build_policy("di2", cfg)
    td = chains.deploy_rgbd(frame_batch(cfg, B=2))
    enc = chains.modules["vit"]
    for cam in cfg.cameras:
        depth_in = DepthPreprocess(cfg.preprocess, 32)(frame_batch(cfg, B=2)[keys.depth(cam)])
        # the one instance that encodes RGB encodes the release's 3-channel depth image
        torch.testing.assert_close(td[keys.vit_depth(cam)], enc(depth_in))
        assert td[keys.vit_depth(cam)].shape == td[keys.vit_rgb(cam)].shape == (2, 64, 32)
    assert td[keys.ACTION].shape == (2, 7) and torch.isfinite(td[keys.ACTION]).all()


def test_weights_from_a_file_and_a_checkpoint_round_trip(tmp_path):
    cfg = cnn_cfg(form="spatial_softmax", keypoints=4)
    chains = build_policy("rgb", cfg)
    torch.manual_seed(3)
    with torch.no_grad():
        for p in chains.modules["vit"].parameters():
            p.add_(torch.randn_like(p) * 0.1)
    x = torch.randn(2, 3, 32, 32)
    write_tensor_file(tmp_path / "cnn.safetensors", chains.modules["vit"].state_dict())
    loaded = build_policy("rgb", cfg.replace(vit={**cfg.vit.to_dict(), "weights": str(tmp_path / "cnn.safetensors")}))
    assert torch.equal(loaded.modules["vit"](x), chains.modules["vit"](x))
    back = load_checkpoint(save_checkpoint(tmp_path / "ck", chains))
    assert torch.equal(back.modules["vit"](x), chains.modules["vit"](x))
    with pytest.raises(FileNotFoundError, match="CNN encoder weights not found"):
        build_policy("rgb", cfg.replace(vit={**cfg.vit.to_dict(), "weights": str(tmp_path / "none.safetensors")}))


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("cnn") / "d", episodes_per_task=3, tasks=2, size=16)


def test_pretraining_trains_the_cnn_end_to_end_and_the_next_stage_caches_it_for_depth(data, tmp_path):
    model = cnn_cfg(tiny_config().replace(head={"use_proprio": True, "window": 4, "hidden": 32, "layers": 1,
                                                "chunk": 2}, codebook={"num_codes": 16}))
    model = model.replace(components={**model.components, "head": "chunk"},
                          vit={**model.vit.to_dict(), "freeze": False})
    cfg = tiny_run(data, tmp_path / "pre", use_cache=False, model=model.to_dict(), loss={"pose_loss": "l1"},
                   window={"random_shift": {"front": 2, "wrist": 2}},
                   train={"steps": 6, "ckpt_every": 3, "val_every": 3, "num_threads": 1})
    pre = run_stage(cfg)
    header = read_header(pre)
    assert "vit" in header["extra"]["trained_modules"] and header["config"]["components"]["vit"]["target"] == "cnn"
    trained = load_file(str(pre / "weights.safetensors"))
    fresh = build_policy("rgb", model).modules["vit"].state_dict()
    changed = [k for k in fresh if not torch.equal(fresh[k], trained[f"vit.{k}"])]
    assert "trunk.stem.0.weight" in changed and "pos" in changed  # the trunk and the token head trained
    # the checkpoint reloads (twice) with identical outputs, on images
    a, b = load_checkpoint(pre), load_checkpoint(pre)
    frames = frame_batch(a.cfg, B=2, depth=False)
    torch.testing.assert_close(a.deploy(frames.clone())[keys.ACTION], b.deploy(frames.clone())[keys.ACTION],
                               rtol=0, atol=0)
    # the warm-up: DI²'s depth branch on the frozen CNN's cached RGB and depth features
    warm = run_stage(tiny_run(data, tmp_path / "warm", stage="warmup", variant="di2", init_from=str(pre),
                              train={"steps": 2, "num_threads": 1}))
    after = load_file(str(warm / "weights.safetensors"))
    assert all(torch.equal(trained[k], after[k]) for k in trained if k.startswith("vit."))
    assert read_header(warm)["config"]["vit"]["freeze"] is True
    assert "proj_depth" in read_header(warm)["extra"]["trained_modules"]


@pytest.mark.parametrize(("args", "match"), [
    ({"widths": [0, 16]}, r"components\.vit\.widths = \[0, 16\]"),
    ({"widths": []}, r"components\.vit\.widths = \[\]"),
    ({"form": "vgg"}, r"'components\.vit\.form' = 'vgg' is not one of \['resnet', 'spatial_softmax'\]"),
    ({"blocks": 0}, r"components\.vit\.blocks = 0: must be >= 1"),
    ({"keypoints": 0}, r"components\.vit\.keypoints = 0"),
    ({"temperature": 0.0}, r"components\.vit\.temperature = 0.0"),
    ({"groups": 3}, r"components\.vit\.groups = 3 does not divide components\.vit\.widths \[8, 16\]"),
    ({"depth": 3}, r"unknown key 'components\.vit\.depth'"),
    ({"stem_stride": 3}, r"vit\.image_size = 32 is not a multiple of the CNN's stride 6"),
])
def test_bad_configs_are_config_errors_naming_the_key(args, match):
    with pytest.raises(ConfigError, match=match):
        build_policy("rgb", cnn_cfg(**args))


def test_bad_images_name_the_shape():
    enc = CNNEncoder(CNNConfig(widths=(8,), groups=4), image_size=32, width=16)
    with pytest.raises(ValueError, match=r"CNN encoder input image .*expected trailing shape \[3, 32, 32\], "
                                         r"got \[2, 3, 16, 16\]"):
        enc(torch.zeros(2, 3, 16, 16))
    with pytest.raises(ValueError, match=r"got \[2, 1, 32, 32\]"):
        enc(torch.zeros(2, 1, 32, 32))
    with pytest.raises(ValueError, match="expected a normalised float image, got dtype torch.uint8"):
        enc(torch.zeros(2, 3, 32, 32, dtype=torch.uint8))


def test_the_peer_recipe_is_the_shipped_recipe_with_the_cnn_the_shift_and_the_chunk_head():
    from di2_trl.recipes.common import CONFIG_DIR, load_run_config

    peer = load_run_config(CONFIG_DIR / "cnn_peer.yaml", stage="pretrain")
    shipped = load_run_config(CONFIG_DIR / "pretrain.yaml", stage="pretrain")
    assert not peer.use_cache and not peer.model.vit.freeze and peer.init_from == ""
    assert peer.window.random_shift == {"front": 4, "wrist": 4} and peer.loss.pose_loss == "l1"
    assert peer.model.components["head"] == "chunk" and peer.model.head.chunk == 8
    # the rest as pretrain.yaml: the same policy around the encoder, the same budget, optimiser and average, but
    # the cosine over its own 6,000 steps, as the policy it was measured against (d212dbc5…, sessions 19-20)
    budget = (peer.train.steps, peer.train.batch_size, peer.train.optim.decay)
    assert budget == (shipped.train.steps, shipped.train.batch_size, shipped.train.optim.decay) == (6000, 16, "all")
    assert peer.train.optim == shipped.train.optim.replace(cosine_steps=0)
    assert shipped.train.optim.cosine_steps == 12000 and peer.train.ema_decay == shipped.train.ema_decay == 0.999
    for part in ("perceiver", "fusion", "text", "dcm", "codebook", "preprocess"):
        assert getattr(peer.model, part) == getattr(shipped.model, part), part
    assert peer.model.width == shipped.model.width
    assert peer.model.head.replace(chunk=shipped.model.head.chunk) == shipped.model.head
    assert peer.window.replace(random_shift={}) == shipped.window
    enc = build_policy("rgb", peer.model).modules["vit"]
    assert isinstance(enc, CNNEncoder) and enc(torch.zeros(1, 3, 64, 64)).shape == (1, 64, 64)
