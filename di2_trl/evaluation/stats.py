"""Success-rate statistics: Wilson score intervals, the exact McNemar test for paired trials, and the
pooled analysis over fine-tuning seeds (the exact test on every pair of every seed, with a bootstrap
interval over both seeds and initial states)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import torch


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


def pooled_paired(per_seed: Sequence[tuple[Mapping[tuple, bool], Mapping[tuple, bool]]], *, n_boot: int = 4000,
                  seed: int = 0) -> dict[str, float | int | list[float]]:
    """A against B pooled over fine-tuning seeds: ``per_seed`` holds, per seed, both methods' outcomes keyed
    by trial (``(task, init_index)``: the same initial states at every seed).

    - ``difference``: A's success rate minus B's over every shared trial of every seed;
    - ``p``: the exact McNemar test on the discordant pairs of all seeds (for matched pairs, the test
      stratified by seed and task reduces to this one);
    - ``ci95``: a two-level percentile bootstrap — seeds drawn with replacement, then within each drawn
      seed its trials drawn with replacement within each task — so the interval carries both the
      seed-to-seed and the initial-state variation (with one seed, the initial states' only)."""
    if not per_seed:
        raise ValueError("pooled_paired: no seed to pool")
    diffs: list[torch.Tensor] = []  # per seed: [n trials] of (a - b) in {-1, 0, 1}
    tasks: list[torch.Tensor] = []
    total = PairedComparison(0, 0, 0, 0)
    for a, b in per_seed:
        shared = sorted(set(a) & set(b))
        pc = paired(a, b)
        total = PairedComparison(total.both + pc.both, total.only_a + pc.only_a, total.only_b + pc.only_b,
                                 total.neither + pc.neither)
        diffs.append(torch.tensor([float(bool(a[k])) - float(bool(b[k])) for k in shared]))
        names = sorted({k[0] for k in shared})
        tasks.append(torch.tensor([names.index(k[0]) for k in shared], dtype=torch.long))
    if total.n == 0:
        raise ValueError("pooled_paired: the two methods share no trial")
    gen = torch.Generator().manual_seed(seed)
    s = len(per_seed)
    # sums[j, slot, i]: seed j's resampled sum of (a - b) for the slot-th seed drawn in bootstrap i (each draw of
    # a seed is resampled afresh); counts are fixed, as resampling within tasks keeps every task's size
    sums = torch.zeros(s, s, n_boot)
    for j, (d, t) in enumerate(zip(diffs, tasks, strict=True)):
        for task in t.unique().tolist():
            values = d[t == task]
            pick = torch.randint(len(values), (s, n_boot, len(values)), generator=gen)
            sums[j] += values[pick].sum(-1)
    sizes = torch.tensor([float(len(d)) for d in diffs])
    chosen = torch.randint(s, (n_boot, s), generator=gen) if s > 1 else torch.zeros(n_boot, 1, dtype=torch.long)
    slots = torch.arange(s).expand(n_boot, s)
    num = sums[chosen, slots, torch.arange(n_boot).unsqueeze(1)].sum(1)
    boots = num / sizes[chosen].sum(1)
    lo, hi = torch.quantile(boots, torch.tensor([0.025, 0.975])).tolist()
    return {"difference": total.difference, "p": total.p_value, "ci95": [lo, hi], "n": total.n,
            "only_a": total.only_a, "only_b": total.only_b, "seeds": s}
