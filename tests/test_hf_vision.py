"""Hugging Face vision backbones through the ``vit`` slot: tiny random CLIP / SigLIP / DINOv2 models
saved with ``save_pretrained`` and loaded offline; the slot's tokens equal transformers' own forward."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

transformers = pytest.importorskip("transformers")

from di2_trl.modules.hf_vision import BackboneError, HFVisionBackbone  # noqa: E402

TINY = {"hidden_size": 32, "image_size": 32, "patch_size": 8, "num_hidden_layers": 1, "num_attention_heads": 2,
        "intermediate_size": 64}
KINDS = {
    "clip": ("CLIPVisionConfig", "CLIPVisionModel", {}, 1),
    "siglip": ("SiglipVisionConfig", "SiglipVisionModel", {}, 0),
    "dinov2": ("Dinov2Config", "Dinov2Model", {}, 1),
    "dinov2_registers": ("Dinov2WithRegistersConfig", "Dinov2WithRegistersModel", {"num_register_tokens": 2}, 3),
}


def _save(root: Path, kind: str) -> tuple[Path, object, int]:
    cfg_name, model_name, extra, prefix = KINDS[kind]
    torch.manual_seed(0)
    model = getattr(transformers, model_name)(getattr(transformers, cfg_name)(**TINY, **extra)).eval()
    path = root / kind
    model.save_pretrained(str(path))
    return path, model, prefix


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_slot_tokens_equal_transformers_forward(tmp_path: Path, kind: str) -> None:
    path, model, prefix = _save(tmp_path, kind)
    slot = HFVisionBackbone(path, image_size=32, width=32)
    x = torch.randn(2, 3, 3, 32, 32)  # [B, T, C, H, W]: any leading dims
    with torch.no_grad():
        want = model(pixel_values=x.flatten(0, 1)).last_hidden_state[:, prefix:]
        got = slot(x)
    assert got.shape == (2, 3, 16, 32)
    torch.testing.assert_close(got.flatten(0, 1), want, rtol=0, atol=0)
    assert slot.frozen and not slot.training
    slot.train()
    assert not slot.training  # a frozen encoder stays in eval mode


def test_bad_backbones_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(BackboneError, match="directory not found"):
        HFVisionBackbone(tmp_path / "nope", image_size=32, width=32)
    bert = tmp_path / "bert"
    transformers.BertModel(transformers.BertConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                                                   intermediate_size=64)).save_pretrained(str(bert))
    with pytest.raises(BackboneError, match=r"model_type 'bert' is not a supported vision model"):
        HFVisionBackbone(bert, image_size=32, width=32)
    path, _, _ = _save(tmp_path, "clip")
    with pytest.raises(BackboneError, match=r"vit.image_size = 64 but the model has 32"):
        HFVisionBackbone(path, image_size=64, width=32)
    with pytest.raises(BackboneError, match=r"vit.width = 48 but the model has 32"):
        HFVisionBackbone(path, image_size=32, width=48)
    (path / "preprocessor_config.json").write_text(json.dumps({"image_mean": [0.5] * 3, "image_std": [0.5] * 3}))
    with pytest.raises(BackboneError, match="image_mean"):
        HFVisionBackbone(path, image_size=32, width=32, mean=(0.48, 0.45, 0.40), std=(0.26, 0.26, 0.27))
    HFVisionBackbone(path, image_size=32, width=32, mean=(0.5,) * 3, std=(0.5,) * 3)


def test_hf_backbone_through_the_vit_slot_and_checkpoints(tmp_path: Path) -> None:
    from di2_trl.checkpoint import CheckpointError, load_checkpoint, load_into, read_weights, save_checkpoint
    from di2_trl.modules.config import tiny_config
    from di2_trl.policies import build_policy

    path, model, prefix = _save(tmp_path, "clip")
    cfg = tiny_config().replace(components={"vit": {"target": "hf", "path": str(path)}})
    chains = build_policy("di2", cfg)  # a registry name and a directory: no code named, no trust needed
    assert isinstance(chains.modules["vit"], HFVisionBackbone)
    x = torch.rand(3, 3, 32, 32)
    with torch.no_grad():
        torch.testing.assert_close(chains.modules["vit"](x), model(pixel_values=x).last_hidden_state[:, prefix:])
    ck = save_checkpoint(tmp_path / "ck", chains)
    back = load_checkpoint(ck)
    assert isinstance(back.modules["vit"], HFVisionBackbone)
    for k, v in chains.modules.state_dict().items():
        assert torch.equal(back.modules.state_dict()[k], v)
    with pytest.raises(CheckpointError, match="vit"):
        # the project's ViT: another backbone
        load_into(build_policy("di2", tiny_config()).modules, read_weights(ck), source=ck, what="the model")
    (path / "model.safetensors").rename(path / "gone.safetensors")
    with pytest.raises(BackboneError, match="cannot load"):
        build_policy("di2", cfg)
