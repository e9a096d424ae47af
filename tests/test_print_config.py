"""`di2 train STAGE --print-config --preset NAME` prints exactly the config that the study's plan (or the
quickstart) trains that stage with; a preset states only what it changes over the stage's YAML."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from di2_trl.cli import main
from di2_trl.config import save_yaml
from di2_trl.recipes.common import load_run_config, resolve_checkpoint
from di2_trl.study.config import check_study_dir, data_dir, load_config
from di2_trl.study.phases import TRAIN, phase_training, study_phases
from di2_trl.study.runs import pipeline_configs


def _printed(capsys, *argv: str) -> dict:
    capsys.readouterr()
    assert main(["train", *argv, "--print-config"]) == 0
    return yaml.safe_load(capsys.readouterr().out)


def _planned(scale: str, name: str) -> dict:
    """The config of the study's training phase ``name``, as the study runs it."""
    cfg = load_config(scale, [])
    phase = next(p for p in study_phases(cfg) if p.name == name)
    assert phase.kind == TRAIN
    return phase_training(cfg, phase).config.to_dict()


@pytest.mark.parametrize(("argv", "phase"), [
    (("align",), "train/di2/align"),
    (("warmup",), "train/di2/warmup"),
    (("codebook",), "train/di2/codebook"),
    (("finetune",), "train/di2/finetune"),
    (("cmkd",), "train/di2/baselines/cmkd"),
    (("baseline", "variant=rgbd"), "train/di2/baselines/rgbd"),
    (("align", "variant=di2_mlp_no_dac"), "train/di2_mlp_no_dac/align"),
])
def test_the_small_preset_prints_what_the_study_trains(capsys, argv, phase):
    assert _printed(capsys, argv[0], "--preset", "small", *argv[1:]) == _planned("small", phase)


def test_the_paper_preset_and_the_overrides_over_a_preset(capsys):
    paper = _printed(capsys, "--preset", "paper", "align")  # the option before STAGE works too
    assert paper == _planned("paper", "train/di2/align")
    assert paper["train"]["optim"]["lr"] == 1e-4 and paper["train"]["steps"] == 20000  # the paper states both
    got = _printed(capsys, "align", "--preset", "small", "train.steps=7", "train.optim.weight_decay=0.0")
    want = _planned("small", "train/di2/align")
    want["train"]["steps"], want["train"]["optim"]["weight_decay"] = 7, 0.0
    assert got == want


def test_the_quickstart_preset_prints_what_the_quickstart_trains(capsys):
    from di2_trl.recipes import pipeline
    from di2_trl.recipes.quickstart import pipeline_config
    from di2_trl.study.presets import QUICKSTART_OUT

    out = Path(QUICKSTART_OUT)
    runs = {r.name: r.config.to_dict()
            for r in pipeline.stage_runs(pipeline_config(out / "data", resolve_checkpoint("shipped"), out))}
    assert _printed(capsys, "align", "--preset", "quickstart") == runs["align"]
    assert _printed(capsys, "rgb", "--preset", "quickstart") == runs["baselines/rgb"]
    assert runs["align"]["train"]["steps"] == 300 and runs["codebook"]["train"]["steps"] == 150


def test_align_learning_rate_has_one_source():
    """align.yaml holds the rate the small study ran (docs/results/reproduce.yaml: align_lr 0.001); the small
    preset and the quickstart do not state it, the paper scale states its own."""
    published = yaml.safe_load((Path(__file__).resolve().parents[1] / "docs/results/reproduce.yaml").read_text())
    assert load_run_config(None, stage="align").train.optim.lr == published["align_lr"] == 1e-3
    small = load_config("small", [])
    assert small.align_lr is None
    pcfg = pipeline_configs(small, data_dir(small), resolve_checkpoint(small.init_from))[0]
    assert "lr" not in pcfg.align.get("optim", {}) and pcfg.train_of("align").optim.lr == 1e-3
    assert pcfg.warmup["optim"]["lr"] == small.lr  # what the study states, it states
    assert "name" not in pcfg.codebook.get("optim", {})  # the codebook's Adam is codebook.yaml's
    assert load_config("paper", []).align_lr == 1e-4


def test_a_study_that_stated_the_yaml_rate_resumes(tmp_path):
    cfg = load_config("small", [f"out_dir={tmp_path}"])
    save_yaml(cfg.replace(align_lr=1e-3), tmp_path / "reproduce.yaml")  # written when the preset stated it
    assert check_study_dir(cfg) == tmp_path
    save_yaml(cfg.replace(align_lr=1e-4), tmp_path / "reproduce.yaml")
    with pytest.raises(ValueError, match="another config"):
        check_study_dir(cfg)


def test_unknown_presets_keys_and_stages_are_refused(capsys):
    assert main(["train", "align", "--preset", "smal", "--print-config"]) == 2
    assert "did you mean 'small'" in capsys.readouterr().err
    assert main(["train", "align", "--preset", "small", "train.optim.lrr=1", "--print-config"]) == 2
    assert "did you mean 'lr'" in capsys.readouterr().err
    assert main(["train", "cmkd", "--preset", "quickstart", "--print-config"]) == 2
    assert "does not train stage 'baseline' of variant 'cmkd'" in capsys.readouterr().err
    assert main(["train", "pretrain", "--preset", "small", "--print-config"]) == 2
    assert "a preset gives the config of a stage it trains" in capsys.readouterr().err
