"""The study pooled over fine-tuning seeds (``di2 reproduce --seeds N``): the per-seed tables, every claim's
effect pooled over seeds and initial states with its 95 % interval (:func:`~di2_trl.evaluation.stats.pooled_paired`),
and the issue's science goals beside them. Every number is read from the seeds' own result files."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from di2_trl.evaluation.report import rate_cell
from di2_trl.evaluation.results import EvalResults
from di2_trl.evaluation.stats import crossed_rate, pooled_paired
from di2_trl.study.controls_report import control_claims, controls_md
from di2_trl.study.report import (
    EQUIVALENCE_MARGIN,
    HOLDS,
    _claims_md,
    _lookup,
    _only,
    _tables,
    claims_from,
    confirmatory_md,
    label,
    rows,
    rule_markdown,
    same_trials,
    shared_trials,
)

# (claim key in claims.json, what is measured, the goal); _goal says whether it is met
GOALS: tuple[tuple[str, str, str], ...] = (
    ("di2_beats_rgb_rf", "DI² − RGB-RF (RGB only)", "≥ +5 pts and \"holds\" under the rule"),
    ("depth_removal.di2_drop", "Ours* − DI² (RGB only)", "≥ −1 pt"),
    ("depth_removal.rgbd_rf_drop", "RGB-D-RF with − without depth", "≥ +30 pts"),
    ("codebook_lowers_action_error", "action error, DCM + DAC against DCM alone", "≥ 20 % lower"),
)


def _check_seeds(runs: Sequence[EvalResults], what: str) -> None:
    """Refuse to pool one method's evaluations whose seeds ran other trials (the crossed design needs the same
    initial states at every seed), naming both runs."""
    first = set(runs[0].trials())
    for r in runs[1:]:
        if set(r.trials()) != first:
            raise ValueError(f"{what}: {runs[0].name} ({len(first)} trials, {runs[0].meta.get('trials', '?')} per "
                             f"task) and {r.name} ({len(r.trials())} trials, {r.meta.get('trials', '?')} per task) "
                             "were evaluated on different trials; seeds pool only at the same initial states")


def pooled_compare(tables: Sequence[dict[str, dict[str, EvalResults]]], a: str, b: str,
                   states: Sequence[int] | None = None, shared: bool = False) -> dict[str, Any] | None:
    """A against B (``"rgb:di2"``, ``"rgbd:ours*"``) pooled over the seeds' tables under the crossed design
    (:func:`~di2_trl.evaluation.stats.pooled_paired`), with each side's pooled rate and its crossed interval;
    ``states``: only those initial states. None where a seed lacks one of them or no trial is left. Methods or
    seeds evaluated on other trials (another trial count) are refused, naming both, unless ``shared`` (the
    study's ``cross_group: shared``): then the seeds both ran, on the trials both ran (``shared_trials``,
    ``shared_seeds`` say so)."""
    got = [(_lookup(t, a), _lookup(t, b)) for t in tables]
    both = [(ra, rb) for ra, rb in got if ra is not None and rb is not None]
    mixed = False
    if shared and both and len(both) < len(got):
        mixed, got = True, both
    if any(ra is None or rb is None for ra, rb in got):
        return None
    _check_seeds([ra for ra, _ in got], a)
    _check_seeds([rb for _, rb in got], b)
    pairs = []
    for ra, rb in got:
        ta, tb = ra.trials(), rb.trials()
        if set(ta) != set(tb) and shared:
            mixed = True
            ta, tb = shared_trials(ta, tb)
        else:
            same_trials(ra, rb, a, b)
        pairs.append((_only(ta, states), _only(tb, states)))
    if not pairs[0][0]:
        return None
    out = pooled_paired(pairs)
    rate_a, rate_b = crossed_rate([x for x, _ in pairs]), crossed_rate([y for _, y in pairs])
    return {"a": rate_a["rate"], "b": rate_b["rate"], "a_ci95": rate_a["ci95"], "b_ci95": rate_b["ci95"], **out,
            **({"shared_trials": len(pairs[0][0]), "shared_seeds": len(pairs)} if mixed else {})}


def merge_actions(per_seed: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One action-error analysis from the seeds': each method's episodes of every seed that ran it, in seed order
    ({} when none did). The seeds past ``seeds`` (``headline_seeds``) train no ablation, so they have none."""
    merged: dict[str, list[Any]] = {}
    for ana in per_seed:
        for name, episodes in ((ana or {}).get("per_step") or {}).items():
            merged.setdefault(name, []).extend(episodes)
    return {"per_step": merged} if merged else {}


