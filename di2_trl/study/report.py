"""The study's verdicts and its ``RESULTS.md`` (:mod:`di2_trl.study.reproduce` runs the study, this reports it):
every number here is read from the files the study wrote.

The paper's numbers (LIBERO, 50 trials per task; each method's ``VariantSpec.paper``) stand beside ours for
reference only: the suites, the policy and the budgets differ, so only the direction of each claim is comparable.
"""

from __future__ import annotations

import math
import re
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from di2_trl.evaluation.analysis_actions import error_label
from di2_trl.evaluation.report import PAPER_NAMES, rate_cell, suites_of
from di2_trl.evaluation.results import EvalResults
from di2_trl.evaluation.stats import Rate, mcnemar_exact, pooled_paired, rate_of, tost_paired, tost_power
from di2_trl.io import atomic_write_text
from di2_trl.policies import VARIANTS
from di2_trl.study.config import INIT_POLICY
from di2_trl.study.controls_report import control_claims, controls_md
from di2_trl.study.rule import (
    ALPHA,
    EQUIVALENCE_MARGIN,
    HOLDS,
    NOT_MEASURED,
    NOT_SHOWN,
    OURS_STAR,
    SAME_DIRECTION,
    _lookup,
    _only,
    label,
    same_trials,
    shared_trials,
    verdict,
)


def rows(table: str) -> list[str]:
    """The methods of one of the paper's tables (``"I"``, ``"II"``, ``"III"``) in its order; Table I's DI² is
    ``"ours*"``; Table III's rows follow :data:`ABLATION_STEPS` (each against the one before it), then the extra
    rows."""
    members = [v for v, spec in VARIANTS.items() if table in spec.tables]
    if table == "I":
        return [v for v in members if v != "di2"] + [OURS_STAR]
    if table == "III":
        chain = [ABLATION_STEPS[0][2], *(a for _, a, _ in ABLATION_STEPS)]
        ordered = [key.split(":", 1)[1] for key in chain]
        return ordered + [v for v in members if v not in ordered]
    return members


PUBLISHED_TITLE = "# Results: DI² on the di2-trl suites"  # how `--publish` knows a study of its own

def _index(results: Sequence[EvalResults]) -> tuple[dict[str, EvalResults], dict[str, EvalResults]]:
    rgb = {r.variant: r for r in results if r.modality == "rgb" and r.depth_noise == 0}
    rgbd = {(OURS_STAR if r.variant == "di2" else r.variant): r
            for r in results if r.modality == "rgbd" and r.depth_noise == 0}
    return rgb, rgbd


def compare(a: EvalResults, b: EvalResults, states: Sequence[int] | None = None,
            shared: bool = False) -> dict[str, Any] | None:
    """A against B over their paired trials (one seed; :func:`~di2_trl.evaluation.stats.pooled_paired`'s
    fields, its crossed bootstrap then resampling the initial states only); ``states``: only those initial
    states (None where none was evaluated). Evaluations at other trials are refused, unless ``shared`` (the
    study's ``cross_group: shared``): then both on the trials both ran (``shared_trials`` says how many)."""
    ta, tb = a.trials(), b.trials()
    mixed = set(ta) != set(tb)
    if mixed and shared:
        ta, tb = shared_trials(ta, tb)
    else:
        same_trials(a, b, f"{a.modality}:{a.variant}", f"{b.modality}:{b.variant}")
    ta, tb = _only(ta, states), _only(tb, states)
    if not ta:
        return None
    out = pooled_paired([(ta, tb)])
    return {"a": rate_of(ta.values()).rate, "b": rate_of(tb.values()).rate, **out,
            **({"shared_trials": len(ta)} if mixed else {})}


# ------------------------------------------------------------------------------------ the verdict rule
def equivalence(c: dict[str, Any], margin: float, alpha: float = ALPHA) -> dict[str, Any]:
    """The rule for a claim "A loses little against B" (equivalence within ±``margin``): the trial-level TOST
    (:func:`~di2_trl.evaluation.stats.tost_paired` on ``c``'s pairs) and the crossed ``ci90`` (the TOST's
    (1 − 2α) interval); the TOST's power at the measured difference beside it. holds: TOST p < alpha and the
    CI inside (−margin, +margin); same direction, not significant: |A − B| < margin otherwise; not shown:
    |A − B| ≥ margin."""
    tost = tost_paired(c["only_a"], c["only_b"], c["n"], margin)
    tost["power"] = tost_power(c["n"], (c["only_a"] + c["only_b"]) / c["n"], tost["difference"], margin, alpha)
    ci = c.get("ci90")
    inside = ci is None or (-margin < ci[0] and ci[1] < margin)
    if abs(c["difference"]) >= margin:
        v = NOT_SHOWN
    else:
        v = HOLDS if tost["p"] < alpha and inside else SAME_DIRECTION
    return {**tost, "ci90": ci, "verdict": v}


