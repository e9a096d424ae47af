"""Success-rate statistics: Wilson score intervals and the exact McNemar test for paired trials."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass


@dataclass(frozen=True)
class Rate:
    successes: int
    trials: int

    @property
    def rate(self) -> float:
        return self.successes / self.trials if self.trials else float("nan")

    @property
    def ci95(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.trials)

    def to_dict(self) -> dict[str, float | int | list[float] | None]:
        lo, hi = self.ci95
        # no trials: the rate is undefined (null in JSON, which has no NaN)
        rate = self.rate if self.trials else None
        return {"successes": self.successes, "trials": self.trials, "rate": rate, "ci95": [lo, hi]}


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval; well-behaved at 0 and n, unlike the normal approximation."""
    if trials < 0 or successes < 0 or successes > trials:
        raise ValueError(f"invalid counts: {successes} successes out of {trials} trials")
    if trials == 0:
        return (0.0, 1.0)
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value from the discordant pair counts.

    Under H0 each discordant pair favours A or B with probability 1/2, so the count favouring A
    is Binomial(only_a + only_b, 1/2).
    """
    if only_a < 0 or only_b < 0:
        raise ValueError(f"discordant counts must be non-negative, got {only_a}, {only_b}")
    n = only_a + only_b
    if n == 0:
        return 1.0
    k = min(only_a, only_b)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


@dataclass(frozen=True)
class PairedComparison:
    both: int
    only_a: int
    only_b: int
    neither: int

    @property
    def n(self) -> int:
        return self.both + self.only_a + self.only_b + self.neither

    @property
    def difference(self) -> float:
        """Success rate of A minus that of B, over the shared trials."""
        return (self.only_a - self.only_b) / self.n if self.n else float("nan")

    @property
    def p_value(self) -> float:
        return mcnemar_exact(self.only_a, self.only_b)


def paired(a: Mapping[tuple, bool], b: Mapping[tuple, bool]) -> PairedComparison:
    """Compare two methods on the trials (e.g. ``(task, init_index)``) that both evaluated."""
    shared = sorted(set(a) & set(b))
    counts = {"both": 0, "only_a": 0, "only_b": 0, "neither": 0}
    for key in shared:
        sa, sb = bool(a[key]), bool(b[key])
        counts["both" if sa and sb else "only_a" if sa else "only_b" if sb else "neither"] += 1
    return PairedComparison(**counts)


def rate_of(successes: Iterable[bool]) -> Rate:
    flags = [bool(s) for s in successes]
    return Rate(sum(flags), len(flags))
