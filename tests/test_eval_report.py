import pytest

from di2_trl.evaluation.report import build_report
from di2_trl.evaluation.results import Episode, EvalResults


def _res(variant, modality, successes, n=10, suites=("spatial", "goal")):
    eps = [
        Episode(
            task=f"{s}/t0", init_index=i, init_seed=100 + i, success=i < successes, steps=10, ret=float(i < successes)
        )
        for s in suites
        for i in range(n)
    ]
    return EvalResults(variant=variant, modality=modality, checkpoint=f"ckpt/{variant}", episodes=eps)


def test_results_roundtrip(tmp_path):
    res = _res("di2", "rgb", 7)
    res.save(tmp_path)
    back = EvalResults.load(tmp_path)
    assert back.episodes == res.episodes and back.per_suite()["goal"].successes == 7


def test_results_rejects_other_format(tmp_path):
    (tmp_path / "results.json").write_text('{"format": "other"}')
    with pytest.raises(ValueError, match="results.json.*format"):
        EvalResults.load(tmp_path)


def test_report_tables_and_paired_test(tmp_path):
    out = build_report(
        [_res("rgb", "rgb", 2), _res("di2", "rgb", 9), _res("di2_no_dac", "rgb", 5), _res("rgbd", "rgbd", 8)],
        tmp_path / "report.md",
    )
    text = out.read_text()
    assert "Table I" in text and "Table II" in text and "Table III" in text
    # RGB-RF vs DI²: 14 trials only DI² succeeded, none only RGB-RF -> p = 2 / 2^14
    assert "| RGB-RF | 20.0" in text and "-70.0 (p=0.000122, n=20)" in text
    assert (tmp_path / "report_rgb.png").stat().st_size > 1000


def test_report_refuses_duplicates(tmp_path):
    with pytest.raises(ValueError, match="same method"):
        build_report([_res("rgb", "rgb", 2), _res("rgb", "rgb", 3)], tmp_path / "r.md")


def test_report_flags_incomplete_runs(tmp_path):
    part = _res("rgb", "rgb", 2)
    part.meta["complete"] = False
    text = build_report([part, _res("di2", "rgb", 9)], tmp_path / "r.md").read_text()
    assert "**Incomplete evaluations**" in text and "ckpt/rgb" in text