def rule_markdown(margin: float, alpha: float = ALPHA) -> list[str]:
    """The verdict rule, as the reports' header states it once."""
    m = f"{100 * margin:g}"
    return [
        "**Verdict rule** (every claim below). Each comparison A − B pairs the trials (same seed, task and "
        f"initial state). *A beats B* **holds** when A − B > 0, the trial-level exact McNemar p < {alpha} and the "
        "crossed-bootstrap 95 % CI lies above 0; it is **same direction, not significant** when A − B > 0 "
        f"otherwise; **reversed (significant)** when A − B < 0 with p < {alpha} and the CI below 0; **not shown** "
        f"in every other case (A − B ≤ 0). *A loses little against B* (an equivalence claim, margin ±{m} points) "
        f"**holds** when the two one-sided tests (TOST) give p < {alpha} and the crossed 90 % CI lies inside "
        f"(−{m}, +{m}); **same direction, not significant** when |A − B| < {m} points otherwise; **not shown** "
        f"when |A − B| ≥ {m} points. A claim of several comparisons holds when every one holds, is *partly* when "
        "some hold, *same direction, not significant* when all point the claim's way without all holding, "
        "*mixed* when they point both ways and *does not hold* when none points the claim's way. The "
        "action-error claims (episodes, not paired trials) have a sign test and no bootstrap: p alone decides.",
        "",
        "Crossed bootstrap: seeds and initial states (within each task) resampled independently, one draw of "
        "states shared by every seed, as every seed runs the same states. Beside each comparison, not part of the "
        "rule: the seed-level paired t-test over the per-seed differences (\"needs ≥ 2 seeds\" with one seed) "
        "and the exact McNemar test's power at the comparison's own n, discordance and split (the chance to "
        "detect an effect of the measured size), with the pairs that would give 80 % (normal approximation).",
    ]


Compare = Callable[[str, str], "dict[str, Any] | None"]


def claims(results: Sequence[EvalResults], analyses: dict[str, Any], margin: float | None = None,
           states: Sequence[int] | None = None, shared: bool = False) -> dict[str, Any]:
    """The paper's claims, each with the measured effect, its tests and a verdict under the rule (one study);
    ``states``: only those initial states (the confirmatory set; the action-error claims then not measured)."""
    tables = _tables(results)

    def cmp(a: str, b: str) -> dict[str, Any] | None:
        ra, rb = _lookup(tables, a), _lookup(tables, b)
        return None if ra is None or rb is None else compare(ra, rb, states, shared)

    analyses = analyses if states is None else {}
    out = claims_from(cmp, analyses.get("actions", {}), analyses.get("closed_loop", {}),
                      EQUIVALENCE_MARGIN if margin is None else margin)
    out["depth_controls"] = control_claims([tables], states)
    return out


def study_claims(results: Sequence[EvalResults], analyses: dict[str, Any], margin: float,
                 confirmatory: Sequence[int], shared: bool = False) -> dict[str, Any]:
    """:func:`claims` over every trial, with ``confirmatory``: the same claims over those initial states alone
    (None when no state is given)."""
    cl = claims(results, analyses, margin, shared=shared)
    states = list(confirmatory)
    cl["confirmatory"] = ({"states": [states[0], states[-1]], **claims(results, analyses, margin, states, shared)}
                          if states else None)
    return cl


def _tables(results: Sequence[EvalResults]) -> dict[str, dict[str, EvalResults]]:
    rgb, rgbd = _index(results)
    return {"rgb": rgb, "rgbd": rgbd}


