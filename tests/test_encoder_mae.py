"""Masked-autoencoder pre-training of the shared ViT: its formulas, the recipe, and what it hands the policy."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from di2_trl.checkpoint import CheckpointError, load_checkpoint, read_header, save_checkpoint
from di2_trl.config import ConfigError
from di2_trl.data.synthetic import make_synthetic_dataset
from di2_trl.io import read_json
from di2_trl.modules.config import ViTConfig, tiny_config
from di2_trl.modules.mae import MAEConfig, MAELoss, encode_visible, masked_reconstruction_loss, patchify, random_masking
from di2_trl.modules.vit import ViT, make_vit
from di2_trl.policies import build_policy
from di2_trl.recipes import encoder

VIT = {"image_size": 16, "patch": 4, "width": 16, "depth": 1, "heads": 2, "freeze": False}


def test_patchify_orders_patches_row_major_and_pixels_row_col_channel():
    img = torch.arange(2 * 3 * 4 * 4, dtype=torch.float32).view(2, 3, 4, 4)
    p = patchify(img, 2)
    assert p.shape == (2, 4, 12)
    # patch 1 = top-right 2x2 block; its first pixel is (row 0, col 2), channels 0, 1, 2
    assert p[0, 1, :3].tolist() == [img[0, 0, 0, 2], img[0, 1, 0, 2], img[0, 2, 0, 2]]
    # patch 2 = bottom-left block; its last pixel is (row 3, col 1) channel 2
    assert p[1, 2, -1] == img[1, 2, 3, 1]


def test_random_masking_keeps_exactly_k_distinct_patches():
    ids, mask = random_masking(5, 16, 4, torch.Generator().manual_seed(0))
    assert ids.shape == (5, 4) and mask.shape == (5, 16)
    for row in range(5):
        assert len(set(ids[row].tolist())) == 4
        assert mask[row, ids[row]].sum() == 0 and mask[row].sum() == 12  # 1 = hidden


def test_loss_is_the_mse_of_hidden_patches_on_normalised_pixels():
    pred = torch.tensor([[[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]]])
    target = torch.tensor([[[1.0, 2.0, 6.0], [5.0, 5.0, 5.0]]])
    mask = torch.tensor([[1.0, 0.0]])  # only patch 0 counts
    # raw pixels: ((1-1)^2 + (2-2)^2 + (3-6)^2) / 3 = 3
    assert masked_reconstruction_loss(pred, target, mask, norm_pix=False).item() == pytest.approx(3.0)
    # normalised: target patch 0 has mean 3, unbiased var ((−2)^2 + (−1)^2 + 3^2) / 2 = 7
    t = [(v - 3.0) / (7.0 + 1e-6) ** 0.5 for v in (1.0, 2.0, 6.0)]
    expected = sum((p - q) ** 2 for p, q in zip((1.0, 2.0, 3.0), t, strict=True)) / 3
    assert masked_reconstruction_loss(pred, target, mask, norm_pix=True).item() == pytest.approx(expected)


def test_encoding_every_patch_in_order_is_the_vits_forward():
    torch.manual_seed(0)
    vit = ViT(ViTConfig(**VIT))
    img = torch.randn(3, 3, 16, 16)
    ids = torch.arange(vit.num_patches).expand(3, -1)
    torch.testing.assert_close(encode_visible(vit, img, ids), vit(img))
    # a subset: the visible tokens attend to each other only, so the result differs from the full forward
    sub = encode_visible(vit, img, ids[:, :4])
    assert sub.shape == (3, 4, 16) and not torch.allclose(sub, vit(img)[:, :4])


def test_mae_loss_trains_the_vit_and_decoder():
    torch.manual_seed(0)
    loss = MAELoss(ViT(ViTConfig(**VIT)), MAEConfig(mask_ratio=0.75, decoder_width=16))
    assert loss.keep == 4
    out = loss(TensorDict({"image": torch.randn(2, 3, 16, 16)}, [2]))
    out["loss_mae"].backward()
    assert loss.network.patch_embed.weight.grad.abs().sum() > 0 and loss.decoder.pred.weight.grad is not None
    with pytest.raises(KeyError, match="image"):
        loss(TensorDict({}, []))


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "d", episodes_per_task=3, tasks=2, size=16)


def _cfg(data: Path, out: Path, **train) -> encoder.EncoderConfig:
    return encoder.EncoderConfig.from_dict({
        "datasets": [str(data)], "out_dir": str(out), "vit": VIT, "mae": {"decoder_width": 16},
        "val_fraction": 0.34, "random_shift": 2,
        "train": {"steps": 4, "batch_size": 8, "ckpt_every": 2, "val_every": 2, "val_batches": 1, "log_every": 1,
                  "num_threads": 1, "optim": {"warmup_steps": 0, "schedule": "constant", "lr": 1e-3}, **train},
    })


def test_recipe_writes_verified_vit_the_policy_loads(data, tmp_path):
    path = encoder.main(_cfg(data, tmp_path / "enc"))
    rec = read_json(tmp_path / "enc" / "encoder.json")
    assert rec["vit"]["freeze"] is True and rec["summary"]["steps"] == 4
    assert rec["data"]["train_frames"] > 0 and rec["data"]["val_frames"] > 0
    assert (tmp_path / "enc" / "logs").is_dir()
    vit = make_vit(ViTConfig(**{**VIT, "freeze": True}, weights=str(path)))
    assert vit.frozen
    # a different architecture named by the record is refused before any tensor is read
    with pytest.raises(ValueError, match="width: weights 16 != model 32"):
        make_vit(ViTConfig(**{**VIT, "width": 32}, weights=str(path)))
    # a replaced file is refused against the record's checksum
    blob = bytearray(path.read_bytes())
    blob[-1] ^= 1
    path.write_bytes(bytes(blob))
    with pytest.raises(CheckpointError, match="checksum"):
        make_vit(ViTConfig(**{**VIT, "freeze": True}, weights=str(path)))


def test_resumed_run_ends_with_the_same_vit(data, tmp_path):
    straight = encoder.main(_cfg(data, tmp_path / "a", steps=6))
    encoder.main(_cfg(data, tmp_path / "b", steps=4))
    with pytest.raises(FileExistsError):
        encoder.main(_cfg(data, tmp_path / "b", steps=6))  # an existing run needs --resume or --overwrite
    resumed = encoder.main(_cfg(data, tmp_path / "b", steps=6), resume=True)
    from safetensors.torch import load_file

    a, b = load_file(str(straight)), load_file(str(resumed))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_bad_encoder_configs_name_the_field(data, tmp_path):
    with pytest.raises(ConfigError, match="vit.freeze"):
        encoder.EncoderConfig.from_dict({"vit": {**VIT, "freeze": True}})
    with pytest.raises(ConfigError, match="cameras"):
        encoder.main(_cfg(data, tmp_path / "c").replace(cameras=["top"]))
    with pytest.raises(FileNotFoundError, match="nowhere"):
        encoder.main(_cfg(data, tmp_path / "d").replace(datasets=[str(tmp_path / "nowhere")]))
    with pytest.raises(ValueError, match="mask_ratio"):
        MAEConfig(mask_ratio=1.0)


def test_checkpoint_holds_the_vit_so_its_weights_file_may_go(data, tmp_path):
    path = encoder.main(_cfg(data, tmp_path / "enc").replace(vit=ViTConfig(image_size=32, patch=8, width=32,
                                                                              depth=1, heads=2, freeze=False)))
    cfg = tiny_config()
    cfg = cfg.replace(vit=cfg.vit.replace(weights=str(path)))
    chains = build_policy("rgb", cfg)
    ckpt = save_checkpoint(tmp_path / "ckpt", chains)
    header = read_header(ckpt)
    assert header["config"]["vit"]["weights"] is None and header["vit_weights_from"] == str(path)
    path.unlink()
    loaded = load_checkpoint(ckpt)
    for k, v in chains.modules["vit"].state_dict().items():
        assert torch.equal(loaded.modules["vit"].state_dict()[k], v)
