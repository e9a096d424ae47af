"""bench/learning_curve.py: the zero-shot curve's paired counts and its slope, checked by hand-written numbers."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from di2_trl import envs
from di2_trl.evaluation.results import Episode, EvalResults

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    spec = importlib.util.spec_from_file_location("learning_curve", ROOT / "bench" / "learning_curve.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


TASKS = ("base/open_brown_drawer", "base/close_brown_drawer")


def _run(tmp: Path, name: str, wins: list[bool], tasks: tuple[str, ...] = TASKS) -> Path:
    eps = [Episode(task=t, init_index=i, init_seed=envs.get_task(t).eval_seeds[i], success=w, steps=10, ret=float(w))
           for t in tasks for i, w in enumerate(wins)]
    out = tmp / name
    EvalResults("rgb", "rgb", "ckpt", episodes=eps).save(out)
    return out


def test_slope_is_the_least_squares_line() -> None:
    # points (2k, 10), (4k, 20), (6k, 24): mean x 4000, mean y 18; sxy = -2000*-8 + 0 + 2000*6 = 28000,
    # sxx = 8e6 -> 0.0035 per step = 3.5 points per 1,000 steps
    assert _bench().slope_per_1k([(2000, 10.0), (4000, 20.0), (6000, 24.0)]) == pytest.approx(3.5)


def test_curve_counts_pairs_and_extrapolates(tmp_path: Path, monkeypatch, capsys) -> None:
    a = _run(tmp_path, "a", [True, False, False, False, False])  # 2/10
    b = _run(tmp_path, "b", [False, True, True, True, False])  # 6/10: 6 only here, 2 only in a
    monkeypatch.setattr(sys, "argv", ["lc", f"1000={a}", f"3000={b}", "--target", "80", "--out",
                                      str(tmp_path / "c.md")])
    _bench().main()
    out = capsys.readouterr().out
    assert "| 3,000 | 6/10 (60.0 %)" in out
    assert "+40.0 pts (only this 6, only 1000 2," in out
    got = json.loads((tmp_path / "c.json").read_text())
    assert got["slope_pts_per_1k"] == pytest.approx(20.0)  # 40 points over 2,000 steps
    assert got["steps_to_target"] == pytest.approx(1000.0)  # 20 more points at 20 per 1,000
    assert (tmp_path / "c.png").is_file()


def test_other_trials_are_refused(tmp_path: Path, monkeypatch) -> None:
    a = _run(tmp_path, "a", [True, False])
    b = _run(tmp_path, "b", [True, False], tasks=("base/open_brown_drawer", "base/stack_yellow_on_green"))
    monkeypatch.setattr(sys, "argv", ["lc", f"1000={a}", f"2000={b}"])
    with pytest.raises(SystemExit, match="step 2000 was evaluated on other trials"):
        _bench().main()