def combine(verdicts: Sequence[str], complete: bool = True) -> str:
    """A claim of several comparisons from theirs: holds when all of them (``complete``: every one was run)
    hold; partly when some hold; does not hold when none is in the claim's direction; same direction, not
    significant when all are; mixed otherwise."""
    if not verdicts:
        return NOT_MEASURED
    if complete and set(verdicts) == {HOLDS}:
        return HOLDS
    toward = [v in (HOLDS, SAME_DIRECTION) for v in verdicts]
    if not any(toward):
        return "does not hold"
    if HOLDS in verdicts:
        return "partly"
    return SAME_DIRECTION if all(toward) else "mixed"


def claims_from(cmp: Compare, actions: dict[str, Any], closed_loop: dict[str, Any],
                margin: float = EQUIVALENCE_MARGIN) -> dict[str, Any]:
    """The claims from ``cmp("rgb:di2", "rgb:rgb")`` (A against B: ``difference``, ``p``, ``only_a``, ``only_b``,
    ``n``, where computed the crossed ``ci95`` / ``ci90``, ``seed_test`` and ``power``; None where a method was
    not run) and the action-error analyses, each under the verdict rule (:func:`verdict`; the "loses little"
    claim: :func:`equivalence` at ``margin``): one study's paired tests, or those pooled over seeds
    (:mod:`di2_trl.study.seeds_report`)."""
    out: dict[str, Any] = {"alpha": ALPHA, "equivalence_margin": margin}
    c = cmp("rgb:di2", "rgb:rgb")
    out["di2_beats_rgb_rf"] = {"claim": "DI² with RGB only beats RGB-RF", **(c or {}),
                               "verdict": NOT_MEASURED if c is None else verdict(c)}
    drop_di2, drop_rgbd = cmp("rgbd:ours*", "rgb:di2"), cmp("rgbd:rgbd", "rgb:rgbd")
    claim = "DI² loses little when depth is removed, while RGB-D-RF collapses"
    if drop_di2 is None or drop_rgbd is None:
        out["depth_removal"] = {"claim": claim, "di2_drop": drop_di2, "rgbd_rf_drop": drop_rgbd,
                                "verdict": NOT_MEASURED}
    else:
        eq = equivalence(drop_di2, margin)
        drop_di2 = {**drop_di2, "tost": {k: v for k, v in eq.items() if k not in ("verdict", "ci90")},
                    "verdict": eq["verdict"]}
        drop_rgbd = {**drop_rgbd, "verdict": verdict(drop_rgbd)}
        out["depth_removal"] = {"claim": claim, "di2_drop": drop_di2, "rgbd_rf_drop": drop_rgbd,
                                "verdict": combine([drop_di2["verdict"], drop_rgbd["verdict"]])}
    out["codebook_lowers_action_error"] = _action_claim(actions)
    out["codebook_lowers_closed_loop_action_error"] = _action_claim(
        closed_loop, "the codebook lowers the action error along the policy's own RGB-only "
        "rollouts (executed path vs real-depth path, closed loop)", "initial states")
    out["each_component_adds_success"] = _ablation_claim(cmp)
    against = {}
    for v in DISTILLATION_AND_DROPOUT:
        c = cmp("rgb:di2", f"rgb:{v}")
        if c is not None:
            against[v] = {**c, "verdict": verdict(c)}
    verdict_all = combine([a["verdict"] for a in against.values()])
    named = [PAPER_NAMES[v] for v in DISTILLATION_AND_DROPOUT]
    missing = [PAPER_NAMES[v] for v in DISTILLATION_AND_DROPOUT if v not in against]
    if against and missing:  # a verdict on some baselines is not one on the four
        verdict_all = (f"{verdict_all} against {', '.join(PAPER_NAMES[v] for v in against)} "
                       f"({', '.join(missing)} not run)")
    out["di2_beats_distillation_and_dropout"] = {
        "claim": f"DI² (RGB only) beats {', '.join(named[:-1])} and {named[-1]}", "per_baseline": against,
        "verdict": verdict_all,
    }
    return out


# the claim's baselines: the distillation ones (a depth teacher), then the modality-dropout ones
DISTILLATION_AND_DROPOUT = (*(v for v, spec in VARIANTS.items() if spec.teacher),
                            *(v for v, spec in VARIANTS.items() if spec.dropout))

# Table III's rows in order, each against the one before it: the DCM in the MLP's place, then the codebook
ABLATION_STEPS: tuple[tuple[str, str, str], ...] = (
    ("dcm", "rgb:di2_no_dac", "rgb:di2_mlp_no_dac"),
    ("dac", "rgb:di2", "rgb:di2_no_dac"),
)


