"""The depth controls' rows (issue 31): how much of DI²'s gain over RGB-RF each control keeps, with its crossed
interval, and the two claims that bound it under the verdict rule (:func:`di2_trl.study.report.verdict`).

share = (control − RGB-RF) / (DI² − RGB-RF), success rates over every paired trial of every seed; RGB-only rows
compare with DI² on RGB only, RGB-D rows (the controls given real depth) with Ours*; RGB-RF is evaluated on RGB
only, so it is the reference of both. The interval is the crossed bootstrap of the ratio
(:func:`~di2_trl.evaluation.stats.crossed_share`): one draw of seeds and states per replicate for both differences.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from di2_trl.evaluation.results import EvalResults
from di2_trl.evaluation.stats import crossed_share, pooled_paired, rate_of
from di2_trl.policies import DEPTH_CONTROLS, VARIANTS
from di2_trl.study.rule import ALPHA, NOT_MEASURED, _lookup, _only, label, same_trials, verdict

REFERENCE = "rgb:rgb"
# (modality, the method whose gain is shared out) of each input a control's rows are evaluated with
INPUTS: tuple[tuple[str, str], ...] = (("rgb", "rgb:di2"), ("rgbd", "rgbd:ours*"))


def control_inputs(variant: str) -> list[tuple[str, str]]:
    """The inputs of ``variant``'s rows: RGB only, and RGB-D where it has an RGB-D deployment chain."""
    return [(m, k) for m, k in INPUTS if m == "rgb" or VARIANTS[variant].rgbd_deploy_depth is not None]


def control_row(tables: Sequence[dict[str, dict[str, EvalResults]]], control: str, method: str,
                states: Sequence[int] | None = None) -> dict[str, Any] | None:
    """One control row pooled over the seeds' ``tables`` (one seed: a list of one): the share with its crossed CI,
    "DI² beats the control" and "the control beats RGB-RF" under the verdict rule. None where a seed lacks one
    of the three; evaluations at other trials (another trial count) are refused, naming both."""
    got = [(_lookup(t, control), _lookup(t, method), _lookup(t, REFERENCE)) for t in tables]
    if any(x is None for g in got for x in g):
        return None
    for c, m, r in got:
        same_trials(c, m, control, method)
        same_trials(c, r, control, REFERENCE)
    triples = [(_only(c.trials(), states), _only(m.trials(), states), _only(r.trials(), states)) for c, m, r in got]
    if not triples[0][0]:
        return None
    share = crossed_share(triples)
    beats = pooled_paired([(m, c) for c, m, _ in triples])
    keeps = pooled_paired([(c, r) for c, _, r in triples])
    return {**share, "rate": rate_of(v for c, _, _ in triples for v in c.values()).rate,
            "method_beats_control": {**beats, "verdict": verdict(beats)},
            "control_beats_reference": {**keeps, "verdict": verdict(keeps)}}


def control_claims(tables: Sequence[dict[str, dict[str, EvalResults]]],
                   states: Sequence[int] | None = None) -> dict[str, Any]:
    """{control: {label, rows: {modality: :func:`control_row` or None}}} of the controls any seed evaluated."""
    out: dict[str, Any] = {}
    for v in DEPTH_CONTROLS:
        if not any(_lookup(t, f"rgb:{v}") is not None for t in tables):
            continue
        out[v] = {"label": label(v), "rows": {m: control_row(tables, f"{m}:{v}", k, states)
                                              for m, k in control_inputs(v)}}
    return out


def _pct(x: float) -> str:
    return f"{100 * x:+.1f}"


def controls_md(cc: dict[str, Any] | None) -> list[str]:
    """The report's section of the depth controls (nothing when none was run)."""
    if not cc:
        return []
    L = ["## Depth controls — how much of DI²'s gain over RGB-RF each keeps", "",
         "share = (control − RGB-RF) / (DI² − RGB-RF) (RGB-D rows: Ours* in DI²'s place), success rates over every "
         "paired trial of every seed; 95 % CI: the crossed bootstrap of the ratio (seeds and initial states drawn "
         "once per replicate for both differences), undefined when DI²'s gain is ≤ 0 in some replicate. The two "
         "claims beside it are decided by the verdict rule above: share < 1 (DI² beats the control: the gain "
         "needs the depth) and share > 0 (the control beats RGB-RF: the extra tokens and schedule alone gain).", "",
         "| control | input | success % | control − RGB-RF (pts) | DI² − RGB-RF (pts) | share [95 % CI] | "
         "DI² beats the control | the control beats RGB-RF |",
         "|---|---|---|---|---|---|---|---|"]
    for entry in cc.values():
        for modality, row in entry["rows"].items():
            inp = "RGB only" if modality == "rgb" else "RGB-D"
            if row is None:
                L.append(f"| {entry['label']} | {inp} | {NOT_MEASURED} | | | | | |")
                continue
            ci = row["ci95"]
            share = "–" if row["share"] is None else f"{row['share']:.2f}"
            ci_s = (f"[{ci[0]:.2f}, {ci[1]:.2f}]" if ci is not None
                    else f"[undefined: gain ≤ 0 in {100 * row['undefined']:.0f} % of replicates]")
            b, k = row["method_beats_control"], row["control_beats_reference"]
            L.append(f"| {entry['label']} | {inp} | {100 * row['rate']:.1f} | {_pct(row['kept'])} | "
                     f"{_pct(row['gain'])} | {share} {ci_s} | {b['verdict']} (p = {b['p']:.2g}) | "
                     f"{k['verdict']} (p = {k['p']:.2g}) |")
    L += ["", f"p: exact McNemar on the paired trials, α = {ALPHA}; each claim's crossed CI and power are in "
          "`claims.json` (`depth_controls`).", ""]
    return L


__all__ = ["control_claims", "control_inputs", "control_row", "controls_md"]
