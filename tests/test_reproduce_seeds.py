"""`di2 reproduce --seeds N` with a subset of the methods: one study per fine-tuning seed over the one dataset,
pooled at the top (checked against the seeds' own result files), resumable; its phase graph and config errors."""

from __future__ import annotations

import json

import pytest

from di2_trl.evaluation.stats import mcnemar_exact
from di2_trl.study.config import ReproduceConfig, load_config
from tests.test_reproduce import TASKS


def _study_argv(out, pre) -> list[str]:
    return ["reproduce", "--no-progress", "--seeds", "2", f"out_dir={out}", f"init_from={pre}",
            f"tasks={json.dumps(TASKS)}", "methods=[rgb,rgbd,di2,di2_no_dac]", "demos=2", "size=32", "trials=2",
            "workers=1", "batch_size=2", "warmup_steps=2", "align_steps=2", "codebook_steps=1", "finetune_steps=2",
            "max_steps=3", "videos=0", "analysis_episodes=1", "closed_loop_trials=1", "noise_tasks=0"]


def _successes(path) -> dict[tuple[str, int], bool]:
    return {(e["task"], e["init_index"]): bool(e["success"]) for e in json.loads(path.read_text())["episodes"]}


def test_seeds_study_pools_its_seeds_and_resumes(tmp_path, capsys):
    from di2_trl.cli import main
    from di2_trl.data.synthetic import make_synthetic_dataset
    from di2_trl.recipes.train_stage import run_stage
    from tests.test_recipes import tiny_run

    data = make_synthetic_dataset(tmp_path / "syn", episodes_per_task=3, tasks=1, size=16)
    pre = run_stage(tiny_run(data, tmp_path / "pre", train={"steps": 2}))
    out = tmp_path / "study"
    argv = _study_argv(out, pre)
    assert main(argv) == 0
    # one dataset; each seed a whole study of the chosen methods only, trained at its own seed
    assert not (out / "seed0" / "data").exists() and (out / "data").is_dir()
    for s in (0, 1):
        runs = sorted(p.parent.relative_to(out / f"seed{s}" / "eval").as_posix()
                      for p in (out / f"seed{s}" / "eval").glob("*/*/results.json"))
        assert runs == ["rgb/di2", "rgb/di2_no_dac", "rgb/rgb", "rgb/rgbd", "rgbd/di2", "rgbd/rgbd"]
        assert (out / f"seed{s}" / "RESULTS.md").is_file() and (out / f"seed{s}" / "claims.json").is_file()
        cfg = (out / f"seed{s}" / "reproduce.yaml").read_text()
        assert f"seed: {s}" in cfg
    assert not (out / "seed0" / "train" / "di2" / "baselines" / "cmkd").exists()
    # the pooled DI² − RGB-RF, by hand from the four results files
    only_a = only_b = n = 0
    for s in (0, 1):
        a = _successes(out / f"seed{s}" / "eval" / "rgb" / "di2" / "results.json")
        b = _successes(out / f"seed{s}" / "eval" / "rgb" / "rgb" / "results.json")
        assert set(a) == set(b) and len(a) == 2 * len(TASKS)
        only_a += sum(a[k] and not b[k] for k in a)
        only_b += sum(b[k] and not a[k] for k in a)
        n += len(a)
    claims = json.loads((out / "claims.json").read_text())
    head = claims["di2_beats_rgb_rf"]
    assert claims["seeds"] == 2 and head["n"] == n == 8 and head["seeds"] == 2
    assert (head["only_a"], head["only_b"]) == (only_a, only_b)
    assert head["difference"] == pytest.approx((only_a - only_b) / n)
    assert head["p"] == pytest.approx(mcnemar_exact(only_a, only_b))
    lo, hi = head["ci95"]
    assert -1.0 <= lo <= hi <= 1.0 and len(head["per_seed"]) == 2
    assert claims["depth_removal"]["verdict"] != "not measured"
    assert claims["di2_beats_distillation_and_dropout"]["verdict"] == "not measured"  # no CMKD, CRD, ...
    assert [g["claim"] for g in claims["goals"]][0] == "di2_beats_rgb_rf"
    text = (out / "RESULTS.md").read_text()
    for needle in ("2 fine-tuning seeds", "| method | seed 0 | seed 1 | pooled |", "95 % CI", "Science goals",
                   "[seed 1](seed1/RESULTS.md)", "RGB-D-RF"):
        assert needle in text, needle
    from di2_trl.study.report import publish

    pub = publish(out, tmp_path / "pub" / "RESULTS.md")
    assert "](results/seed1/RESULTS.md)" in pub.read_text()
    assert (tmp_path / "pub" / "results" / "seed1" / "eval" / "rgb" / "di2" / "results.json").is_file()
    assert (tmp_path / "pub" / "results" / "seed1" / "RESULTS.md").is_file()
    assert (tmp_path / "pub" / "results" / "init_policy.json").read_text() == (out / "init_policy.json").read_text()
    # resume: nothing retrained; more seeds or another config in the same directory is refused
    weights = "seed*/train/**/model/weights.safetensors"
    before = {p: p.stat().st_mtime_ns for p in out.glob(weights)}
    # per seed: DI²'s 4 stages, the 2 baselines, DI² w/o DAC's fine-tuning (its warm-up and align are DI²'s)
    assert len(before) == 2 * 7 and not list(out.glob("seed*/train/di2_no_dac/warmup"))
    assert main(argv) == 0
    assert before == {p: p.stat().st_mtime_ns for p in out.glob(weights)}
    capsys.readouterr()
    assert main([*argv[:3], "3", *argv[4:]]) != 0
    assert "another config" in capsys.readouterr().err


