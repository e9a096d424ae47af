"""Two recipes compared over their training seeds (``di2 compare``): each recipe is a list of evaluations, one per
training seed, of the same trials; seed ``i`` of A is paired with seed ``i`` of B (the same ``train.seed`` gives
both runs the same initialisation and data order where their models match).

A single training run of each recipe is a comparison of two draws: the trial-level McNemar test treats the two
policies as fixed, so it says whether *these two checkpoints* differ, not whether the recipes do. Two seeds of one
pre-training recipe on the same 240 trials differed by 10.4 points (p = 0.0035, model card "Session 18"). This is
why the comparison reports, beside the trial-level test, the crossed bootstrap (training seeds and initial states
resampled independently), the seed-level t-test and each recipe's own spread between its seeds, and decides with
the study's one verdict rule (:func:`di2_trl.study.rule.verdict`)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from di2_trl.evaluation.results import EvalResults
from di2_trl.evaluation.stats import crossed_rate, paired, pooled_paired, wilson_interval
from di2_trl.study.rule import verdict

FORMAT = "di2-compare/1"
TITLE = "<!-- di2 compare -->"  # the page's first line: how `di2 compare --overwrite` knows a page of its own


def _check(a: Sequence[EvalResults], b: Sequence[EvalResults]) -> None:
    if not a or not b:
        raise ValueError("compare: each recipe needs at least one evaluation (--a RUN ... --b RUN ...)")
    if len(a) != len(b):
        raise ValueError(f"compare: --a has {len(a)} evaluations and --b {len(b)}; seeds are paired by position "
                         "(the i-th of --a with the i-th of --b), so give both recipes the same training seeds")
    where = [str(Path(r.source).resolve()) if r.source else r.checkpoint for r in [*a, *b]]
    twice = sorted({w for w in where if where.count(w) > 1})
    if twice:
        raise ValueError(f"compare: {', '.join(twice)} given more than once; each training seed of each recipe is "
                         "its own evaluation (one run counted twice would look like two seeds that agree)")
    first = a[0]
    want = set(first.trials())
    for r in [*a, *b]:
        got = set(r.trials())
        if got != want:
            missing, extra = len(want - got), len(got - want)
            raise ValueError(f"compare: {r.name} ran {len(got)} trials and {first.name} {len(want)} ({missing} of "
                             f"the latter's missing, {extra} others); every evaluation must run the same trials "
                             "(the same suite, tasks and --trials)")


def _spread(runs: Sequence[EvalResults]) -> dict[str, Any]:
    """A recipe's spread between its own seeds: each seed's rate, the range, and the widest pair tested as if the
    two runs were two methods (exact McNemar): what one seed's draw alone can move."""
    rates = [r.overall().rate for r in runs]
    out: dict[str, Any] = {"per_seed": rates, "range": max(rates) - min(rates)}
    if len(runs) >= 2:
        hi, lo = max(range(len(runs)), key=rates.__getitem__), min(range(len(runs)), key=rates.__getitem__)
        if hi == lo:  # every seed at the same rate
            hi, lo = 0, 1
        p = paired(runs[hi].trials(), runs[lo].trials())
        out["widest_pair"] = {"seeds": [hi, lo], "difference": p.difference, "only_a": p.only_a,
                              "only_b": p.only_b, "p": p.p_value}
    return out


