"""Success-rate statistics: Wilson score intervals, the exact McNemar test for paired trials, and the
pooled analysis over fine-tuning seeds under the study's crossed design (the same initial states at every
seed): the exact test on every pair of every seed, a crossed bootstrap over seeds and initial states, a
seed-level t-test, an equivalence test (TOST) and the McNemar test's power. scipy is not needed at run time
(the t distribution is computed here; tests/test_study_stats.py checks every formula against scipy)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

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
                  seed: int = 0, margin: float | None = None, alpha: float = 0.05) -> dict[str, Any]:
    """A against B pooled over fine-tuning seeds, under the study's crossed design: ``per_seed`` holds, per
    seed, both methods' outcomes keyed by trial (``(task, init_index)``), the same trials for A and B and at
    every seed (else ValueError: never an intersection silently).

    - ``difference``: A's success rate minus B's over every paired trial of every seed;
    - ``p``: the exact McNemar test on the discordant pairs of all seeds (trial level: the pairs as
      independent; for matched pairs the test stratified by seed and task reduces to this one);
    - ``ci95`` / ``ci90``: percentile intervals of :func:`crossed_bootstrap` (seeds and initial states resampled
      independently, one draw of states shared by every seed; states within each task);
    - ``per_seed`` and ``seed_test``: each seed's difference and :func:`seed_ttest` over them;
    - ``power``: :func:`mcnemar_power` at this n, discordance and split (the power to detect the measured
      effect), ``pairs_for_80``: the pairs that would give 80 % (normal approximation; None on a tie);
    - ``tost`` (with ``margin``): :func:`tost_paired` and its power at the measured difference."""
    diffs = []
    for j, (a, b) in enumerate(per_seed):
        if set(a) != set(b):
            raise ValueError(f"pooled_paired: at seed #{j} A holds {len(a)} trials and B {len(b)} (not the same "
                             "initial states); pool only methods evaluated on the same trials")
        diffs.append({k: float(bool(a[k])) - float(bool(b[k])) for k in a})
    keys, d = _crossed_matrix(diffs, "pooled_paired")
    only_a, only_b, n = int((d > 0).sum().item()), int((d < 0).sum().item()), d.numel()
    boots = crossed_bootstrap(d, [k[0] for k in keys], n_boot=n_boot, seed=seed)
    per = d.mean(1).tolist()
    discordant = only_a + only_b
    out: dict[str, Any] = {
        "difference": (only_a - only_b) / n, "p": mcnemar_exact(only_a, only_b), "ci95": _quantiles(boots, 0.95),
        "ci90": _quantiles(boots, 1.0 - 2.0 * alpha), "n": n, "only_a": only_a, "only_b": only_b,
        "seeds": len(per_seed), "per_seed": per, "seed_test": seed_ttest(per),
        "power": mcnemar_power(n, discordant / n, only_a / discordant, alpha) if discordant else 0.0,
        # None: A and B tie, no number of pairs gives power (JSON has no inf)
        "pairs_for_80": mcnemar_pairs_for_power(discordant / n, only_a / discordant, 0.8, alpha)
        if discordant and only_a != only_b else None,
    }
    if margin is not None:
        tost = tost_paired(only_a, only_b, n, margin)
        out["tost"] = {**tost, "power": tost_power(n, discordant / n, tost["difference"], margin, alpha)}
    return out


# ------------------------------------------------------------------------- distributions (no scipy at run time)
def normal_cdf(z: float) -> float:
    return 0.5 * math.erfc(-z / math.sqrt(2.0))


def normal_quantile(p: float) -> float:
    """The standard normal's ``p``-quantile (bisection on :func:`normal_cdf`: exact to ~1e-12, called rarely)."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"normal_quantile: p must be in (0, 1), got {p}")
    lo, hi = -40.0, 40.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if normal_cdf(mid) < p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _beta_cf(a: float, b: float, x: float) -> float:
    """The continued fraction of the regularized incomplete beta (modified Lentz; Numerical Recipes' betacf)."""
    tiny, eps = 1e-300, 1e-15
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 1000):
        for aa in (m * (b - m) * x / ((a - 1.0 + 2 * m) * (a + 2 * m)),
                   -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 1.0 + 2 * m))):
            d = 1.0 + aa * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + aa / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < eps:
            break
    return h


def betainc(a: float, b: float, x: float) -> float:
    """The regularized incomplete beta function I_x(a, b)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x))
    # the fraction converges fast on the side of the mean; the other side by symmetry (keeps small tails exact)
    if x < (a + 1.0) / (a + b + 2.0):
        return front * _beta_cf(a, b, x) / a
    return 1.0 - front * _beta_cf(b, a, 1.0 - x) / b


def t_sf(t: float, df: float) -> float:
    """P(T > t) for Student's t with ``df`` degrees of freedom."""
    if df <= 0:
        raise ValueError(f"t_sf: df must be > 0, got {df}")
    if math.isinf(t):
        return 0.0 if t > 0 else 1.0
    half = 0.5 * betainc(df / 2.0, 0.5, df / (df + t * t))  # P(|T| > |t|) / 2
    return half if t > 0 else 1.0 - half


