"""The study's verdicts and its ``RESULTS.md`` (``recipes/reproduce.py`` runs the study, this reports it):
every number here is read from the files the study wrote.

The paper's numbers (LIBERO, 50 trials per task, METHOD.md) stand beside ours for reference only:
the suites, the policy and the budgets differ, so only the direction of each claim is comparable.
"""

from __future__ import annotations

import re
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from di2_trl.evaluation.report import PAPER_NAMES, rate_cell, suites_of
from di2_trl.evaluation.results import EvalResults
from di2_trl.evaluation.stats import Rate, mcnemar_exact, paired
from di2_trl.io import atomic_write_text

ALPHA = 0.05
# success %, LIBERO; per suite where the paper gives it (object, spatial, long, goal)
PAPER_RGB = {"rgb": (57.95, {"object": 86.2, "spatial": 69.6, "long": 24.2, "goal": 51.8}),
             "rgbd": (15.65, {}), "data_aug": (54.50, {}), "mm_prompt": (48.90, {}), "crd": (47.60, {}),
             "cmkd": (50.60, {}), "di2": (63.15, {"object": 78.6, "spatial": 71.2, "long": 36.4, "goal": 66.4})}
PAPER_RGBD = {"rgbd": 61.25, "data_aug": 58.45, "mm_prompt": 58.75, "ours*": 63.95}
# Table III: w/o DCM & w/o DAC (the release's MLP in place of the DCM), DCM only, DCM + DAC; then MLP + DAC,
# a row of ours that the paper does not have (None: no paper number)
PAPER_ABLATION: dict[str, tuple[float | None, str]] = {
    "di2_mlp_no_dac": (36.95, "w/o DCM, w/o DAC"), "di2_no_dac": (60.20, "DCM only"), "di2": (63.15, "DCM + DAC"),
    "di2_mlp": (None, "not in the paper (MLP + DAC)")}


PUBLISHED_TITLE = "# Results: DI² on the di2-trl suites"  # how `--publish` knows a study of its own

def _index(results: Sequence[EvalResults]) -> tuple[dict[str, EvalResults], dict[str, EvalResults]]:
    rgb = {r.variant: r for r in results if r.modality == "rgb" and r.depth_noise == 0}
    rgbd = {("ours*" if r.variant == "di2" else r.variant): r
            for r in results if r.modality == "rgbd" and r.depth_noise == 0}
    return rgb, rgbd


def compare(a: EvalResults, b: EvalResults) -> dict[str, Any]:
    pc = paired(a.trials(), b.trials())
    return {"a": a.overall().rate, "b": b.overall().rate, "difference": pc.difference, "p": pc.p_value,
            "only_a": pc.only_a, "only_b": pc.only_b, "n": pc.n}


def _verdict(diff: float, p: float) -> str:
    if diff > 0 and p < ALPHA:
        return "holds"
    if diff > 0:
        return "same direction, not significant"
    if diff == 0:
        return "no difference"
    return "does not hold" if p >= ALPHA else "reversed (significant)"


Compare = Callable[[str, str], "dict[str, Any] | None"]


def claims(results: Sequence[EvalResults], analyses: dict[str, Any]) -> dict[str, Any]:
    """The paper's claims, each with the measured effect, an exact test and a verdict (one study)."""
    tables = _tables(results)

    def cmp(a: str, b: str) -> dict[str, Any] | None:
        ra, rb = _lookup(tables, a), _lookup(tables, b)
        return None if ra is None or rb is None else compare(ra, rb)

    return claims_from(cmp, analyses.get("actions", {}), analyses.get("closed_loop", {}))


def _tables(results: Sequence[EvalResults]) -> dict[str, dict[str, EvalResults]]:
    rgb, rgbd = _index(results)
    return {"rgb": rgb, "rgbd": rgbd}


def _lookup(tables: dict[str, dict[str, Any]], key: str) -> Any:
    """``"rgb:di2"`` / ``"rgbd:ours*"``: that input's result of that method, or None."""
    modality, method = key.split(":", 1)
    return tables[modality].get(method)


NOT_MEASURED = "not measured"


