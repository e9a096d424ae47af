"""Every bad Hugging Face backbone config is a BackboneError naming the directory (or file) and the key
(issue 33 item 6, issue 32 item 7); the model's preprocessor statistics are used, not refused."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

transformers = pytest.importorskip("transformers")

from di2_trl.modules.config import tiny_config  # noqa: E402
from di2_trl.modules.hf_vision import BackboneError, HFVisionBackbone  # noqa: E402
from di2_trl.policies import build_component  # noqa: E402

TINY = {"hidden_size": 32, "image_size": 32, "patch_size": 8, "num_hidden_layers": 1, "num_attention_heads": 2,
        "intermediate_size": 64}


@pytest.fixture()
def clip(tmp_path: Path) -> tuple[Path, object]:
    torch.manual_seed(0)
    model = transformers.CLIPVisionModel(transformers.CLIPVisionConfig(**TINY)).eval()
    model.save_pretrained(str(tmp_path / "clip"))
    return tmp_path / "clip", model


def _vit(path: Path | None = None, **over):  # noqa: ANN202
    spec = {"target": "hf", **({"path": str(path)} if path is not None else {}), **over.pop("args", {})}
    cfg = tiny_config().replace(components={"vit": spec}, **over)
    return build_component("vit", cfg)


def _edit(path: Path, **fields) -> Path:
    f = path / "config.json"
    f.write_text(json.dumps({**json.loads(f.read_text()), **fields}))
    return f


def test_the_components_mapping_is_checked(clip) -> None:
    path, _ = clip
    with pytest.raises(BackboneError, match=r"components.vit: \{target: hf\} needs 'path'"):
        _vit()
    with pytest.raises(BackboneError, match=r"components.vit: unknown key\(s\) \['patch'\] for target 'hf'"):
        _vit(path, args={"patch": 8})
    with pytest.raises(BackboneError, match=r"components.vit.path: expected a directory, got 3"):
        _vit(args={"path": 3})


@pytest.mark.parametrize(("field", "value", "model_key"),
                         [("patch", 4, "patch_size"), ("depth", 2, "num_hidden_layers"),
                          ("heads", 4, "num_attention_heads")])
def test_vit_sizes_that_disagree_with_the_model_are_refused(clip, field: str, value: int, model_key: str) -> None:
    path, _ = clip
    with pytest.raises(BackboneError, match=rf"{path}: .*vit.{field} = {value} but the model has \d+ \({model_key}\)"):
        _vit(path, vit={field: value})


@pytest.mark.parametrize(("fields", "message"), [
    ({"hidden_size": 128, "num_attention_heads": 12},
     r"'hidden_size' 128 is not a multiple of 'num_attention_heads' 12"),
    ({"patch_size": 0}, r"'patch_size' is 0; expected a positive integer"),
    ({"num_hidden_layers": "two"}, r"'num_hidden_layers' is 'two'; expected a positive integer"),
    ({"image_size": 30}, r"'image_size' 30 is not a multiple of 'patch_size' 8"),
    ({"layer_norm_eps": "x"}, r"transformers rejects it \(StrictDataclassFieldValidationError: .*'layer_norm_eps'"),
    ({"hidden_act": "nope"}, r"'hidden_act' is 'nope', not an activation transformers knows"),
])
def test_a_config_json_that_transformers_rejects_is_a_backbone_error(clip, fields: dict, message: str, capsys) -> None:
    path, _ = clip
    f = _edit(path, **fields)
    with pytest.raises(BackboneError, match=message) as err:
        _vit(path)
    assert str(err.value).startswith(str(f))


def test_a_clip_config_with_a_vision_config_names_the_nested_key(tmp_path: Path) -> None:
    (tmp_path / "m").mkdir()
    vision = {**TINY, "hidden_size": 128, "num_attention_heads": 12}
    (tmp_path / "m" / "config.json").write_text(json.dumps({"model_type": "clip", "vision_config": vision}))
    with pytest.raises(BackboneError, match=r"'vision_config.hidden_size' 128 is not a multiple"):
        HFVisionBackbone(tmp_path / "m", image_size=32, width=32)


def test_the_models_preprocessor_statistics_are_used(clip) -> None:
    path, model = clip
    mean, std = (0.5, 0.4, 0.3), (0.2, 0.25, 0.3)
    (path / "preprocessor_config.json").write_text(json.dumps({"image_mean": list(mean), "image_std": list(std)}))
    slot = _vit(path)  # the config's preprocess is OpenCLIP's: other statistics, converted
    ours = tiny_config().preprocess
    raw = torch.rand(2, 3, 32, 32)
    x = (raw - torch.tensor(ours.mean).view(3, 1, 1)) / torch.tensor(ours.std).view(3, 1, 1)
    theirs = (raw - torch.tensor(mean).view(3, 1, 1)) / torch.tensor(std).view(3, 1, 1)
    with torch.no_grad():
        torch.testing.assert_close(slot(x), model(pixel_values=theirs).last_hidden_state[:, 1:], rtol=1e-4, atol=1e-4)
    assert "inputs converted to mean [0.5, 0.4, 0.3]" in repr(slot)  # so a feature cache of other statistics is stale
    # the same statistics as the config's: nothing converted
    (path / "preprocessor_config.json").write_text(json.dumps({"image_mean": list(ours.mean),
                                                              "image_std": list(ours.std)}))
    same = _vit(path)
    assert torch.equal(same.in_scale, torch.ones(3, 1, 1)) and "converted" not in repr(same)


@pytest.mark.parametrize(("pre", "message"), [
    ({"image_mean": [0.5, 0.5], "image_std": [0.5] * 3}, r"'image_mean' is \[0.5, 0.5\]; expected 3 finite numbers"),
    ({"image_mean": [0.5] * 3, "image_std": [0.5, 0.0, 0.5]}, r"'image_std' is \[0.5, 0.0, 0.5\]; expected every"),
    ({"image_mean": [0.5] * 3, "image_std": "wide"}, r"'image_std' is 'wide'"),
])
def test_bad_preprocessor_statistics_name_the_file_and_key(clip, pre: dict, message: str) -> None:
    path, _ = clip
    (path / "preprocessor_config.json").write_text(json.dumps(pre))
    with pytest.raises(BackboneError, match=message) as err:
        _vit(path)
    assert str(err.value).startswith(str(path / "preprocessor_config.json"))


def test_cli_training_with_a_bad_backbone_is_a_one_line_error(clip, tmp_path: Path, capsys) -> None:
    from di2_trl.cli import main

    path, _ = clip
    _edit(path, hidden_size=128, num_attention_heads=12)
    cfg = tiny_config().replace(components={"vit": {"target": "hf", "path": str(path)}})
    from di2_trl.policies import build_policy

    with pytest.raises(BackboneError):
        build_policy("rgb", cfg)
    from di2_trl.data.synthetic import make_synthetic_dataset

    data = make_synthetic_dataset(tmp_path / "ds", episodes_per_task=2, tasks=1, size=16)
    rc = main(["train", "pretrain", f"out_dir={tmp_path / 'o'}", f"datasets=[{data}]", "train.steps=1",
               f"model.components={{vit: {{target: hf, path: {path}}}}}"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    assert f"{path / 'config.json'}: 'hidden_size' 128 is not a multiple of 'num_attention_heads' 12" in err
