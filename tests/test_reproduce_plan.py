"""`di2 reproduce --plan`: the cost of a study from the measured rates, checked against the rates file by
hand-written arithmetic (a changed rate changes the plan), and the rates file against docs/BENCHMARKS.md."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from di2_trl import envs
from di2_trl.study.config import ABLATIONS, BASELINES, load_config
from di2_trl.study.plan import RATES, RatesError, load_rates, make_plan

ROOT = Path(__file__).resolve().parents[1]


def _core_hours_by_hand(cfg, r: dict) -> dict[str, float]:
    """Core-hours per group, from the config and the rates, written out here independently of the planner."""
    cores, expert = r["eval"]["cores"], r["expert_episode_steps"]["value"]
    limit = sum(envs.get_task(t).max_steps for t in cfg.tasks)
    one_eval = cfg.trials * limit / r["eval"]["value"] + r["eval_startup"]["value"]
    noise_limit = sum(envs.get_task(t).max_steps for t in cfg.tasks[: cfg.noise_tasks])
    noise_runs = 4 * len(cfg.noise_severities) + 1  # rgbd, data_aug, mm_prompt, DI² on RGB-D; DI² on RGB once
    noise_runs -= 4 + 1  # severity 0 and the RGB run: the tables' evaluations' first states, copied
    noise = noise_runs * (cfg.noise_trials * noise_limit / r["eval"]["value"] + r["eval_startup"]["value"])
    tr = r["train"]["values"]
    b = cfg.batch_size
    di2 = (cfg.warmup_steps * b / tr["warmup"] + cfg.align_steps * b / tr["align"]
           + cfg.codebook_steps * b / tr["codebook"] + cfg.finetune_steps * b / tr["finetune"])
    # the ablations train only what DI² (or the MLP row) does not train alike: the DCM alone takes DI²'s
    # warm-up and align; MLP + DAC the warm-up and align of the MLP row (no DCM, no DAC), trained first
    codebook, finetune = cfg.codebook_steps * b / tr["codebook"], cfg.finetune_steps * b / tr["finetune"]
    ablations = (di2 - codebook) + finetune + (codebook + finetune)
    base = (cfg.warmup_steps + cfg.finetune_steps) * b
    baselines = base * (1 / tr["baseline/rgb"] + 3 / tr["warmup"] + 2 / tr["baseline/cmkd"])
    return {
        "collect": len(cfg.tasks) * cfg.demos * expert / r["collect"]["value"] * r["collect"]["cores"] / 3600,
        "cache": len(cfg.tasks) * cfg.demos * expert / r["feature_cache"]["value"] * 2 / 3600,
        "train": (di2 + ablations + baselines) * r["train"]["cores"] / 3600,
        "eval": 14 * one_eval * cores / 3600,
        "noise": noise * cores / 3600,
        # DI² and its three ablations, RGB-only, the first closed_loop_trials states of every task
        "closed_loop": 4 * (cfg.closed_loop_trials * limit / r["eval"]["value"] + r["eval_startup"]["value"])
        * cores / 3600,
    }


def test_paper_plan_arithmetic_follows_the_rates():
    cfg = load_config("paper", [])
    rates = load_rates()
    plan = make_plan(cfg, rates)
    t = plan["total"]
    assert t["demonstrations"] == 40 * 50
    assert t["eval_episodes"] == 14 * 40 * 50 + (4 * 4) * 40 * 20 + 4 * 40 * 2
    assert t["train_steps"] == 65_000 + 60_000 + 20_000 + 25_000 + len(BASELINES) * 40_000
    assert plan["train_steps"]["di2"] == {"warmup": 20_000, "align": 20_000, "codebook": 5_000, "finetune": 20_000}
    assert plan["train_steps"]["di2_mlp_no_dac"] == {"warmup": 20_000, "align": 20_000, "finetune": 20_000}
    assert plan["train_steps"]["di2_no_dac"] == {"finetune": 20_000}
    assert plan["train_steps"]["di2_mlp"] == {"codebook": 5_000, "finetune": 20_000}
    assert plan["train_steps"]["crd"] == {"baseline": 40_000} and set(plan["train_steps"]) == {
        "di2", *ABLATIONS, *BASELINES}
    hand = _core_hours_by_hand(cfg, rates["rates"])
    assert t["core_hours"] == pytest.approx(sum(hand.values()), rel=1e-9)
    rows = {r["phase"]: r for r in plan["phases"]}
    assert rows["analysis/noise"]["core_hours"] == pytest.approx(hand["noise"], rel=1e-9)
    assert rows["analysis/closed_loop"]["core_hours"] == pytest.approx(hand["closed_loop"], rel=1e-9)
    assert rows["data/cache"]["core_hours"] == pytest.approx(hand["cache"], rel=1e-9)
    assert t["gpu_hours"] is None and "no GPU rate" in plan["gpu"]
    # the longest chain: data, cache, DI²'s four stages, then its slowest evaluation or analysis
    assert t["critical_path_h"] < t["seconds"] / 3600


def test_a_changed_rate_changes_the_plan(tmp_path):
    cfg = load_config("small", ["trials=10"])
    data = json.loads(RATES.read_text())
    before = make_plan(cfg, load_rates())
    assert cfg.eval_backend == "process"  # the small scale's: priced with rates.eval_process
    data["rates"]["eval_process"]["value"] *= 2
    data["rates"]["eval"]["value"] *= 3  # the other backend's rate: no effect on this plan
    data["rates"]["train"]["values"]["align"] /= 4
    data["rates"]["train"]["cores"] = 8
    data["rates"]["eval_process"]["gpus"] = 1
    path = tmp_path / "rates.json"
    path.write_text(json.dumps(data))
    after = make_plan(cfg, load_rates(path))
    rows0 = {r["phase"]: r for r in before["phases"]}
    rows1 = {r["phase"]: r for r in after["phases"]}
    start = data["rates"]["eval_startup"]["value"]
    ev0, ev1 = rows0["eval/rgb/di2"]["seconds"], rows1["eval/rgb/di2"]["seconds"]
    assert ev1 - start == pytest.approx((ev0 - start) / 2)
    assert rows1["eval/rgb/di2"]["gpu_hours"] == pytest.approx(ev1 / 3600)
    assert rows1["train/di2/align"]["seconds"] == pytest.approx(4 * rows0["train/di2/align"]["seconds"])
    assert rows1["train/di2/align"]["core_hours"] == pytest.approx(16 * rows0["train/di2/align"]["core_hours"])
    assert after["total"]["gpu_hours"] > 0 and after["total"]["core_hours"] != before["total"]["core_hours"]
    assert rows1["eval/rgb/di2"]["rates"] == ["eval_process"] and after["config"]["eval_backend"] == "process"


def test_the_eval_rate_is_the_backends(tmp_path):
    data = json.loads(RATES.read_text())
    rates = load_rates()
    small = load_config("small", ["trials=10"])
    batched = load_config("small", ["trials=10", "eval_backend=parallel_env"])
    limit = sum(envs.get_task(t).max_steps for t in small.tasks)
    start = data["rates"]["eval_startup"]["value"]
    for cfg, key in ((small, "eval_process"), (batched, "eval")):
        row = {r["phase"]: r for r in make_plan(cfg, rates)["phases"]}["eval/rgb/di2"]
        assert row["rates"] == [key]
        assert row["seconds"] == pytest.approx(10 * limit / data["rates"][key]["value"] + start, rel=1e-9)
    assert {r["phase"]: r for r in make_plan(load_config("paper", []), rates)["phases"]}[
        "eval/rgb/di2"]["rates"] == ["eval"]  # the paper scale keeps one batched policy (a GPU)
    del data["rates"]["eval_process"]
    path = tmp_path / "rates.json"
    path.write_text(json.dumps(data))
    with pytest.raises(RatesError, match=rf"{path}: the study evaluates with the process backend but the rates "
                                         "file has no 'rates.eval_process'"):
        make_plan(small, load_rates(path))
    assert make_plan(batched, load_rates(path))["total"]["core_hours"] > 0


def test_the_rates_are_the_figures_of_benchmarks_md():
    text = (ROOT / "docs" / "BENCHMARKS.md").read_text()
    rates = load_rates()["rates"]
    for key, entry in rates.items():
        values = entry.get("values") or {"value": entry["value"]}
        for name, v in values.items():
            assert f"{v:g}" in text, f"rates.{key}.{name} = {v} is not a figure of docs/BENCHMARKS.md"
        assert entry["section"].split(" (")[0].split(",")[0] in text, key
        assert "docs/rates.json" in text


def test_bad_rates_files_are_refused_naming_file_and_key(tmp_path):
    data = json.loads(RATES.read_text())
    data["rates"]["train"]["values"]["finetune"] = 0
    bad = tmp_path / "rates.json"
    bad.write_text(json.dumps(data))
    with pytest.raises(RatesError, match=rf"{bad}: 'rates.train.finetune' must be a positive number"):
        load_rates(bad)
    del data["rates"]["collect"]
    bad.write_text(json.dumps(data))
    with pytest.raises(RatesError, match="missing rate 'rates.collect'"):
        load_rates(bad)
    with pytest.raises(FileNotFoundError, match="rates file not found"):
        load_rates(tmp_path / "none.json")


def test_cli_plan_prints_and_writes_without_running(tmp_path, capsys):
    from di2_trl.cli import main

    out = tmp_path / "study"
    assert main(["reproduce", "--scale", "paper", "--plan", f"out_dir={out}"]) == 0
    text = capsys.readouterr().out
    assert "core-hours" in text and "| di2 | 20,000 | 20,000 | 5,000 | 20,000 |" in text
    assert sorted(p.name for p in out.iterdir()) == ["plan.json", "plan.md"]  # nothing ran
    plan = json.loads((out / "plan.json").read_text())
    assert plan["scale"] == "paper" and plan["total"]["demonstrations"] == 2000


def test_the_phases_come_after_what_they_need():
    from di2_trl.study.phases import study_phases

    phases = study_phases(load_config("small", []), probe_budget=2)
    seen: set[str] = set()
    for p in phases:  # in an order that runs: every phase after the phases it needs
        assert set(p.after) <= seen, p.name
        seen.add(p.name)
    assert len(seen) == len(phases)
    after = {p.name: set(p.after) for p in phases}
    assert after["train/di2/baselines/crd"] == after["train/di2/baselines/cmkd"] == {"train/di2/warmup"}
    assert after["train/di2/align"] == {"train/di2/warmup"} and after["train/di2/warmup"] == {"data/cache"}
    # the ablations start from the stages DI² (or the MLP row) trains alike, which are not phases of their own
    assert after["train/di2_no_dac/finetune"] == {"train/di2/align"}
    assert after["train/di2_mlp_no_dac/align"] == {"train/di2_mlp_no_dac/warmup"}
    assert after["train/di2_mlp/codebook"] == {"train/di2_mlp_no_dac/align"}
    assert not {"train/di2_no_dac/warmup", "train/di2_no_dac/align", "train/di2_mlp/warmup",
                "train/di2_mlp/align"} & set(after)
    assert after["eval/rgbd/di2"] == after["eval/rgb/di2"] == {"train/di2/finetune"}
    # the noise sweep copies its runs without noise from the tables' evaluations: it comes after them
    assert after["analysis/noise"] >= {"eval/rgbd/rgbd", "eval/rgbd/data_aug", "eval/rgbd/mm_prompt", "eval/rgbd/di2",
                                       "eval/rgb/di2"}
    assert after["data/combine"] == {f"data/{t}" for t in load_config("small", []).tasks}
    assert after["report"] >= {"probe_budget2x", "analysis/noise", "eval/rgb/rgb"}
