"""The study headline the quickstart cites: the shipped file, what a short run's trials can show, the bad input."""

from __future__ import annotations

import json

import pytest
from scipy.stats import binomtest

from di2_trl.evaluation.stats import PairedComparison
from di2_trl.study.headline import (
    HEADLINE_FILE,
    headline_of,
    read_headline,
    smallest_significant_split,
    what_trials_show,
    write_headline,
)


def test_the_shipped_headline_is_the_published_pooled_claim():
    rec = read_headline()
    claims = json.loads((HEADLINE_FILE.parents[2] / "docs" / "results" / "claims.json").read_text())
    pooled = claims["di2_beats_rgb_rf"]
    for key in ("a", "b", "difference", "ci95", "n", "seeds", "verdict"):
        assert rec[key] == pooled[key], key
    study = json.loads((HEADLINE_FILE.parents[2] / "docs" / "results" / "init_policy.json").read_text())
    assert rec["policy_sha256"] == study["weights_sha256"]  # the policy the published study started from


@pytest.mark.parametrize("n", [1, 5, 6, 20, 300])
def test_smallest_significant_split_matches_scipy(n):
    d = smallest_significant_split(n)
    expected = next((k for k in range(1, n + 1) if binomtest(k, k, 0.5).pvalue < 0.05), None)
    assert d == expected
    assert smallest_significant_split(20) == 6  # 2 / 2**6 = 0.031; 2 / 2**5 = 0.0625


def test_two_lines_state_the_short_run_and_the_study():
    rec = {"a": 0.45, "b": 0.39, "difference": 0.06, "ci95": [-0.057, 0.17], "n": 300, "seeds": 3,
           "verdict": "same direction, not significant", "protocol": "5 tasks", "page": "docs/RESULTS.md"}
    text = what_trials_show(PairedComparison(both=4, only_a=2, only_b=8, neither=6), "DI²", "RGB-RF", rec)
    line1, line2 = text.split("\n")
    assert "20 paired trials" in line1 and "DI² − RGB-RF = -30 pts" in line1 and "2 vs 8" in line1
    assert "p = 0.11" in line1 and "at least 6" in line1 and "±20 pts" in line1  # Wilson(10, 20) = [0.299, 0.701]
    assert "DI² 45.0 % against RGB-RF 39.0 %, +6.0 pts, 95 % CI [-5.7, +17.0], over 300 pairs at 3 seeds" in line2
    assert "another pre-trained policy" not in line2
    pair = PairedComparison(both=4, only_a=2, only_b=8, neither=6)
    same = what_trials_show(pair, "DI²", "RGB-RF", {**rec, "policy_sha256": "a" * 64}, policy_sha256="a" * 64)
    assert same == text  # the study ran from this run's policy: nothing to add
    other = what_trials_show(pair, "DI²", "RGB-RF", {**rec, "policy_sha256": "a" * 64}, policy_sha256="b" * 64)
    assert "(5 tasks; another pre-trained policy: its weights `aaaaaaaa…`, this run's `bbbbbbbb…`;" in other
    too_few = what_trials_show(PairedComparison(1, 1, 1, 1), "A", "B", rec)
    assert "no gap can be significant" in too_few
    with pytest.raises(ValueError, match="non-finite"):
        what_trials_show(PairedComparison(1, 1, 1, 1), "A", "B", {**rec, "a": float("nan")})


def test_a_bad_headline_file_is_refused(tmp_path):
    with pytest.raises(ValueError, match="not a pooled study's claims.json"):
        headline_of({"depth_removal": {}}, "x")
    good = {"di2_beats_rgb_rf": {"claim": "c", "a": 0.5, "b": 0.4, "difference": 0.1, "ci95": [0, 0.2], "n": 10,
                                 "seeds": 2, "verdict": "holds"}}
    path = write_headline(good, "2 tasks", tmp_path / "h.json")
    assert read_headline(path)["protocol"] == "2 tasks"
    path.write_text(json.dumps({"format": "other"}))
    with pytest.raises(ValueError, match=r"h\.json: not a di2-study-headline/1 record"):
        read_headline(path)