def _ablation_claim(cmp: Compare) -> dict[str, Any]:
    """Table III (RGB only): DCM only against no DCM and no DAC, then DCM + DAC against DCM only; each step
    paired where both of its rows were run."""
    steps = {}
    for name, a, b in ABLATION_STEPS:
        c = cmp(a, b)
        if c is not None:
            steps[name] = {**c, "verdict": verdict(c)}
    return {"claim": "each component adds success (Table III: the DCM in place of the MLP, then the codebook)",
            "steps": steps,
            "verdict": combine([c["verdict"] for c in steps.values()], len(steps) == len(ABLATION_STEPS))}


def _action_claim(actions: dict[str, Any],
                  claim: str = "the codebook lowers the action error (predicted vs real depth)",
                  unit: str = "episodes") -> dict[str, Any]:
    """DI² (DCM + DAC) against its no-codebook ablation, episode by episode (the same held-out demonstrations;
    closed loop: rollouts from the same initial states): mean error and a two-sided sign test over them."""
    per = actions.get("per_step", {})
    with_cb, without = per.get(error_label("di2", "pred")), per.get(error_label("di2_no_dac", "pred"))
    res: dict[str, Any] = {"claim": claim, "unit": unit}
    if not with_cb or not without or len(with_cb) != len(without):
        return {**res, "verdict": NOT_MEASURED}
    ma = [sum(e) / len(e) for e in with_cb]
    mb = [sum(e) / len(e) for e in without]
    lower = sum(a < b for a, b in zip(ma, mb, strict=True))
    higher = sum(a > b for a, b in zip(ma, mb, strict=True))
    mean_a, mean_b = sum(ma) / len(ma), sum(mb) / len(mb)
    p = mcnemar_exact(lower, higher)
    return {**res, "with_codebook": mean_a, "without_codebook": mean_b,
            "reduction": 1 - mean_a / mean_b if mean_b else float("nan"), "episodes_lower": lower,
            "episodes_higher": higher, "p": p, "verdict": verdict({"difference": mean_b - mean_a, "p": p})}