def test_seed_phases_and_config_errors():
    from di2_trl.study.phases import study_phases

    cfg = load_config("small", ["seeds=2", "methods=[rgb,di2]"])
    phases = study_phases(cfg)
    seen: set[str] = set()
    for p in phases:
        assert set(p.after) <= seen, p.name
        seen.add(p.name)
    names = {p.name for p in phases}
    assert {"seed0/train/di2/warmup", "seed1/eval/rgb/rgb", "seed1/eval/rgbd/di2", "seed0/report", "report"} <= names
    assert not any("cmkd" in n or "analysis/actions" in n for n in names)  # no ablation: no action-error phase
    after = {p.name: set(p.after) for p in phases}
    assert after["seed1/train/di2/warmup"] == {"data/cache"} and after["report"] == {"seed0/report", "seed1/report"}
    assert sum(n.startswith("data/") for n in names) == len(cfg.tasks) + 2  # collected once
    assert {p.args["seed"] for p in phases if p.name.startswith("seed1/")} == {1}
    with pytest.raises(ValueError, match="seeds"):
        ReproduceConfig(seeds=0)
    with pytest.raises(ValueError, match="lacks di2"):
        ReproduceConfig(methods=["rgb"])
    with pytest.raises(ValueError, match="nope"):
        ReproduceConfig(methods=["di2", "nope"])


def test_seed_phases_run_one_by_one_as_ray_runs_them(tmp_path):
    """Every phase of a two-seed study through ``run_phase``, in graph order, with the timing the Ray
    scheduler writes before each report: the seeds' studies and the pooled report come out."""
    from di2_trl.data.synthetic import make_synthetic_dataset
    from di2_trl.recipes.train_stage import run_stage
    from di2_trl.study.phases import REPORT, run_phase, study_phases
    from di2_trl.study.ray_backend import write_timing
    from tests.test_recipes import tiny_run

    data = make_synthetic_dataset(tmp_path / "syn", episodes_per_task=3, tasks=1, size=16)
    pre = run_stage(tiny_run(data, tmp_path / "pre", train={"steps": 2}))
    over = [a for a in _study_argv(tmp_path / "study", pre)[4:] if not a.startswith("methods=")]
    cfg = load_config("small", [*over, "seeds=2", "methods=[rgb,di2]", "trials=1"])
    phases = study_phases(cfg)
    for p in phases:
        if p.kind == REPORT:
            write_timing(cfg, phases, 0.0, p)
        run_phase(cfg, p)
    claims = json.loads((tmp_path / "study" / "claims.json").read_text())
    assert claims["seeds"] == 2 and claims["di2_beats_rgb_rf"]["n"] == 2 * len(TASKS)
    assert claims["codebook_lowers_action_error"]["verdict"] == "not measured"  # no ablation was run
    for s in (0, 1):
        assert (tmp_path / "study" / f"seed{s}" / "RESULTS.md").is_file()
        assert json.loads((tmp_path / "study" / f"seed{s}" / "timing.json").read_text())["backend"] == "ray"


def test_a_study_may_grow_by_methods_only(tmp_path):
    from di2_trl.config import load_yaml
    from di2_trl.study.config import check_study_dir

    def cfg(*over: str) -> ReproduceConfig:
        return load_config("small", [f"out_dir={tmp_path}", *over])

    check_study_dir(cfg("methods=[rgb,di2]"))
    check_study_dir(cfg("methods=[rgb,di2,rgbd]"))  # more methods: the study grows
    assert load_yaml(ReproduceConfig, tmp_path / "reproduce.yaml").methods == ["rgb", "di2", "rgbd"]
    for refused in (["methods=[rgb,di2]"], ["methods=[di2,rgbd,cmkd]"], ["methods=[rgb,di2,rgbd,crd]", "trials=3"]):
        with pytest.raises(ValueError, match="another config"):  # fewer or other methods, or another field
            check_study_dir(cfg(*refused))
    check_study_dir(cfg("methods=[]"))  # every method
    with pytest.raises(ValueError, match="another config"):
        check_study_dir(cfg("methods=[rgb,di2,rgbd]"))
    assert load_yaml(ReproduceConfig, tmp_path / "reproduce.yaml").methods == []
    # an analysis written before the study grew is redone when its checkpoints are no longer the study's
    from pathlib import Path

    from di2_trl.study.runs import _done

    done = tmp_path / "action_error.json"
    done.write_text(json.dumps({"checkpoints": ["t/di2"], "summary": {}}))
    assert _done(done, "action error", [Path("t/di2")]) == {"checkpoints": ["t/di2"], "summary": {}}
    assert _done(done, "action error", [Path("t/di2"), Path("t/di2_no_dac")]) is None
    assert _done(tmp_path / "none.json", "action error", [Path("t/di2")]) is None