def claims_from(cmp: Compare, actions: dict[str, Any], closed_loop: dict[str, Any]) -> dict[str, Any]:
    """The claims from ``cmp("rgb:di2", "rgb:rgb")`` (A against B: ``difference``, ``p``, ``only_a``, ``only_b``,
    ``n``; None where a method was not run) and the action-error analyses: one study's paired tests, or those
    pooled over seeds (:mod:`di2_trl.evaluation.seeds_report`)."""
    out: dict[str, Any] = {"alpha": ALPHA}
    c = cmp("rgb:di2", "rgb:rgb")
    out["di2_beats_rgb_rf"] = {"claim": "DI² with RGB only beats RGB-RF", **(c or {}),
                               "verdict": NOT_MEASURED if c is None else _verdict(c["difference"], c["p"])}
    drop_di2, drop_rgbd = cmp("rgbd:ours*", "rgb:di2"), cmp("rgbd:rgbd", "rgb:rgbd")
    claim = "DI² loses little when depth is removed, while RGB-D-RF collapses"
    if drop_di2 is None or drop_rgbd is None:
        out["depth_removal"] = {"claim": claim, "di2_drop": drop_di2, "rgbd_rf_drop": drop_rgbd,
                                "verdict": NOT_MEASURED}
    else:
        collapse = drop_rgbd["difference"] > 0 and drop_rgbd["p"] < ALPHA
        little = drop_di2["difference"] < drop_rgbd["difference"] and drop_di2["p"] >= ALPHA
        out["depth_removal"] = {
            "claim": claim, "di2_drop": drop_di2, "rgbd_rf_drop": drop_rgbd,
            "verdict": "holds" if collapse and little else
            ("partly: RGB-D-RF collapses, but DI² loses significantly too" if collapse else
             "partly: DI² loses little, but RGB-D-RF does not collapse significantly" if little else "does not hold"),
        }
    out["codebook_lowers_action_error"] = _action_claim(actions)
    out["codebook_lowers_closed_loop_action_error"] = _action_claim(
        closed_loop, "the codebook lowers the action error along the policy's own RGB-only "
        "rollouts (executed path vs real-depth path, closed loop)", "initial states")
    out["each_component_adds_success"] = _ablation_claim(cmp)
    against = {}
    for v in DISTILLATION_AND_DROPOUT:
        c = cmp("rgb:di2", f"rgb:{v}")
        if c is not None:
            against[v] = {**c, "verdict": _verdict(c["difference"], c["p"])}
    verdicts = {a["verdict"] for a in against.values()}
    verdict = (NOT_MEASURED if not against else "holds" if verdicts == {"holds"} else
               "does not hold" if not any(a["difference"] > 0 for a in against.values()) else "mixed")
    missing = [PAPER_NAMES[v] for v in DISTILLATION_AND_DROPOUT if v not in against]
    if against and missing:  # a verdict on some baselines is not one on the four
        verdict = f"{verdict} against {', '.join(PAPER_NAMES[v] for v in against)} ({', '.join(missing)} not run)"
    out["di2_beats_distillation_and_dropout"] = {
        "claim": "DI² (RGB only) beats CMKD, CRD, Data Aug and MM Prompt", "per_baseline": against,
        "verdict": verdict,
    }
    return out


DISTILLATION_AND_DROPOUT = ("cmkd", "crd", "data_aug", "mm_prompt")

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
            steps[name] = {**c, "verdict": _verdict(c["difference"], c["p"])}
    verdicts = [c["verdict"] for c in steps.values()]
    gains = [c["difference"] > 0 for c in steps.values()]
    if not steps:
        verdict = NOT_MEASURED
    elif len(steps) == len(ABLATION_STEPS) and set(verdicts) == {"holds"}:
        verdict = "holds"
    elif not any(gains):
        verdict = "does not hold"
    elif "holds" in verdicts:
        verdict = "partly"  # a step holds, another is missing, not significant or reversed
    else:
        verdict = "same direction, not significant" if all(gains) else "mixed"
    return {"claim": "each component adds success (Table III: the DCM in place of the MLP, then the codebook)",
            "steps": steps, "verdict": verdict}