# ------------------------------------------------------------------------------------ Markdown
def _table_rgb(rgb: dict[str, EvalResults], suites: list[str], rows: Sequence[str]) -> list[str]:
    head = ["method", *suites, "all trials", "paper avg", *(f"paper {s}" for s in suites)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for v in rows:
        if v not in rgb:
            continue
        r = rgb[v]
        per = r.per_suite()
        paper = VARIANTS[v].paper
        pav, psu = paper.rgb, paper.rgb_suites
        cells = [PAPER_NAMES.get(v, v), *(rate_cell(per.get(s)) for s in suites), rate_cell(r.overall()),
                 "–" if pav is None else f"{pav:.2f}", *(f"{psu[s]:.1f}" if s in psu else "–" for s in suites)]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _pts(x: float) -> str:
    return f"{100 * x:+.1f}"


def _seed_part(c: dict[str, Any]) -> str:
    st = c.get("seed_test")
    if st is None:
        return ""
    if st.get("p") is None:
        return f"; seed-level t-test: {st.get('note', 'needs ≥ 2 seeds')}"
    if st.get("t") is None:
        return f"; seed-level t-test: {st['note']}"
    return f"; seed-level t({st['df']}) = {st['t']:.2f}, p = {st['p']:.3g}"


def _power_part(c: dict[str, Any]) -> str:
    if "power" not in c:
        return ""
    need = c.get("pairs_for_80")
    return f"; power {c['power']:.2f}" + ("" if need is None else f", ≈ {math.ceil(need)} pairs for 0.80")


def _effect(c: dict[str, Any] | None) -> str:
    if c is None:
        return "not run"
    ci = f"; 95 % CI [{_pts(c['ci95'][0])}, {_pts(c['ci95'][1])}]" if "ci95" in c else ""
    return (f"{_pts(c['difference'])} pts{ci} (only A {c['only_a']}, only B {c['only_b']}, n {c['n']}; "
            f"p = {c['p']:.3g}{_seed_part(c)}{_power_part(c)})")


def _tost_part(c: dict[str, Any]) -> str:
    t = c.get("tost")
    if t is None:
        return ""
    ci = f"90 % CI [{_pts(c['ci90'][0])}, {_pts(c['ci90'][1])}], " if c.get("ci90") else ""
    power = f", power {t['power']:.2f}" if "power" in t else ""
    return (f"; TOST within ±{100 * t['margin']:g} pts: {ci}p = {t['p']:.3g} (lower {t['p_lower']:.3g}, upper "
            f"{t['p_upper']:.3g}){power} → {c['verdict']}")


def _claims_md(cl: dict[str, Any]) -> list[str]:
    a = cl["di2_beats_rgb_rf"]
    r = cl["depth_removal"]
    b = cl["di2_beats_distillation_and_dropout"]
    lines = ["| claim of the paper | measured here | verdict |", "|---|---|---|",
             f"| {a['claim']} | DI² − RGB-RF = {_effect(a if 'p' in a else None)} | **{a['verdict']}** |",
             f"| {r['claim']} | Ours* − DI² (RGB) = {_effect(r['di2_drop'])}{_tost_part(r['di2_drop'] or {})}; "
             f"RGB-D-RF with − without depth = {_effect(r['rgbd_rf_drop'])} | **{r['verdict']}** |"]
    for name in ("codebook_lowers_action_error", "codebook_lowers_closed_loop_action_error"):
        k = cl.get(name)
        if k is None:
            continue
        if "with_codebook" in k:
            lines.append(f"| {k['claim']} | mean error {k['with_codebook']:.4f} with DAC vs "
                         f"{k['without_codebook']:.4f} without ({100 * k.get('reduction', float('nan')):.0f} % "
                         f"lower); lower on {k['episodes_lower']} of "
                         f"{k['episodes_lower'] + k['episodes_higher']} {k.get('unit', 'episodes')} (sign test "
                         f"p = {k['p']:.3g}) | **{k['verdict']}** |")
        else:
            lines.append(f"| {k['claim']} | – | **{k['verdict']}** |")
    ab = cl.get("each_component_adds_success")
    if ab is not None:
        named = {"dcm": "DI² w/o DAC − no DCM, no DAC", "dac": "DI² − DI² w/o DAC"}
        done = "; ".join(f"{named[k]} = {_effect(c)} → {c['verdict']}" for k, c in ab["steps"].items()) or "not run"
        lines.append(f"| {ab['claim']} | {done} | **{ab['verdict']}** |")
    per = "; ".join(f"vs {PAPER_NAMES[v]} {_effect(c)} → {c['verdict']}" for v, c in b["per_baseline"].items()) \
        or "not run"
    lines.append(f"| {b['claim']} | {per} | **{b['verdict']}** |")
    return lines


def confirmatory_md(conf: dict[str, Any] | None, cfg: Any) -> list[str]:
    """The claims again over the confirmatory initial states alone (``cfg.confirmatory_states``), or why not."""
    spec = getattr(cfg, "confirmatory_states", "")
    if not spec:
        return []
    head = [f"## Confirmatory set: initial states {spec}", ""]
    if conf is None or conf.get("di2_beats_rgb_rf", {}).get("verdict") == NOT_MEASURED:
        return [*head, f"Not evaluated: the study ran {cfg.trials} initial states per task (states 0–"
                f"{cfg.trials - 1}), none of {spec}.", ""]
    return [*head, "The same claims under the same rule, over these initial states only (the action-error "
            "claims are not restricted to states).", "", *_claims_md(conf), ""]


def results_markdown(cfg: Any, results: Sequence[EvalResults], analyses: dict[str, Any], cl: dict[str, Any],
                     timing: dict[str, Any], machine: dict[str, Any], out: Path) -> str:
    rgb, rgbd = _index(results)
    suites = suites_of(results)
    phases = ", ".join(f"{k} {v / 60:.1f} min" for k, v in timing.get("phases", {}).items())
    cmd = f"di2 reproduce --scale {cfg.scale}" + "".join(
        f" --probe-budget {p['factor']}" for p in analyses.get("budget_probes") or [])
    L = [
        PUBLISHED_TITLE,
        "",
        f"Produced by `{cmd}` (config: `reproduce.yaml`), every number read from the files it cites. "
        f"Wall time {timing.get('total_s', 0) / 60:.1f} min over {timing.get('runs', 1)} run(s) ({phases}); "
        f"machine: {machine['cpus']} CPU cores, {machine['platform']}, Python {machine['python']}, "
        f"{machine['date']}.",
        "",
        f"Protocol: tasks {', '.join(f'`{t}`' for t in cfg.tasks)}; {cfg.demos} scripted demonstrations per "
        f"task (RGB-D); every method fine-tuned from the pre-trained RGB policy `{cfg.init_from}` on the same "
        f"data: DI² "
        f"warm-up {cfg.warmup_steps} + align {cfg.align_steps} + codebook {cfg.codebook_steps} + fine-tune "
        f"{cfg.finetune_steps} steps, each baseline {cfg.warmup_steps + cfg.finetune_steps} action-loss steps "
        f"(batch {cfg.batch_size} windows); {cfg.trials} fixed evaluation initial states per task, deterministic "
        f"policies, evaluated by {cfg.workers} workers × {cfg.envs_per_worker} environments (`{cfg.eval_backend}` "
        "backend). Cells: success % "
        "[Wilson 95 %]; per suite, then over all trials. Paper: LIBERO, 50 "
        "trials per task — a different benchmark, policy and budget, shown for direction only.",
        "",
        "## The paper's claims",
        "",
        *rule_markdown(cl.get("equivalence_margin", EQUIVALENCE_MARGIN)),
        "",
        *_claims_md(cl),
        "",
        f"Tests: exact McNemar on the paired trials (same task, same initial state), two-sided, α = {ALPHA}; "
        "95 % CI: bootstrap of the initial states within each task (one seed: the crossed bootstrap's states "
        "part).",
        "",
        *confirmatory_md(cl.get("confirmatory"), cfg),
        *controls_md(cl.get("depth_controls")),
        "## Table II — RGB-only input",
        "",
        *_table_rgb(rgb, suites, rows("II")),
        "",
        "## Table I — RGB-D input",
        "",
        "| method | " + " | ".join(suites) + " | all trials | paper avg |",
        "|---|" + "---|" * (len(suites) + 2),
    ]
    for v in rows("I"):
        if v in rgbd:
            per = rgbd[v].per_suite()
            paper = VARIANTS["di2" if v == OURS_STAR else v].paper.rgbd
            L.append(f"| {label(v)} | " + " | ".join(rate_cell(per.get(s)) for s in suites)
                     + f" | {rate_cell(rgbd[v].overall())} | {'–' if paper is None else f'{paper:.2f}'} |")
    L += ["", "## Table III — ablation (RGB-only input)", "",
          "| ours | " + " | ".join(suites) + " | all trials | paper row | paper avg |",
          "|---|" + "---|" * (len(suites) + 3)]
    for v in rows("III"):
        pav, prow = VARIANTS[v].paper.ablation, VARIANTS[v].paper.ablation_row
        if v in rgb:
            per = rgb[v].per_suite()
            L.append(f"| {PAPER_NAMES[v]} | " + " | ".join(rate_cell(per.get(s)) for s in suites)
                     + f" | {rate_cell(rgb[v].overall())} | {prow} | {'–' if pav is None else f'{pav:.2f}'} |")
    L += ["", "The first three rows are the paper's Table III: the release's MLP (d → d/2, ReLU, → d) in place of "
          "the DCM without the codebook (`di2_mlp_no_dac`), the DCM without the codebook (`di2_no_dac`), and both "
          "(`di2`). The last row, the MLP with the codebook (`di2_mlp`), is not in the paper.", "",
          "Per-task tables, paired differences against DI² / Ours* and bar charts: [report.md](report.md).", "",
          "![RGB-only](report_rgb.png)", "", "![RGB-D](report_rgbd.png)", ""]
    an = out / "analysis"
    L += _embed(an / "actions" / "action_error.md", out, "Action error from predicted vs real depth (paper Fig. 4)",
                "Replaying held-out demonstrations: the distance between the action from DCM-predicted depth and "
                "the action from real depth, per step.")
    L += _embed(an / "closed_loop" / "closed_loop.md", out,
                "Action error along the policies' own rollouts (closed loop)",
                "RGB-only rollouts of each model; at every step the distance between the action it executes and the "
                "action its real-depth path takes at the same state.")
    L += _embed(an / "features" / "features.md", out, "Depth-token fidelity and codebook usage")
    L += _embed(an / "noise" / "noise.md", out, "Robustness to depth-sensor noise",
                f"Tasks {', '.join(f'`{t}`' for t in cfg.tasks[: cfg.noise_tasks])}, {cfg.noise_trials} trials each.")
    probes = analyses.get("budget_probes") or []
    if probes:
        L += ["## Does the gap depend on the training budget?", "",
              "DI² and RGB-RF trained again on the same data from the same policy with K times every step "
              "budget, evaluated as above with RGB-only input (`--probe-budget K`).", "",
              "| budget | DI² steps (warm-up/align/codebook/fine-tune) | RGB-RF steps | RGB-RF | DI² | DI² − RGB-RF |",
              "|---|---|---|---|---|---|"]
        base = {"rgb": rgb.get("rgb"), "di2": rgb.get("di2")}
        if base["rgb"] and base["di2"]:
            c = compare(base["di2"], base["rgb"])
            L.append(f"| 1× (the tables) | {cfg.warmup_steps}/{cfg.align_steps}/{cfg.codebook_steps}/"
                     f"{cfg.finetune_steps} | {cfg.warmup_steps + cfg.finetune_steps} | "
                     f"{rate_cell(base['rgb'].overall())} | {rate_cell(base['di2'].overall())} | "
                     f"{100 * c['difference']:+.1f} pts (p = {c['p']:.3g}) |")
        for pr in probes:
            st, rt, c = pr["steps"], pr["rates"], pr["di2_vs_rgb"]
            L.append(f"| {pr['factor']}× | {st['warmup']}/{st['align']}/{st['codebook']}/{st['finetune']} | "
                     f"{st['baseline']} | {rate_cell(Rate(rt['rgb']['successes'], rt['rgb']['trials']))} | "
                     f"{rate_cell(Rate(rt['di2']['successes'], rt['di2']['trials']))} | "
                     f"{100 * c['difference']:+.1f} pts (p = {c['p']:.3g}) |")
        L.append("")
    videos = sorted((out / "eval").glob("rgb/*/videos/*.mp4"))
    if videos:
        L += ["## Rollouts", ""] + [f"- [{v.parent.parent.name}: {v.stem}]({v.relative_to(out).as_posix()})"
                                    for v in videos] + [""]
    return "\n".join(L)


def _embed(path: Path, out: Path, title: str, intro: str = "") -> list[str]:
    """An analysis's own Markdown under ``title`` (its first line, the file's title, dropped), with
    its relative links re-rooted at ``out``; nothing when the analysis did not run."""
    if not path.is_file():
        return []
    body = path.read_text().split("\n", 1)[-1].strip()
    rel = path.parent.relative_to(out).as_posix()
    body = re.sub(r"\]\((?!https?:|#|/)([^)]+)\)", lambda m: f"]({rel}/{m.group(1)})", body)
    return [f"## {title}", "", *([intro, ""] if intro else []), body, ""]


def publish(out_dir: str | Path, dest_md: str | Path, notes: str | Path | None = None) -> Path:
    """Write ``dest_md`` (e.g. ``docs/RESULTS.md``) from the study's ``RESULTS.md``, copying the files it
    links (figures, report, per-run results, videos) into ``<dest_md's folder>/results/`` and pointing
    the links there; ``notes`` (Markdown) is appended — the human reading of the numbers above it."""
    out, dest_md = Path(out_dir), Path(dest_md)
    src = out / "RESULTS.md"
    if not src.is_file():
        raise FileNotFoundError(f"{src}: no RESULTS.md (run the study first)")
    assets = dest_md.parent / "results"
    patterns = ("*.png", "report.md", "claims.json", "reproduce.yaml", "timing.json", "machine.json", INIT_POLICY,
                "analysis/*/*.png", "analysis/*/*.json", "analysis/*/*.md", "eval/*/*/results.*",
                "eval/rgb/*/videos/*.mp4")
    # a several-seed study links each seed's own RESULTS.md and its files
    roots = ["", *(f"{d.name}/" for d in sorted(out.glob("seed*")) if (d / "RESULTS.md").is_file())]
    files = [f for r in roots for pat in (*patterns, *(("RESULTS.md",) if r else ())) for f in out.glob(r + pat)]
    for f in files:
        target = assets / f.relative_to(out)
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(f, target)
    text = re.sub(r"\]\((?!https?:|#)([^)]+)\)", lambda m: f"](results/{m.group(1)})", src.read_text())
    if notes is not None:
        text += "\n" + Path(notes).read_text()
    dest_md.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(dest_md, text)
    return dest_md