# ------------------------------------------------------------------------------ the crossed design
def _crossed_matrix(per_seed: Sequence[Mapping[tuple, float]], what: str) -> tuple[list[tuple], torch.Tensor]:
    """The trials' keys and the values as a [seeds, trials] matrix; every seed must hold the same trials (the
    crossed design: the same initial states at every seed)."""
    if not per_seed:
        raise ValueError(f"{what}: no seed to pool")
    keys = sorted(per_seed[0])
    if not keys:
        raise ValueError(f"{what}: no trial")
    for j, values in enumerate(per_seed[1:], 1):
        if set(values) != set(keys):
            extra, missing = sorted(set(values) - set(keys)), sorted(set(keys) - set(values))
            raise ValueError(f"{what}: seed #{j} holds {len(values)} trials and seed #0 {len(keys)} (only at #{j}: "
                             f"{extra[:3]}, only at #0: {missing[:3]}); the crossed design needs the same initial "
                             "states at every seed")
    return keys, torch.tensor([[float(v[k]) for k in keys] for v in per_seed], dtype=torch.float64)


def crossed_bootstrap(values: torch.Tensor, strata: Sequence[Any], *, n_boot: int = 4000,
                      seed: int = 0) -> torch.Tensor:
    """Bootstrap replicates of the grand mean of ``values`` [seeds, states] under the crossed design.

    Each replicate draws the seeds with replacement and, independently, the initial states with replacement
    within each stratum (task: every task keeps its number of states); the one draw of states is shared by
    every drawn seed, as the study evaluates the same states at every seed. The replicate is the mean of
    ``values[s, k]`` over the drawn seeds × the drawn states (a seed or state drawn twice counts twice).
    One seed: a one-level bootstrap of the states; one state: of the seeds."""
    s, k = values.shape
    if len(strata) != k:
        raise ValueError(f"crossed_bootstrap: {len(strata)} strata for {k} states")
    seed_w, state_w = crossed_weights(s, strata, n_boot=n_boot, seed=seed, dtype=values.dtype)
    return ((seed_w @ values) * state_w).sum(1) / (s * k)