def _goal(cl: dict[str, Any], key: str) -> tuple[float | None, bool | None]:
    head, _, sub = key.partition(".")
    c = cl.get(head) or {}
    c = c.get(sub) if sub else c
    if not c or ("difference" not in c and "reduction" not in c):
        return None, None
    if key == "di2_beats_rgb_rf":
        return c["difference"], c["difference"] >= 0.05 and c["verdict"] == HOLDS
    if key == "depth_removal.di2_drop":
        return c["difference"], c["difference"] >= -0.01
    if key == "depth_removal.rgbd_rf_drop":
        return c["difference"], c["difference"] >= 0.30
    return c["reduction"], c["reduction"] >= 0.20


def pooled_claims(per_seed_results: Sequence[Sequence[EvalResults]],
                  per_seed_analyses: Sequence[dict[str, Any]], margin: float = EQUIVALENCE_MARGIN,
                  confirmatory: Sequence[int] = (), shared: bool = False) -> dict[str, Any]:
    """The paper's claims pooled over the seeds under the verdict rule (``margin``: the equivalence claims'),
    with each science goal's value and whether it is met; ``confirmatory``: initial states whose claims are
    reported apart too (``confirmatory`` in the result: None when none is given)."""
    if not per_seed_results:
        raise ValueError("pooled_claims: no seed")
    tables = [_tables(r) for r in per_seed_results]
    cl = claims_from(lambda a, b: pooled_compare(tables, a, b, shared=shared),
                     merge_actions([a.get("actions", {}) for a in per_seed_analyses]),
                     merge_actions([a.get("closed_loop", {}) for a in per_seed_analyses]), margin)
    cl["seeds"] = len(per_seed_results)
    cl["depth_controls"] = control_claims(tables)
    cl["goals"] = []
    for key, what, goal in GOALS:
        value, met = _goal(cl, key)
        cl["goals"].append({"claim": key, "measured": what, "goal": goal, "value": value, "met": met})
    cl["confirmatory"] = None
    if confirmatory:
        states = list(confirmatory)
        cl["confirmatory"] = {"states": [states[0], states[-1]], **claims_from(
            lambda a, b: pooled_compare(tables, a, b, states, shared), {}, {}, margin)}
        cl["confirmatory"]["depth_controls"] = control_claims(tables, states)
    return cl


def _seed_table(per_seed: Sequence[dict[str, EvalResults]], seeds: Sequence[int], rows: Sequence[str]) -> list[str]:
    head = ["method", *(f"seed {s}" for s in seeds), "pooled"]  # its interval: the crossed 95 % bootstrap (caption)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for v in rows:
        got = [t.get(v) for t in per_seed]
        ran = [r for r in got if r is not None]  # the seeds it ran (headline_seeds: the others fewer)
        if not ran:
            continue
        _check_seeds(ran, label(v))
        pooled = crossed_rate([r.trials() for r in ran])
        lo, hi = pooled["ci95"]
        cell = (f"{100 * pooled['rate']:.1f} ({pooled['successes']}/{pooled['trials']}) "
                f"[{100 * lo:.0f}, {100 * hi:.0f}]")
        lines.append(f"| {label(v)} | " + " | ".join("–" if r is None else rate_cell(r.overall()) for r in got)
                     + f" | {cell} |")
    return lines


def _goal_value(g: dict[str, Any]) -> str:
    if g["value"] is None:
        return "not measured"
    return f"{100 * g['value']:.0f} % lower" if "action error" in g["measured"] else f"{100 * g['value']:+.1f} pts"


def study_wall_s(top: dict[str, Any], seeds: list[dict[str, Any]]) -> float:
    """The whole study's time from its ``timing.json`` files (the top one and each seed's): the local run's
    phases in sequence (top + seeds); a Ray study's driver wall time (the top), plus the seeds' time from a local
    run that it continued."""
    if top.get("backend") != "ray":
        return float(top.get("total_s", 0.0)) + sum(float(t.get("total_s", 0.0)) for t in seeds)
    return float(top.get("total_s", 0.0)) + sum(float(t.get("local", {}).get("total_s", 0.0)) for t in seeds)


