import math

import pytest

from di2_trl.evaluation.stats import mcnemar_exact, paired, rate_of, wilson_interval


def test_wilson_known_values():
    # reference values from the closed form (e.g. statsmodels proportion_confint(method="wilson"))
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and hi == pytest.approx(0.1611, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_wilson_rejects_bad_counts():
    with pytest.raises(ValueError, match="11 successes out of 10"):
        wilson_interval(11, 10)


def test_mcnemar_exact_matches_binomial():
    # 1 vs 9 discordant pairs: p = 2 * (C(10,0)+C(10,1)) / 2^10
    assert mcnemar_exact(1, 9) == pytest.approx(2 * 11 / 1024)
    assert mcnemar_exact(5, 5) == 1.0
    assert mcnemar_exact(0, 0) == 1.0


def test_paired_counts_only_shared_trials():
    a = {("t", 0): True, ("t", 1): True, ("t", 2): False, ("t", 3): True}
    b = {("t", 0): True, ("t", 1): False, ("t", 2): False, ("u", 0): True}
    cmp = paired(a, b)
    assert (cmp.both, cmp.only_a, cmp.only_b, cmp.neither) == (1, 1, 0, 1)
    assert cmp.difference == pytest.approx(1 / 3)
    assert math.isclose(rate_of([True, False, True, True]).rate, 0.75)


def _trials(task_values: dict[str, list[bool]]) -> dict[tuple, bool]:
    return {(task, i): v for task, values in task_values.items() for i, v in enumerate(values)}


def test_pooled_paired_pools_every_seed_in_the_exact_test():
    from di2_trl.evaluation.stats import mcnemar_exact, pooled_paired

    a, b = _trials({"t": [True] * 4}), _trials({"t": [False] * 4})
    r = pooled_paired([(a, b), (a, b)], n_boot=200)
    assert r["difference"] == 1.0 and r["n"] == 8 and r["seeds"] == 2
    assert r["p"] == mcnemar_exact(8, 0) == 2 * 0.5**8
    assert r["ci95"] == [1.0, 1.0]


def test_pooled_paired_bootstrap_resamples_seeds():
    from di2_trl.evaluation.stats import pooled_paired

    wins, ties = _trials({"t": [True] * 4}), _trials({"t": [False] * 4})
    # seed 0: A wins every trial; seed 1: a tie everywhere -> pooled +0.5; drawing seeds with replacement gives
    # 1 (both draws seed 0, p = 1/4), 0 (both seed 1, p = 1/4) or 0.5: the 2.5 / 97.5 % quantiles are 0 and 1
    r = pooled_paired([(wins, ties), (ties, ties)], n_boot=2000, seed=1)
    assert r["difference"] == 0.5
    assert r["ci95"] == [0.0, 1.0]


def test_pooled_paired_bootstrap_resamples_within_tasks():
    from di2_trl.evaluation.stats import pooled_paired

    # task x: A wins both trials, task y: ties -> every within-task resample gives +0.5 again
    a = _trials({"x": [True, True], "y": [False, False]})
    b = _trials({"x": [False, False], "y": [False, False]})
    assert pooled_paired([(a, b)], n_boot=500)["ci95"] == [0.5, 0.5]
    # one task with mixed outcomes: the interval widens around the difference
    a2, b2 = _trials({"x": [True, False, True, False]}), _trials({"x": [False] * 4})
    lo, hi = pooled_paired([(a2, b2)], n_boot=2000)["ci95"]
    assert lo < 0.5 < hi and lo >= 0.0 and hi <= 1.0
    with pytest.raises(ValueError, match="no trial"):
        pooled_paired([({}, {})])