def crossed_weights(seeds: int, strata: Sequence[Any], *, n_boot: int = 4000, seed: int = 0,
                    dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """The draws of :func:`crossed_bootstrap`: ``[n_boot, seeds]`` and ``[n_boot, states]`` counts (how often each
    seed and each state is drawn; states within their stratum). One seed: weight 1 (the states' draw alone)."""
    s, k = seeds, len(strata)
    gen = torch.Generator().manual_seed(seed)
    seed_w = torch.ones(n_boot, 1, dtype=dtype) if s == 1 else torch.zeros(n_boot, s, dtype=dtype)
    if s > 1:
        seed_w.scatter_add_(1, torch.randint(s, (n_boot, s), generator=gen), torch.ones(n_boot, s, dtype=dtype))
    state_w = torch.zeros(n_boot, k, dtype=dtype)
    for stratum in sorted(set(strata), key=str):
        members = torch.tensor([i for i, x in enumerate(strata) if x == stratum])
        pick = members[torch.randint(len(members), (n_boot, len(members)), generator=gen)]
        state_w.scatter_add_(1, pick, torch.ones(pick.shape, dtype=dtype))
    return seed_w, state_w


def crossed_share(per_seed: Sequence[tuple[Mapping[tuple, bool], Mapping[tuple, bool], Mapping[tuple, bool]]], *,
                  n_boot: int = 4000, seed: int = 0) -> dict[str, Any]:
    """How much of a method's gain a control keeps: ``per_seed`` holds, per seed, the outcomes of (control, method,
    reference) keyed by trial, the same trials for all three and at every seed. ``share`` =
    (control − reference) / (method − reference), each a success rate over every trial of every seed.

    ``ci95``: the crossed bootstrap *of the ratio*: each replicate draws seeds and states once (:func:`crossed_weights`)
    and divides the two differences' means under that one draw, so the numerator's and the denominator's shared
    noise (the same reference trials) cancels as it does in the estimate. The interval is None (``undefined``: the
    fraction of replicates whose denominator is ≤ 0) unless every replicate's gain is > 0: a ratio over a gain
    whose sign the data do not fix has no bounded interval."""
    for j, (c, m, r) in enumerate(per_seed):
        if not set(c) == set(m) == set(r):
            raise ValueError(f"crossed_share: at seed #{j} the control holds {len(c)} trials, the method {len(m)} and "
                             f"the reference {len(r)} (not the same initial states); a share pairs only methods "
                             "evaluated on the same trials")
    num = [{k: float(bool(c[k])) - float(bool(r[k])) for k in c} for c, _, r in per_seed]
    den = [{k: float(bool(m[k])) - float(bool(r[k])) for k in c} for c, m, r in per_seed]
    keys, nm = _crossed_matrix(num, "crossed_share")
    _, dm = _crossed_matrix(den, "crossed_share")
    seed_w, state_w = crossed_weights(nm.shape[0], [k[0] for k in keys], n_boot=n_boot, seed=seed)
    bn, bd = ((seed_w @ nm) * state_w).sum(1), ((seed_w @ dm) * state_w).sum(1)
    kept, gain = float(nm.mean()), float(dm.mean())
    undefined = float((bd <= 0).double().mean())
    out: dict[str, Any] = {"kept": kept, "gain": gain, "share": kept / gain if gain != 0 else None,
                           "ci95": _quantiles(bn / bd, 0.95) if undefined == 0.0 else None,
                           "undefined": undefined, "n": nm.numel(), "seeds": nm.shape[0]}
    return out


def _quantiles(boots: torch.Tensor, level: float) -> list[float]:
    tail = (1.0 - level) / 2.0
    return torch.quantile(boots, torch.tensor([tail, 1.0 - tail], dtype=boots.dtype)).tolist()


def crossed_rate(per_seed: Sequence[Mapping[tuple, bool]], *, n_boot: int = 4000,
                 seed: int = 0) -> dict[str, Any]:
    """One method's success rate pooled over seeds (``per_seed``: its outcomes keyed by ``(task, init_index)``,
    the same trials at every seed) with the 95 % percentile interval of :func:`crossed_bootstrap`."""
    keys, m = _crossed_matrix(per_seed, "crossed_rate")
    boots = crossed_bootstrap(m, [k[0] for k in keys], n_boot=n_boot, seed=seed)
    successes = int(m.sum().item())
    return {"successes": successes, "trials": m.numel(), "rate": successes / m.numel(),
            "ci95": _quantiles(boots, 0.95)}


# ------------------------------------------------------------------------------------------- the tests
def seed_ttest(per_seed_differences: Sequence[float]) -> dict[str, Any]:
    """The seed-level test: a two-sided one-sample t-test of the per-seed differences (A's rate minus B's at
    each seed, over its paired trials) against 0, i.e. the paired t-test of the per-seed rates.

    Why a t-test: with 3-5 seeds an exact sign or sign-flip permutation test cannot go below 2 / 2^S (0.25 at
    3 seeds, 0.0625 at 5), so it could never reject at 0.05; each seed's difference is a mean over its many
    trials, near normal. Fewer than 2 seeds: ``p`` None and ``note`` "needs ≥ 2 seeds"."""
    d = [float(x) for x in per_seed_differences]
    s = len(d)
    if s < 2:
        return {"test": "paired t over seeds", "seeds": s, "mean": d[0] if d else None, "t": None, "df": None,
                "p": None, "note": "needs ≥ 2 seeds"}
    mean = sum(d) / s
    sd = math.sqrt(sum((x - mean) ** 2 for x in d) / (s - 1))
    if sd == 0.0:  # every seed the same difference: t is infinite (or 0/0), which JSON cannot hold
        return {"test": "paired t over seeds", "seeds": s, "mean": mean, "t": None, "df": s - 1,
                "p": 1.0 if mean == 0 else 0.0, "note": "every seed gives the same difference"}
    t = mean / (sd / math.sqrt(s))
    return {"test": "paired t over seeds", "seeds": s, "mean": mean, "t": t, "df": s - 1,
            "p": min(1.0, 2.0 * t_sf(abs(t), s - 1))}


def tost_paired(only_a: int, only_b: int, n: int, margin: float) -> dict[str, Any]:
    """Equivalence of A and B within ``margin`` (a rate difference, e.g. 0.05) by two one-sided tests on the
    n paired trials' differences (+1 A only, -1 B only, 0 concordant): one-sample t-tests of H0 Δ ≤ -margin
    and of H0 Δ ≥ +margin; ``p`` is the larger of the two (equivalence at level α when p < α, i.e. the
    (1 - 2α) interval inside ±margin)."""
    if margin <= 0:
        raise ValueError(f"tost_paired: the margin must be > 0, got {margin}")
    if n < 2 or only_a < 0 or only_b < 0 or only_a + only_b > n:
        raise ValueError(f"tost_paired: invalid counts (only A {only_a}, only B {only_b}, n {n})")
    mean = (only_a - only_b) / n
    var = ((only_a + only_b) - n * mean * mean) / (n - 1)
    se = math.sqrt(max(var, 0.0) / n)
    if se == 0.0:
        p_lower = 0.0 if mean > -margin else 1.0
        p_upper = 0.0 if mean < margin else 1.0
    else:
        p_lower = t_sf((mean + margin) / se, n - 1)  # H0: Δ <= -margin
        p_upper = t_sf((margin - mean) / se, n - 1)  # H0: Δ >= +margin
    return {"margin": margin, "difference": mean, "p_lower": p_lower, "p_upper": p_upper,
            "p": max(p_lower, p_upper)}


# ------------------------------------------------------------------------------------------------ power
def _log_binom_pmf(k: int, n: int, p: float) -> float:
    if p <= 0.0:
        return 0.0 if k == 0 else -math.inf
    if p >= 1.0:
        return 0.0 if k == n else -math.inf
    return (math.lgamma(n + 1) - math.lgamma(k + 1) - math.lgamma(n - k + 1) + k * math.log(p)
            + (n - k) * math.log1p(-p))


def _mcnemar_critical(d: int, alpha: float) -> int:
    """The largest k with ``mcnemar_exact(k, d - k) < alpha`` (-1: none): a split of d discordant pairs with
    min(k, d - k) ≤ it is significant."""
    tail, best = 0.0, -1
    for k in range(d // 2 + 1):
        tail += math.exp(_log_binom_pmf(k, d, 0.5))
        if 2.0 * tail >= alpha:
            break
        best = k
    return best


def mcnemar_power(n: int, discordance: float, favour: float, alpha: float = 0.05, *, exact: bool = True) -> float:
    """Power of the two-sided exact McNemar test at level ``alpha`` over ``n`` pairs, when a pair is discordant
    with probability ``discordance`` and a discordant pair favours A with probability ``favour``.

    exact: the sum over the number of discordant pairs D ~ Binomial(n, discordance) of P(the split of D is
    significant), the split Binomial(D, favour). Otherwise the normal approximation (Connor 1987):
    Φ((|δ|√n − z_{1-α/2}√π_d) / √(π_d − δ²)), δ = π_d (2 favour − 1)."""
    if n < 1 or not 0.0 <= discordance <= 1.0 or not 0.0 <= favour <= 1.0:
        raise ValueError(f"mcnemar_power: invalid n {n}, discordance {discordance}, favour {favour}")
    if not exact:
        delta = discordance * (2.0 * favour - 1.0)
        spread = discordance - delta * delta
        if spread <= 0.0:
            return 1.0 if delta != 0 else 0.0
        z = normal_quantile(1.0 - alpha / 2.0)
        return normal_cdf((abs(delta) * math.sqrt(n) - z * math.sqrt(discordance)) / math.sqrt(spread))
    mean, sd = n * discordance, math.sqrt(n * discordance * (1.0 - discordance))
    lo, hi = max(0, int(mean - 12 * sd) - 1), min(n, int(mean + 12 * sd) + 1)  # the rest weighs < 1e-30
    power = 0.0
    for d in range(lo, hi + 1):
        weight = math.exp(_log_binom_pmf(d, n, discordance))
        c = _mcnemar_critical(d, alpha)
        if weight == 0.0 or c < 0:
            continue
        split = sum(math.exp(_log_binom_pmf(k, d, favour)) + math.exp(_log_binom_pmf(d - k, d, favour))
                    for k in range(c + 1))
        power += weight * split
    return min(1.0, power)


def mcnemar_pairs_for_power(discordance: float, favour: float, power: float = 0.8, alpha: float = 0.05) -> float:
    """Pairs for ``power`` by the normal approximation of :func:`mcnemar_power` (inf when A and B tie)."""
    delta = discordance * (2.0 * favour - 1.0)
    if delta == 0.0:
        return math.inf
    za, zb = normal_quantile(1.0 - alpha / 2.0), normal_quantile(power)
    return (za * math.sqrt(discordance) + zb * math.sqrt(max(discordance - delta * delta, 0.0))) ** 2 / delta**2


def tost_power(n: int, discordance: float, difference: float, margin: float, alpha: float = 0.05) -> float:
    """Power of :func:`tost_paired` (normal approximation) when the true difference is ``difference`` and a
    pair is discordant with probability ``discordance``: P(both one-sided tests reject)."""
    var = discordance - difference * difference
    if var <= 0.0:
        return 1.0 if abs(difference) < margin else 0.0
    se = math.sqrt(var / n)
    z = normal_quantile(1.0 - alpha)
    return max(0.0, normal_cdf((margin - difference) / se - z) + normal_cdf((margin + difference) / se - z) - 1.0)
