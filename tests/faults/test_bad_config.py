"""Out-of-range and non-finite config values: a clear error naming the field, before anything is written."""

from __future__ import annotations

from pathlib import Path

import pytest

from di2_trl.cli import main
from di2_trl.config import ConfigError
from di2_trl.io import atomic_write_json, read_json
from di2_trl.modules.config import ModelConfig, ViTConfig, tiny_config


@pytest.mark.parametrize(("overrides", "field"), [
    (["width=-1"], "ModelConfig.width"),
    (["fusion.heads=0"], "FusionConfig.heads"),
    (["vit.heads=0"], "ViTConfig.heads"),
    (["perceiver.latents=0"], "PerceiverConfig.latents"),
    (["codebook.num_codes=1"], "CodebookConfig.num_codes"),
    (["codebook.beta=.nan"], "CodebookConfig.beta"),
    (["codebook.decay=1.0"], "CodebookConfig.decay"),
    (["head.dropout=1.5"], "HeadConfig.dropout"),
    (["dropout_p_rgb=.inf"], "ModelConfig.dropout_p_rgb"),
    (["vit.patch=7"], "not a multiple of vit.patch"),
    (["vit.width=31"], "not divisible by vit.heads"),
    (["dropout_p_rgb=0.6", "dropout_p_depth=0.6"], "must be <= 1"),
    (["cameras=[front, front]"], "cameras must be distinct"),
])
def test_model_config_ranges(overrides: list[str], field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        tiny_config().with_overrides(overrides, source="model.yaml")


def test_direct_construction_is_checked_too() -> None:
    with pytest.raises(ConfigError, match=r"ModelConfig.width = -3 is outside \[1, inf\)"):
        ModelConfig(width=-3)
    with pytest.raises(ConfigError, match="ViTConfig.heads = 0"):
        ViTConfig(heads=0)


def test_json_never_holds_nan(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="non-finite"):
        atomic_write_json(tmp_path / "x.json", {"a": float("nan")})
    assert not (tmp_path / "x.json").exists()
    (tmp_path / "y.json").write_text('{"a": NaN}')
    with pytest.raises(ValueError, match=r"y.json.*NaN is not valid JSON"):
        read_json(tmp_path / "y.json")


@pytest.mark.parametrize(("argv", "message"), [
    (["collect", "--suite", "goal", "--task", "open_drawer", "--demos", "1", "--expert-noise", "nan"],
     "CollectConfig.expert_noise = nan"),
    (["collect", "--suite", "goal", "--task", "open_drawer", "--demos", "1", "--size", "100000"],
     "CollectConfig.size"),
])
def test_cli_refuses_bad_values_before_writing(tmp_path: Path, capsys, argv: list[str], message: str) -> None:
    out = tmp_path / "out"
    assert main([*argv, "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not out.exists()


def test_eval_refuses_non_finite_and_huge_values(tmp_path: Path, capsys) -> None:
    from di2_trl.evaluation.runner import EvalConfig

    with pytest.raises(ConfigError, match="EvalConfig.depth_noise = nan"):
        EvalConfig(modality="rgbd", depth_noise=float("nan"))
    with pytest.raises(ConfigError, match="EvalConfig.max_steps"):
        EvalConfig(max_steps=10**14)
    rc = main(["eval", "shipped-does-not-matter", "--suite", "goal", "--modality", "rgbd", "--depth-noise", "nan",
               "--out", str(tmp_path / "e"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "depth_noise" in err and "Traceback" not in err