def seeds_markdown(cfg: Any, seeds: Sequence[int], per_seed_results: Sequence[Sequence[EvalResults]],
                   cl: dict[str, Any], timings: Sequence[dict[str, Any]], top_timing: dict[str, Any],
                   machine: dict[str, Any]) -> str:
    tables = [_tables(r) for r in per_seed_results]
    total = study_wall_s(top_timing, list(timings))
    L = [
        f"# Results: DI² on the di2-trl suites, {len(seeds)} fine-tuning seeds",
        "",
        f"Produced by `di2 reproduce --scale {cfg.scale} --seeds {cfg.seeds}"
        + "".join(f" {k}={getattr(cfg, k)}" for k in ("headline_trials", "headline_seeds") if getattr(cfg, k))
        + f"` ({len(seeds)} seeds; config: `reproduce.yaml`; each "
        f"seed's own study, report and `RESULTS.md` under `seed<k>/`). Wall time {total / 60:.1f} min; machine: "
        f"{machine['cpus']} CPU cores, {machine['platform']}, Python {machine['python']}, {machine['date']}.",
        "",
        f"Protocol: tasks {', '.join(f'`{t}`' for t in cfg.tasks)}; {cfg.demos} scripted demonstrations per task "
        f"(one dataset for every seed); every method fine-tuned from `{cfg.init_from}` at seeds "
        f"{', '.join(map(str, seeds))} (DI² warm-up {cfg.warmup_steps} + align {cfg.align_steps} + codebook "
        f"{cfg.codebook_steps} + fine-tune {cfg.finetune_steps} steps, each baseline "
        f"{cfg.warmup_steps + cfg.finetune_steps}); {cfg.trials} fixed evaluation initial states per task, the same "
        f"at every seed; evaluation {cfg.workers} workers × {cfg.envs_per_worker} environments "
        f"(`{cfg.eval_backend}` backend). Methods: "
        f"{', '.join(cfg.methods) or 'all'}.",
        "",
        "## The paper's claims, pooled over seeds and initial states",
        "",
        *rule_markdown(cl.get("equivalence_margin", EQUIVALENCE_MARGIN)),
        "",
        *_claims_md(cl),
        "",
        "Effects: A's success rate minus B's over every paired trial (same seed, task and initial state) of every "
        f"seed. p: exact McNemar over all discordant pairs, two-sided, α = {cl['alpha']}. 95 % CI: the crossed "
        "bootstrap (seeds and initial states resampled independently), so it carries the seed-to-seed and the "
        "state-to-state variation. Action error: every seed's held-out episodes, sign test.",
        "",
        *confirmatory_md(cl.get("confirmatory"), cfg),
        *controls_md(cl.get("depth_controls")),
        "## Science goals (the issue's; not asserted anywhere)",
        "",
        "| measured | goal | pooled | met |",
        "|---|---|---|---|",
        *(f"| {g['measured']} | {g['goal']} | {_goal_value(g)} | "
          f"{'–' if g['met'] is None else 'yes' if g['met'] else 'no'} |" for g in cl["goals"]),
        "",
        "## Per seed",
        "",
        "Success rate per seed; *pooled*: over every seed and initial state, with its crossed 95 % bootstrap "
        "interval (seeds and initial states resampled independently).",
        "",
        "RGB-only input:",
        "",
        *_seed_table([t["rgb"] for t in tables], seeds, [*(v for v in rows("II") if v != "di2"),
                                                         *(v for v in rows("III") if v != "di2"), "di2",
                                                         *rows("C")]),
        "",
        "RGB-D input:",
        "",
        *_seed_table([t["rgbd"] for t in tables], seeds, [*rows("I"), *rows("C")]),
        "",
    ]
    head = cl["di2_beats_rgb_rf"]
    if "per_seed" in head:
        L += ["DI² − RGB-RF per seed: " + ", ".join(f"seed {s} {100 * d:+.1f} pts"
                                                   for s, d in zip(seeds, head["per_seed"], strict=True)), ""]
    L += ["Per-seed cells: success % (successes/trials) [Wilson 95 %]; pooled: over every seed's trials, with the "
          "crossed-bootstrap 95 % interval.", ""]
    L += ["## Wall time per phase", "", "| seed | " + " | ".join(("train", "eval", "analyses")) + " | total |",
          "|---|---|---|---|---|"]
    for s, t in zip(seeds, timings, strict=True):
        ph = t.get("phases", {})
        L.append(f"| {s} | " + " | ".join(f"{ph.get(k, 0) / 60:.1f} min" for k in ("train", "eval", "analyses"))
                 + f" | {t.get('total_s', 0) / 60:.1f} min |")
    L += [f"| data (once) | | | | {top_timing.get('total_s', 0) / 60:.1f} min |", ""]
    L += ["Each seed's tables, claims, analyses and rollouts: "
          + ", ".join(f"[seed {s}](seed{s}/RESULTS.md)" for s in seeds) + ".", ""]
    return "\n".join(L)

