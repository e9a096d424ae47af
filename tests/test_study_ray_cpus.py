"""`di2 reproduce --backend ray --train-cpus N`: the CPUs each phase asks Ray for, and the timing of a Ray study
(one that continues a local run included) without Ray itself: the scheduling rule and the timing files are pure."""

from __future__ import annotations

import json

import pytest

from di2_trl.io import atomic_write_json
from di2_trl.study.config import load_config
from di2_trl.study.phases import CACHE, COMBINE, EVAL, REPORT, TRAIN, Phase
from di2_trl.study.ray_backend import RECORD_FORMAT, _cpus, record_path, run_ray, write_timing
from di2_trl.study.seeds_report import study_wall_s


def _cfg(tmp_path, *extra: str):
    return load_config("small", [f"out_dir={tmp_path / 'study'}", "workers=2", *extra])


def test_training_phases_take_train_cpus_and_the_rest_keep_theirs(tmp_path):
    cfg = _cfg(tmp_path)
    train = Phase("train/di2/warmup", TRAIN, ("data/cache",), args={"variant": "di2", "run": "warmup"})
    probe = Phase("probe_budget2x", TRAIN, ("data/cache",), args={"factor": 2})  # trains and evaluates
    ev = Phase("eval/rgb/di2", EVAL, ("train/di2/finetune",))
    assert [_cpus(cfg, p, 1) for p in (train, probe, ev)] == [1, 2, 2]
    assert [_cpus(cfg, p) for p in (train, probe, ev)] == [2, 2, 2]
    assert _cpus(cfg, Phase("data/combine", COMBINE, ()), 1) == 1 and _cpus(cfg, Phase("report", REPORT, ())) == 1
    assert _cpus(cfg, Phase("data/cache", CACHE, ()), 1) == 2


def test_train_cpus_below_one_is_refused_before_ray_is_touched(tmp_path):
    with pytest.raises(ValueError, match=r"train_cpus must be >= 1 .*got 0"):
        run_ray(_cfg(tmp_path), train_cpus=0)


def _record(cfg, name: str, seconds: float) -> None:
    atomic_write_json(record_path(cfg.out_dir, name), {"format": RECORD_FORMAT, "phase": name, "seconds": seconds})


def test_a_ray_run_continuing_a_local_one_counts_the_local_time_once(tmp_path):
    cfg = _cfg(tmp_path, "seeds=2")
    top, seed0 = tmp_path / "study" / "timing.json", tmp_path / "study" / "seed0" / "timing.json"
    # what the local run left: the data at the top, seed 0's training and part of its evaluations
    atomic_write_json(top, {"phases": {"data": 100.0}, "runs": 1, "total_s": 100.0})
    atomic_write_json(seed0, {"phases": {"train": 50.0, "eval": 30.0}, "runs": 1, "total_s": 80.0})
    phases = [Phase("data/combine", COMBINE, ()),
              Phase("seed0/train/di2/warmup", TRAIN, (), args={"seed": 0}),
              Phase("seed0/eval/rgb/di2", EVAL, (), args={"seed": 0}),
              Phase("seed0/report", REPORT, (), args={"seed": 0}),
              Phase("seed1/eval/rgb/di2", EVAL, (), args={"seed": 1}),
              Phase("report", REPORT, ())]
    # on Ray the phases the local run finished are quick no-ops; the rest is new work
    for name, s in (("data/combine", 1.0), ("seed0/train/di2/warmup", 2.0), ("seed0/eval/rgb/di2", 20.0),
                    ("seed1/eval/rgb/di2", 40.0)):
        _record(cfg, name, s)
    write_timing(cfg, phases, 0.0, phases[3])  # seed 0's report
    write_timing(cfg, phases, 70.0, phases[5])  # the top report: the driver's wall time of this Ray run
    t_top, t_seed = json.loads(top.read_text()), json.loads(seed0.read_text())
    assert t_top["backend"] == "ray" and t_top["local"]["total_s"] == 100.0
    assert t_top["total_s"] == 170.0 and t_top["phases"] == {"data": 101.0}
    assert t_seed["phases"] == {"train": 52.0, "eval": 50.0} and t_seed["total_s"] == 102.0
    assert t_seed["local"]["total_s"] == 80.0
    # the study: the local run's 100 + 80 s, then the Ray run's 70 s of wall time
    assert study_wall_s(t_top, [t_seed]) == 250.0
    # a second Ray run adds its wall time; the local figures are not counted again
    write_timing(cfg, phases, 5.0, phases[5])
    write_timing(cfg, phases, 0.0, phases[3])
    t_top, t_seed = json.loads(top.read_text()), json.loads(seed0.read_text())
    assert t_top["total_s"] == 175.0 and t_top["runs"] == 2 and t_seed["total_s"] == 102.0
    assert study_wall_s(t_top, [t_seed]) == 255.0


def test_a_local_study_is_its_phases_in_sequence():
    top = {"phases": {"data": 100.0}, "total_s": 100.0}
    seeds = [{"phases": {"train": 50.0}, "total_s": 50.0}, {"phases": {"eval": 25.0}, "total_s": 25.0}]
    assert study_wall_s(top, seeds) == 175.0
