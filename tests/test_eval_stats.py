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