def _action_claim(actions: dict[str, Any],
                  claim: str = "the codebook lowers the action error (predicted vs real depth)",
                  unit: str = "episodes") -> dict[str, Any]:
    """DI² (DCM + DAC) against its no-codebook ablation, episode by episode (the same held-out demonstrations;
    closed loop: rollouts from the same initial states): mean error and a two-sided sign test over them."""
    per = actions.get("per_step", {})
    with_cb, without = per.get("di2: DCM + DAC"), per.get("di2_no_dac: DCM alone")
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
            "episodes_higher": higher, "p": p, "verdict": _verdict(mean_b - mean_a, p)}


# ------------------------------------------------------------------------------------ Markdown
def _table_rgb(rgb: dict[str, EvalResults], suites: list[str], rows: Sequence[str]) -> list[str]:
    head = ["method", *suites, "all trials", "paper avg", *(f"paper {s}" for s in suites)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for v in rows:
        if v not in rgb:
            continue
        r = rgb[v]
        per = r.per_suite()
        pav, psu = PAPER_RGB.get(v, (None, {}))
        cells = [PAPER_NAMES.get(v, v), *(rate_cell(per.get(s)) for s in suites), rate_cell(r.overall()),
                 "–" if pav is None else f"{pav:.2f}", *(f"{psu[s]:.1f}" if s in psu else "–" for s in suites)]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _effect(c: dict[str, Any] | None) -> str:
    if c is None:
        return "not run"
    ci = f"; 95 % CI [{100 * c['ci95'][0]:+.1f}, {100 * c['ci95'][1]:+.1f}]" if "ci95" in c else ""
    return (f"{100 * c['difference']:+.1f} pts{ci} (only A {c['only_a']}, only B {c['only_b']}, n {c['n']}; "
            f"p = {c['p']:.3g})")


def _claims_md(cl: dict[str, Any]) -> list[str]:
    a = cl["di2_beats_rgb_rf"]
    r = cl["depth_removal"]
    b = cl["di2_beats_distillation_and_dropout"]
    lines = ["| claim of the paper | measured here | verdict |", "|---|---|---|",
             f"| {a['claim']} | DI² − RGB-RF = {_effect(a if 'p' in a else None)} | **{a['verdict']}** |",
             f"| {r['claim']} | Ours* − DI² (RGB) = {_effect(r['di2_drop'])}; RGB-D-RF with − without depth = "
             f"{_effect(r['rgbd_rf_drop'])} | **{r['verdict']}** |"]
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
        done = "; ".join(f"{named[k]} = {_effect(c)}" for k, c in ab["steps"].items()) or "not run"
        lines.append(f"| {ab['claim']} | {done} | **{ab['verdict']}** |")
    per = "; ".join(f"vs {PAPER_NAMES[v]} {_effect(c)}" for v, c in b["per_baseline"].items()) or "not run"
    lines.append(f"| {b['claim']} | {per} | **{b['verdict']}** |")
    return lines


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
        *_claims_md(cl),
        "",
        f"Tests: exact McNemar on the paired trials (same task, same initial state), two-sided, α = {ALPHA}.",
        "",
        "## Table II — RGB-only input",
        "",
        *_table_rgb(rgb, suites, ["rgb", "rgbd", "data_aug", "mm_prompt", "cmkd", "crd", "di2"]),
        "",
        "## Table I — RGB-D input",
        "",
        "| method | " + " | ".join(suites) + " | all trials | paper avg |",
        "|---|" + "---|" * (len(suites) + 2),
    ]
    for v in ("rgbd", "data_aug", "mm_prompt", "ours*"):
        if v in rgbd:
            per = rgbd[v].per_suite()
            name = "Ours* (DI² with real depth)" if v == "ours*" else PAPER_NAMES[v]
            L.append(f"| {name} | " + " | ".join(rate_cell(per.get(s)) for s in suites)
                     + f" | {rate_cell(rgbd[v].overall())} | {PAPER_RGBD[v]:.2f} |")
    L += ["", "## Table III — ablation (RGB-only input)", "",
          "| ours | " + " | ".join(suites) + " | all trials | paper row | paper avg |",
          "|---|" + "---|" * (len(suites) + 3)]
    for v, (pav, prow) in PAPER_ABLATION.items():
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
    patterns = ("*.png", "report.md", "claims.json", "reproduce.yaml", "timing.json", "machine.json",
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
