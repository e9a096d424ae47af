"""The study's statistics (issue #31): the crossed bootstrap, the seed-level t-test, the TOST, the McNemar power
and the verdict rule, each against hand-computed values and against scipy where scipy has the test; and the bad
inputs: one seed, methods or seeds evaluated on other trials, a malformed config key."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.stats as scipy_stats  # the test extra's (pyproject): every formula here is checked against it
import torch

from di2_trl.evaluation import stats
from di2_trl.evaluation.results import Episode, EvalResults
from di2_trl.study import report
from di2_trl.study.seeds_report import pooled_compare


# ------------------------------------------------------------------------------------------- distributions
def test_t_sf_matches_hand_values_and_scipy() -> None:
    assert stats.t_sf(1.0, 1) == pytest.approx(0.25, abs=1e-12)  # Cauchy: 1/2 - atan(1)/pi
    t = 1.7
    assert stats.t_sf(t, 2) == pytest.approx(0.5 - t / (2 * math.sqrt(t * t + 2)), abs=1e-12)  # df 2, closed form
    for t, df in [(0.3, 1), (-1.2, 2), (2.5, 4), (1.1175, 299), (8.0, 3), (40.0, 299), (-3.0, 7.5)]:
        assert stats.t_sf(t, df) == pytest.approx(scipy_stats.t.sf(t, df), rel=1e-9, abs=1e-300)


def test_normal_quantile_inverts_the_cdf() -> None:
    assert stats.normal_quantile(0.975) == pytest.approx(1.959963984540054, abs=1e-9)
    assert stats.normal_cdf(-1.0) == pytest.approx(scipy_stats.norm.cdf(-1.0), abs=1e-14)


# --------------------------------------------------------------------------------------------- McNemar
def test_exact_mcnemar_is_the_two_sided_binomial_test() -> None:
    assert stats.mcnemar_exact(0, 5) == 2 / 32  # hand: 2 * 0.5^5
    for a, b in [(61, 43), (10, 19), (86, 21), (3, 3), (0, 1), (74, 31)]:
        assert stats.mcnemar_exact(a, b) == pytest.approx(scipy_stats.binomtest(a, a + b, 0.5).pvalue, rel=1e-9)


# ------------------------------------------------------------------------------------ crossed bootstrap
def test_crossed_bootstrap_shares_one_draw_of_states_across_seeds() -> None:
    # two identical seeds, states [1, 0]: crossed, every drawn seed sees the same draw of states, so the
    # replicate is w0 / 2 with w0 ~ Binomial(2, 1/2): values 0, 1/2, 1 and variance 1/8 (hand). A nested
    # bootstrap (states redrawn per seed) would give Binomial(4, 1/2) / 4: variance 1/16.
    d = torch.tensor([[1.0, 0.0], [1.0, 0.0]], dtype=torch.float64)
    boots = stats.crossed_bootstrap(d, ["t", "t"], n_boot=40000, seed=3)
    assert set(boots.tolist()) == {0.0, 0.5, 1.0}
    assert boots.var().item() == pytest.approx(1 / 8, abs=0.004)
    # seeds [1, 0] on one state and a tie elsewhere: stat = c0 w0 / 4, c0, w0 ~ Binomial(2, 1/2) independent;
    # E[(c0 w0)^2] = 1.5^2, E[c0 w0] = 1: variance (2.25 - 1) / 16 = 0.078125 (hand)
    d2 = torch.tensor([[1.0, 0.0], [0.0, 0.0]], dtype=torch.float64)
    boots2 = stats.crossed_bootstrap(d2, ["t", "t"], n_boot=40000, seed=4)
    assert boots2.mean().item() == pytest.approx(0.25, abs=0.01)
    assert boots2.var().item() == pytest.approx(0.078125, abs=0.004)


def test_crossed_bootstrap_keeps_every_task_size() -> None:
    # task x: A wins both states, task y: ties -> every within-task resample gives +1/2 again
    d = torch.tensor([[1.0, 1.0, 0.0, 0.0]], dtype=torch.float64)
    assert set(stats.crossed_bootstrap(d, ["x", "x", "y", "y"], n_boot=500).tolist()) == {0.5}


def test_one_seed_is_scipys_one_level_percentile_bootstrap() -> None:
    rng = np.random.default_rng(0)
    d = rng.choice([-1.0, 0.0, 1.0], size=60, p=[0.2, 0.5, 0.3])
    boots = stats.crossed_bootstrap(torch.tensor(d[None]), ["t"] * 60, n_boot=20000, seed=1)
    lo, hi = stats._quantiles(boots, 0.95)
    ref = scipy_stats.bootstrap((d,), np.mean, n_resamples=20000, method="percentile", random_state=2,
                                vectorized=True).confidence_interval
    assert lo == pytest.approx(ref.low, abs=0.012) and hi == pytest.approx(ref.high, abs=0.012)
    # one state: a one-level bootstrap of the seeds
    seeds = rng.normal(size=8)
    boots = stats.crossed_bootstrap(torch.tensor(seeds[:, None]), ["t"], n_boot=20000, seed=1)
    ref = scipy_stats.bootstrap((seeds,), np.mean, n_resamples=20000, method="percentile", random_state=2,
                                vectorized=True).confidence_interval
    lo, hi = stats._quantiles(boots, 0.95)
    assert lo == pytest.approx(ref.low, abs=0.03) and hi == pytest.approx(ref.high, abs=0.03)


def _trials(task_values: dict[str, list[bool]]) -> dict[tuple, bool]:
    return {(task, i): v for task, values in task_values.items() for i, v in enumerate(values)}


def test_crossed_rate_pools_every_seed() -> None:
    r = stats.crossed_rate([_trials({"t": [True, True, False, False]}), _trials({"t": [True, False, False, False]})])
    assert (r["successes"], r["trials"], r["rate"]) == (3, 8, 3 / 8)
    lo, hi = r["ci95"]
    assert 0.0 <= lo < 3 / 8 < hi <= 1.0


# ---------------------------------------------------------------------------------------- seed-level test
def test_seed_ttest_is_scipys_paired_t_test() -> None:
    gaps = [0.12, 0.30, 0.01]  # DI² − MM Prompt per seed (the issue: p ≈ 0.23)
    got = stats.seed_ttest(gaps)
    mean, sd = sum(gaps) / 3, math.sqrt(sum((g - sum(gaps) / 3) ** 2 for g in gaps) / 2)
    assert got["t"] == pytest.approx(mean / (sd / math.sqrt(3)), rel=1e-12)  # hand
    assert got["df"] == 2 and got["p"] == pytest.approx(0.232, abs=0.001)
    assert got["p"] == pytest.approx(scipy_stats.ttest_1samp(gaps, 0.0).pvalue, rel=1e-9)
    a, b = [0.45, 0.48, 0.42, 0.50], [0.49, 0.35, 0.33, 0.41]
    ref = scipy_stats.ttest_rel(a, b)
    got = stats.seed_ttest([x - y for x, y in zip(a, b, strict=True)])
    assert got["t"] == pytest.approx(ref.statistic, rel=1e-9) and got["p"] == pytest.approx(ref.pvalue, rel=1e-9)


def test_one_seed_needs_two_for_the_seed_test_and_keeps_the_rest() -> None:
    assert stats.seed_ttest([0.1])["p"] is None and stats.seed_ttest([0.1])["note"] == "needs ≥ 2 seeds"
    a, b = _trials({"t": [True] * 6 + [False] * 2}), _trials({"t": [False] * 6 + [True, False]})
    r = stats.pooled_paired([(a, b)], n_boot=300)
    assert r["seed_test"]["note"] == "needs ≥ 2 seeds"
    assert r["p"] == stats.mcnemar_exact(6, 1) and len(r["ci95"]) == 2 and r["power"] > 0
    v = report.verdict(r)
    assert v in (report.HOLDS, report.SAME_DIRECTION)  # a verdict, from the trial-level part
    assert "seed-level t-test: needs ≥ 2 seeds" in report._effect(r)


# --------------------------------------------------------------------------------------------------- TOST
def test_tost_is_two_one_sided_t_tests() -> None:
    got = stats.tost_paired(10, 19, 300, 0.05)  # Ours* − DI²: hand, mean −0.03, se 0.017897
    se = math.sqrt(((29 - 300 * 0.03**2) / 299) / 300)
    assert got["p_lower"] == pytest.approx(stats.t_sf((0.05 - 0.03) / se, 299), rel=1e-12)
    assert got["p"] == pytest.approx(0.132, abs=0.001)
    d = np.array([1.0] * 10 + [-1.0] * 19 + [0.0] * 271)
    lower = scipy_stats.ttest_1samp(d, -0.05, alternative="greater").pvalue
    upper = scipy_stats.ttest_1samp(d, 0.05, alternative="less").pvalue
    assert got["p_lower"] == pytest.approx(lower, rel=1e-9) and got["p_upper"] == pytest.approx(upper, rel=1e-9)
    assert got["p"] == pytest.approx(max(lower, upper), rel=1e-9)
    with pytest.raises(ValueError, match="margin"):
        stats.tost_paired(1, 1, 10, 0.0)


# --------------------------------------------------------------------------------------------------- power
def test_mcnemar_power_reproduces_the_notes() -> None:
    # NOTES.md: 34.7 % discordance, 58.7 % of it favouring -> 300 pairs 0.39, 750 0.78, 1000 0.89
    for n, want in [(300, 0.39), (750, 0.78), (1000, 0.89)]:
        assert stats.mcnemar_power(n, 0.347, 0.587) == pytest.approx(want, abs=0.02)
    assert stats.mcnemar_pairs_for_power(0.347, 0.587) == pytest.approx(744.7, abs=1.0)


def test_mcnemar_power_by_hand_and_by_enumeration() -> None:
    # every pair discordant and favouring A: 5 pairs give p = 2/32 > 0.05 (power 0), 6 give 2/64 (power 1)
    assert stats.mcnemar_power(5, 1.0, 1.0) == 0.0 and stats.mcnemar_power(6, 1.0, 1.0) == pytest.approx(1.0)
    # n = 8: enumerate every outcome of every pair (A only, B only, concordant)
    n, pd, q = 8, 0.6, 0.8
    probs = {"a": pd * q, "b": pd * (1 - q), "c": 1 - pd}
    want = sum(math.prod(probs[x] for x in o) for o in itertools.product("abc", repeat=n)
               if stats.mcnemar_exact(o.count("a"), o.count("b")) < 0.05)
    assert stats.mcnemar_power(n, pd, q) == pytest.approx(want, rel=1e-9)
    # the normal approximation (Connor 1987), by hand at the notes' numbers
    delta = 0.347 * (2 * 0.587 - 1)
    z = (abs(delta) * math.sqrt(300) - 1.959963984540054 * math.sqrt(0.347)) / math.sqrt(0.347 - delta**2)
    assert stats.mcnemar_power(300, 0.347, 0.587, exact=False) == pytest.approx(stats.normal_cdf(z), rel=1e-9)


# -------------------------------------------------------------------------------------------- the rule
def test_the_verdict_rule() -> None:
    v = report.verdict
    assert v({"difference": 0.06, "p": 0.01, "ci95": [0.01, 0.1]}) == "holds"
    assert v({"difference": 0.06, "p": 0.01, "ci95": [-0.01, 0.1]}) == "same direction, not significant"
    assert v({"difference": 0.06, "p": 0.2, "ci95": [0.01, 0.1]}) == "same direction, not significant"
    assert v({"difference": 0.0, "p": 1.0, "ci95": [-0.1, 0.1]}) == "not shown"
    assert v({"difference": -0.06, "p": 0.01, "ci95": [-0.1, 0.02]}) == "not shown"
    assert v({"difference": -0.06, "p": 0.01, "ci95": [-0.1, -0.02]}) == "reversed (significant)"
    # the equivalence rule at ±5 points: TOST p < 0.05 and the crossed 90 % CI inside the margin
    eq = {"difference": -0.01, "only_a": 5, "only_b": 8, "n": 300, "ci90": [-0.03, 0.01]}
    assert report.equivalence(eq, 0.05)["verdict"] == "holds"
    assert report.equivalence({**eq, "ci90": [-0.06, 0.01]}, 0.05)["verdict"] == "same direction, not significant"
    few = {"difference": 0.0, "only_a": 3, "only_b": 3, "n": 20, "ci90": [-0.04, 0.04]}
    assert report.equivalence(few, 0.05)["verdict"] == "same direction, not significant"  # TOST p ≈ 0.35
    assert report.equivalence({**eq, "difference": -0.06, "only_b": 23}, 0.05)["verdict"] == "not shown"
    assert report.combine(["holds", "same direction, not significant"]) == "partly"
    assert report.combine(["holds", "holds"]) == "holds" and report.combine(["holds"], complete=False) == "partly"


def test_the_rule_is_stated_once_with_the_margin() -> None:
    text = "\n".join(report.rule_markdown(0.05))
    assert "margin ±5 points" in text and "crossed-bootstrap 95 % CI" in text and "needs ≥ 2 seeds" in text


# ------------------------------------------------------------------------------------------- bad inputs
TASK = "goal/open_drawer"


def _result(variant: str, outcomes: list[bool], modality: str = "rgb", seed: int = 0) -> EvalResults:
    from di2_trl import envs

    seeds = list(envs.get_task(TASK).eval_seeds)
    eps = [Episode(TASK, i, seeds[i], s, 10, float(s), failure="" if s else "timeout")
           for i, s in enumerate(outcomes)]
    return EvalResults(variant, modality, f"ck/{variant}/{seed}", episodes=eps,
                       meta={"trials": len(outcomes), "seed": seed}, source=f"seed{seed}/eval/{modality}/{variant}")


def test_methods_at_other_trial_counts_are_refused_naming_both() -> None:
    tables = [{"rgb": {"di2": _result("di2", [True] * 4), "rgb": _result("rgb", [False] * 3)}, "rgbd": {}}]
    with pytest.raises(ValueError, match=r"rgb:di2 \(seed0/eval/rgb/di2: 4 trials.*rgb:rgb \(seed0/eval/rgb/rgb: 3"):
        pooled_compare(tables, "rgb:di2", "rgb:rgb")
    with pytest.raises(ValueError, match="different trials"):
        report.compare(_result("di2", [True] * 4), _result("rgb", [False] * 3))
    # seeds evaluated on other trials: refused too, naming both runs
    tables = [{"rgb": {"di2": _result("di2", [True] * 4), "rgb": _result("rgb", [False] * 4)}, "rgbd": {}},
              {"rgb": {"di2": _result("di2", [True] * 3, seed=1), "rgb": _result("rgb", [False] * 3, seed=1)},
               "rgbd": {}}]
    with pytest.raises(ValueError, match=r"seed0/eval/rgb/di2 \(4 trials.*seed1/eval/rgb/di2 \(3 trials"):
        pooled_compare(tables, "rgb:di2", "rgb:rgb")
    with pytest.raises(ValueError, match="seed #1 holds 3 trials"):
        stats.pooled_paired([(_trials({"t": [True] * 4}), _trials({"t": [False] * 4})),
                             (_trials({"t": [True] * 3}), _trials({"t": [False] * 3}))])


def test_the_confirmatory_states_are_compared_apart() -> None:
    outcomes_a = [True] * 4 + [False] * 4  # states 0-3 won by A, 4-7 tied
    tables = [{"rgb": {"di2": _result("di2", outcomes_a), "rgb": _result("rgb", [False] * 8)}, "rgbd": {}}]
    every = pooled_compare(tables, "rgb:di2", "rgb:rgb")
    assert every is not None and every["n"] == 8 and every["difference"] == 0.5
    later = pooled_compare(tables, "rgb:di2", "rgb:rgb", states=[4, 5, 6, 7])
    assert later is not None and later["n"] == 4 and later["difference"] == 0.0
    assert pooled_compare(tables, "rgb:di2", "rgb:rgb", states=[20, 21]) is None  # not evaluated


def test_report_keys_of_the_config() -> None:
    from di2_trl.study.config import ReproduceConfig, confirmatory_states

    assert confirmatory_states(ReproduceConfig()) == list(range(20, 50))
    assert confirmatory_states(ReproduceConfig(confirmatory_states="")) == []
    with pytest.raises(ValueError, match="confirmatory_states"):
        ReproduceConfig(confirmatory_states="20..49")
    with pytest.raises(ValueError, match="0-49"):
        ReproduceConfig(confirmatory_states="40-60")
    with pytest.raises(ValueError, match="equivalence_margin"):
        ReproduceConfig(equivalence_margin=5.0)


def test_reports_rebuild_from_stored_files(tmp_path: Path) -> None:
    from di2_trl.config import save_yaml
    from di2_trl.study.config import ReproduceConfig
    from di2_trl.study.headline import read_headline
    from di2_trl.study.republish import main, republish

    root = tmp_path / "docs" / "results"
    top = ReproduceConfig(tasks=[TASK], trials=8, seeds=2)
    root.mkdir(parents=True)
    save_yaml(top, root / "reproduce.yaml")
    (root / "timing.json").write_text(json.dumps({"phases": {}, "runs": 1, "total_s": 0.0}))
    wins = {0: [True] * 6 + [False] * 2, 1: [True] * 5 + [False] * 3}
    for s in (0, 1):
        d = root / f"seed{s}"
        d.mkdir()
        save_yaml(top.replace(seed=s, seeds=1), d / "reproduce.yaml")
        _result("di2", wins[s], seed=s).save(d / "eval" / "rgb" / "di2")
        _result("rgb", [False] * 8, seed=s).save(d / "eval" / "rgb" / "rgb")
        (d / "timing.json").write_text(json.dumps({"phases": {"train": 60.0}, "runs": 1, "total_s": 60.0}))
        (d / "machine.json").write_text(json.dumps({"cpus": 2, "platform": "test", "python": "3.11",
                                                    "date": "2026-12-18"}))
    (tmp_path / "header.md").write_text("> rebuilt")
    (root / "init_policy.json").write_text(json.dumps({"init_from": "shipped", "weights_sha256": "ab" * 32}))
    assert main([str(root), str(tmp_path / "docs" / "RESULTS.md"), str(tmp_path / "header.md"),
                 "--headline", str(tmp_path / "headline.json")]) == 0
    text = (tmp_path / "docs" / "RESULTS.md").read_text()
    assert text.startswith("# Results") and "> rebuilt" in text and "**Verdict rule**" in text
    cl = json.loads((root / "claims.json").read_text())
    head = cl["di2_beats_rgb_rf"]
    assert (head["only_a"], head["only_b"], head["n"]) == (11, 0, 16) and head["seeds"] == 2
    assert head["p"] == stats.mcnemar_exact(11, 0) and head["seed_test"]["df"] == 1
    assert "](results/seed1/RESULTS.md)" in text
    headline = read_headline(tmp_path / "headline.json")  # what the quickstart cites
    assert (headline["a"], headline["b"], headline["n"], headline["seeds"]) == (head["a"], 0.0, 16, 2)
    assert headline["protocol"].startswith("1 tasks × 8 initial states × 2 seeds, 20 demonstrations per task")
    assert headline["policy_sha256"] == "ab" * 32  # the study's init_policy.json: the quickstart compares its own
    assert "needs ≥ 2 seeds" in (root / "seed0" / "RESULTS.md").read_text()
    # a seed's method evaluated at another trial count: the rebuild refuses, naming both files
    _result("rgb", [False] * 6, seed=1).save(root / "seed1" / "eval" / "rgb" / "rgb")
    with pytest.raises(ValueError, match="different trials"):
        republish(root, tmp_path / "docs" / "RESULTS.md")


def test_a_study_reported_with_another_margin_is_the_same_study(tmp_path: Path) -> None:
    from di2_trl.config import load_yaml
    from di2_trl.study.config import ReproduceConfig, check_study_dir

    check_study_dir(ReproduceConfig(out_dir=str(tmp_path)))
    check_study_dir(ReproduceConfig(out_dir=str(tmp_path), equivalence_margin=0.03, confirmatory_states="30-49"))
    got = load_yaml(ReproduceConfig, tmp_path / "reproduce.yaml")
    assert (got.equivalence_margin, got.confirmatory_states) == (0.03, "30-49")  # the yaml states what reported
    with pytest.raises(ValueError, match="another config"):
        check_study_dir(ReproduceConfig(out_dir=str(tmp_path), trials=3))


def test_degenerate_comparisons_stay_json(tmp_path: Path) -> None:
    # every trial a tie at every seed, or the same difference at every seed: no inf or NaN in claims.json
    ties = stats.pooled_paired([(_trials({"t": [False] * 4}), _trials({"t": [False] * 4}))] * 2, n_boot=50)
    assert ties["pairs_for_80"] is None and ties["power"] == 0.0
    same = stats.pooled_paired([(_trials({"t": [True] * 4}), _trials({"t": [False] * 4}))] * 2, n_boot=50)
    assert same["seed_test"]["t"] is None and same["seed_test"]["p"] == 0.0
    json.dumps([ties, same], allow_nan=False)
    assert "every seed gives the same difference" in report._effect(same)
