"""`di2 reproduce` end to end at a tiny size (two suites, every method, both inputs, the analyses and
the report), its resume, and its config errors."""

from __future__ import annotations

import json

import pytest

from di2_trl.config import ConfigError
from di2_trl.data.synthetic import make_synthetic_dataset
from di2_trl.recipes.train_stage import run_stage
from di2_trl.study.config import ReproduceConfig, load_config
from di2_trl.study.runs import eval_config, eval_plan
from tests.test_recipes import tiny_run

TASKS = ["object/red_can_in_basket", "goal/open_drawer"]


def test_presets_and_config_errors():
    small = load_config("small", [])
    assert small.trials >= 20 and len(small.tasks) >= 4
    assert len({t.split("/")[0] for t in small.tasks}) == 4  # every target suite
    paper = load_config("paper", [])
    assert len(paper.tasks) == 40 and paper.demos == 50 and paper.trials == 50
    assert load_config("small", ["trials=30"]).trials == 30
    with pytest.raises(ValueError, match="base"):
        ReproduceConfig(tasks=["base/orange_cube_on_green_plate"])
    with pytest.raises(ValueError, match="trials"):
        ReproduceConfig(trials=51)
    with pytest.raises((ValueError, KeyError), match="nope"):
        ReproduceConfig(tasks=["goal/nope"])
    with pytest.raises(ConfigError, match="unknown_key"):
        load_config("small", ["unknown_key=1"])
    # the evaluation backend reaches every evaluation's config; the ray backend is the phases' (--backend ray)
    assert eval_config(small, False).backend == "process"  # the CPU scale's faster backend
    assert eval_config(load_config("paper", []), False).backend == "parallel_env"
    assert eval_config(load_config("small", ["eval_backend=parallel_env"]), False).backend == "parallel_env"
    with pytest.raises((ConfigError, ValueError), match="eval_backend"):
        load_config("small", ["eval_backend=ray"])


def test_reproduce_tiny_end_to_end_and_resume(tmp_path, capsys):
    from di2_trl.cli import main

    data = make_synthetic_dataset(tmp_path / "syn", episodes_per_task=3, tasks=1, size=16)
    pre = run_stage(tiny_run(data, tmp_path / "pre", train={"steps": 2}))
    out = tmp_path / "study"
    argv = ["reproduce", "--no-progress", f"out_dir={out}", f"init_from={pre}", f"tasks={json.dumps(TASKS)}",
            "demos=2", "size=32", "trials=1", "workers=1", "batch_size=2", "warmup_steps=2", "align_steps=2",
            "codebook_steps=1", "finetune_steps=2", "max_steps=3", "videos=1", "analysis_episodes=1",
            "noise_tasks=1", "noise_trials=1", "noise_severities=[0.0,1.0]",
            "--probe-budget", "2", "--publish", str(tmp_path / "pub" / "RESULTS.md")]
    assert main(argv) == 0
    assert "warmup-di2" not in capsys.readouterr().err  # --no-progress hides the training loops' bars too
    text = (out / "RESULTS.md").read_text()
    for needle in ("Table II", "Table I ", "Table III", "The paper's claims", "DI²", "RGB-D-RF", "CMKD",
                   "CRD", "MM Prompt", "Data Aug", "Ours*", "63.15", "36.95", "not in the paper", "Action error",
                   "Robustness", "training budget", "| 2× | 4/4/2/4 | 8 |"):
        assert needle in text, needle
    claims = json.loads((out / "claims.json").read_text())
    assert set(claims) >= {"di2_beats_rgb_rf", "depth_removal", "codebook_lowers_action_error",
                           "di2_beats_distillation_and_dropout"}
    # every planned evaluation ran on both tasks, one trial each
    runs = sorted(p.parent.relative_to(out / "eval").as_posix() for p in (out / "eval").glob("*/*/results.json"))
    assert len(runs) == 14 and "rgbd/di2" in runs and "rgb/di2_mlp" in runs and "rgb/di2_mlp_no_dac" in runs
    for p in (out / "eval").glob("*/*/results.json"):
        assert len(json.loads(p.read_text())["episodes"]) == len(TASKS)
    pub = (tmp_path / "pub" / "RESULTS.md").read_text()
    assert "](results/report_rgb.png)" in pub and (tmp_path / "pub" / "results" / "report_rgb.png").is_file()
    assert (tmp_path / "pub" / "results" / "eval" / "rgb" / "di2" / "results.json").is_file()
    timing = json.loads((out / "timing.json").read_text())
    assert timing["runs"] == 1 and set(timing["phases"]) == {"data", "train", "eval", "analyses", "probe_budget2x"}
    probe = json.loads((out / "probe_budget2x" / "probe.json").read_text())
    assert probe["steps"]["baseline"] == 8 and probe["rates"]["di2"]["trials"] == len(TASKS)
    # rerun: everything is found complete, nothing is redone, the timing records a second run
    before = {p: p.stat().st_mtime_ns for p in out.glob("train/*/*/model/weights.safetensors")}
    assert main(argv) == 0
    assert before == {p: p.stat().st_mtime_ns for p in out.glob("train/*/*/model/weights.safetensors")}
    assert json.loads((out / "timing.json").read_text())["runs"] == 2
    # the same directory with another config is refused
    assert main([*argv[:-4], "trials=2"]) != 0
    assert "another config" in capsys.readouterr().err


def test_eval_plan_covers_every_method_and_input(tmp_path):
    ck = {v: tmp_path / v for v in ("rgb", "rgbd", "data_aug", "mm_prompt", "cmkd", "crd", "di2", "di2_mlp",
                                   "di2_no_dac", "di2_mlp_no_dac")}
    plan = eval_plan(ck)
    rgb = {n for n, m, _, _ in plan if m == "rgb"}
    rgbd = {n for n, m, _, _ in plan if m == "rgbd"}
    assert len(rgb) == 10 and rgbd == {"rgbd/rgbd", "rgbd/data_aug", "rgbd/mm_prompt", "rgbd/di2"}