def compare_runs(a: Sequence[EvalResults], b: Sequence[EvalResults], *, name_a: str = "A", name_b: str = "B",
                 margin: float | None = None, n_boot: int = 4000, seed: int = 0) -> dict[str, Any]:
    """Recipe A against recipe B (``a[i]`` and ``b[i]``: one training seed of each, the same trials everywhere,
    else ValueError naming the run): pooled rates with crossed-bootstrap intervals, the pooled difference
    (:func:`pooled_paired`: trial-level McNemar, crossed CI, seed-level t-test, power), the verdict of
    "A beats B" under the study's rule, and each recipe's spread between its seeds."""
    _check(a, b)
    diff = pooled_paired([(x.trials(), y.trials()) for x, y in zip(a, b, strict=True)], n_boot=n_boot, seed=seed,
                         margin=margin)
    arms = {}
    for name, runs in ((name_a, a), (name_b, b)):
        pooled = crossed_rate([r.trials() for r in runs], n_boot=n_boot, seed=seed)
        seeds = []
        for r in runs:
            o = r.overall()
            seeds.append({"run": r.name, "successes": o.successes, "trials": o.trials,
                          "wilson95": list(wilson_interval(o.successes, o.trials))})
        arms[name] = {"pooled": pooled, "seeds": seeds, "spread": _spread(runs)}
    return {"format": FORMAT, "a": name_a, "b": name_b, "seeds": len(a), "trials_per_seed": len(a[0].trials()),
            "arms": arms, "difference": diff, "verdict": verdict({"difference": diff["difference"], "p": diff["p"],
                                                                     "ci95": diff["ci95"]})}


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def compare_markdown(c: dict[str, Any]) -> str:
    """The comparison as a page: one row per recipe and seed, the pooled difference and its verdict."""
    d, a, b = c["difference"], c["a"], c["b"]
    lines = [TITLE, f"# {a} against {b}", "",
             f"{c['seeds']} training seed(s) per recipe, paired by position; {c['trials_per_seed']} trials per seed, "
             "the same for every run.", "",
             "| recipe | seed | run | success | Wilson 95 % |", "|---|---|---|---|---|"]
    for name in (a, b):
        for i, s in enumerate(c["arms"][name]["seeds"]):
            lo, hi = s["wilson95"]
            lines.append(f"| {name} | {i} | `{s['run']}` | {s['successes']}/{s['trials']} "
                         f"({_pct(s['successes'] / s['trials'])} %) | [{_pct(lo)}, {_pct(hi)}] % |")
    lines += ["", "| recipe | pooled success | crossed 95 % CI | spread between its seeds |", "|---|---|---|---|"]
    for name in (a, b):
        arm = c["arms"][name]
        p, sp = arm["pooled"], arm["spread"]
        wide = sp.get("widest_pair")
        spread = (f"{_pct(sp['range'])} pts (seed {wide['seeds'][0]} vs {wide['seeds'][1]}: {wide['only_a']} vs "
                  f"{wide['only_b']} trials, exact McNemar p = {wide['p']:.2g})" if wide else "one seed: not measured")
        lines.append(f"| {name} | {p['successes']}/{p['trials']} ({_pct(p['rate'])} %) | "
                     f"[{_pct(p['ci95'][0])}, {_pct(p['ci95'][1])}] % | {spread} |")
    st = d["seed_test"]
    seed_line = (f"seed-level paired t over {st['seeds']} seeds: p = {st['p']:.2g}" if st["p"] is not None
                 else f"seed-level test: {st['note']}")
    lines += ["", f"**{a} − {b}: {100 * d['difference']:+.1f} pts** (crossed 95 % CI [{_pct(d['ci95'][0])}, "
              f"{_pct(d['ci95'][1])}]; {d['only_a']} vs {d['only_b']} discordant trials, trial-level exact McNemar "
              f"p = {d['p']:.2g}; {seed_line}; power {100 * d['power']:.0f} %). Verdict of \"{a} beats {b}\": "
              f"**{c['verdict']}**.", "",
              "The verdict rule (the study's): holds = the difference > 0, trial-level p < 0.05 and the crossed CI's "
              "lower end > 0; same direction, not significant = the difference > 0 otherwise; reversed = < 0 with "
              "p < 0.05 and the CI's upper end < 0; not shown = the rest. With one seed per recipe the crossed CI "
              "resamples initial states only, so it cannot see the spread between training seeds."]
    return "\n".join(lines) + "\n"
