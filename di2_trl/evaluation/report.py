"""The paper's tables from evaluation results: RGB-D input (Table I), RGB-only input (Table II) and the
ablation (Table III), with Wilson intervals, paired exact McNemar tests and a bar chart."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path

from di2_trl.evaluation.results import EvalResults, nonfinite_episodes
from di2_trl.evaluation.stats import Rate, paired
from di2_trl.io import atomic_write_text
from di2_trl.media import save_figure
from di2_trl.policies import VARIANTS

# the methods' names and Table III's rows are facts of their VARIANTS entries (di2_trl.policies)
PAPER_NAMES: dict[str, str] = {v: spec.label for v, spec in VARIANTS.items()}
METHOD_ORDER = list(PAPER_NAMES)
ABLATION = tuple(v for v, spec in VARIANTS.items() if "III" in spec.tables)  # Table III's rows (and our extra one)
# an evaluation of a checkpoint that pre-training wrote (the shipped policy, zero-shot): not the fine-tuned RGB-RF
PRETRAINED = "pre-trained RGB (zero-shot)"
PRETRAINED_DIR = ("assets", "pretrained_rgb")  # where the shipped pre-trained policy lives (older results)
SUITE_ORDER = ("object", "spatial", "long", "goal")
TITLE = "# DI² evaluation report"  # the first line: how `di2 report --overwrite` knows a report of its own


def is_pretrained(res: EvalResults) -> bool:
    """An evaluation of the pre-trained policy: its checkpoint was written by stage ``pretrain`` (``meta.stage``;
    results written before it was recorded: the shipped policy's directory)."""
    stage = res.meta.get("stage")
    return stage == "pretrain" if stage else Path(res.checkpoint).parts[-2:] == PRETRAINED_DIR


def label_of(res: EvalResults) -> str:
    if res.label:
        return res.label
    return PRETRAINED if is_pretrained(res) else PAPER_NAMES.get(res.variant, res.variant)


def _sort(results: Sequence[EvalResults]) -> list[EvalResults]:
    rank = {v: i for i, v in enumerate(METHOD_ORDER)}
    # the pre-trained policy first: the starting point every fine-tuning is compared with
    return sorted(results, key=lambda r: (-1 if is_pretrained(r) else rank.get(r.variant, len(rank)), label_of(r)))


def suites_of(results: Sequence[EvalResults]) -> list[str]:
    """The suites the results cover, the paper's first (``SUITE_ORDER``), then any other alphabetically."""
    present = {s for r in results for s in r.per_suite()}
    return [s for s in SUITE_ORDER if s in present] + sorted(present - set(SUITE_ORDER))


def rate_cell(rate: Rate | None) -> str:
    """``"20.0 (4/20) [8, 42]"``: success %, successes / trials and the Wilson 95 % interval in %."""
    if rate is None or rate.trials == 0:
        return "–"
    lo, hi = rate.ci95
    return f"{100 * rate.rate:.1f} ({rate.successes}/{rate.trials}) [{100 * lo:.0f}, {100 * hi:.0f}]"


def percent_cell(rate: Rate) -> str:
    """``"57% (8/14) [33, 79]"``: success %, successes / trials and the Wilson 95 % interval in %."""
    k, n = rate.successes, rate.trials
    if not n:
        return "-"
    lo, hi = rate.ci95
    return f"{100.0 * k / n:.0f}% ({k}/{n}) [{100 * lo:.0f}, {100 * hi:.0f}]"


def success_table(results: Mapping[str, EvalResults], tasks: Sequence[str]) -> str:
    """A row per named result (e.g. the quickstart's methods): overall and per-task success."""
    short = [t.split("/", 1)[1] for t in tasks]
    head = "| method | overall: success % (k/n) [Wilson 95%] | " + " | ".join(short) + " |"
    lines = [head, "|---|---|" + "---|" * len(tasks)]
    for name, res in results.items():
        per = res.per_task()
        cells = [percent_cell(per[t]) if t in per else "-" for t in tasks]
        lines.append(f"| {name} | {percent_cell(res.overall())} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _matches(res: EvalResults, method: str) -> bool:
    return method in (res.variant, label_of(res))


def find_reference(results: Sequence[EvalResults], method: str) -> EvalResults | None:
    """The result ``method`` names among ``results`` (a variant name, e.g. ``di2``, or a method's label, e.g.
    ``RGB-RF``); a label wins over a variant; a variant with several results is an error naming them."""
    by_label = [r for r in results if label_of(r) == method]
    found = by_label or [r for r in results if r.variant == method]
    if len(found) > 1:
        names = ", ".join(f"'{label_of(r)}' ({r.name})" for r in found)
        raise ValueError(f"reference '{method}' names {len(found)} runs of one input: {names}; pass one of their "
                         "labels instead")
    return found[0] if found else None


def table(results: Sequence[EvalResults], title: str, reference: str = "di2") -> str:
    """One Markdown table: a row per method, a column per suite, the mean of the suite rates, and the
    paired difference to ``reference`` (a variant or a label, :func:`find_reference`) over the trials both
    evaluated (exact McNemar p)."""
    results = _sort(results)
    suites = suites_of(results)
    ref = find_reference(results, reference)
    head = ["method", *suites, "avg (suite mean)", "all trials",
            f"Δ vs {label_of(ref) if ref is not None else PAPER_NAMES.get(reference, reference)}"]
    lines = [f"### {title}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for res in results:
        per_suite = res.per_suite()
        rates = [per_suite[s].rate for s in suites if s in per_suite]
        avg = f"{100 * sum(rates) / len(rates):.2f}" if rates else "–"
        if ref is None or res is ref:
            delta = "–"
        else:
            cmp = paired(res.trials(), ref.trials())
            delta = f"{100 * cmp.difference:+.1f} (p={cmp.p_value:.3g}, n={cmp.n})" if cmp.n else "no shared trials"
        row = [label_of(res), *(rate_cell(per_suite.get(s)) for s in suites), avg, rate_cell(res.overall()), delta]
        lines.append("| " + " | ".join(row) + " |")
    missing = "" if ref is not None else f" ({PAPER_NAMES.get(reference, reference)} is not in this table)"
    lines += [
        "",
        "Cells: success % (successes/trials) [Wilson 95% interval]. Δ: paired difference in success rate on the",
        f"same initial states, two-sided exact McNemar test, n shared trials{missing}.",
        "",
    ]
    return "\n".join(lines)


def bar_figure(results: Sequence[EvalResults], title: str):  # noqa: ANN201 - matplotlib Figure
    """The bar chart of :func:`bar_chart` as a figure: a bar per method and suite with its Wilson interval,
    ``k/n`` over each bar, and a 0 % rate drawn as a thick line on the axis (a bar of height 0 is invisible)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    results = _sort(results)
    suites = suites_of(results)
    width = 0.8 / max(1, len(results))
    fig, ax = plt.subplots(figsize=(max(6, 1.6 * len(suites) + 2), 4.6))
    x = np.arange(len(suites))
    for i, res in enumerate(results):
        per_suite = res.per_suite()
        rates = [per_suite[s] if s in per_suite else Rate(0, 0) for s in suites]
        vals = np.array([100 * r.rate if r.trials else 0.0 for r in rates])
        lo = np.array([100 * r.ci95[0] if r.trials else 0.0 for r in rates])
        hi = np.array([100 * r.ci95[1] if r.trials else 0.0 for r in rates])
        pos = x + (i - (len(results) - 1) / 2) * width
        # clipped: the Wilson bound of a 100 % (or 0 %) rate may round a hair inside it, which matplotlib refuses
        err = np.clip([vals - lo, hi - vals], 0.0, None)
        bars = ax.bar(pos, vals, width, yerr=err, capsize=2, label=label_of(res))
        color = bars.patches[0].get_facecolor() if bars.patches else None
        for p, r, top in zip(pos, rates, hi, strict=True):
            if not r.trials:
                continue  # not evaluated on this suite: nothing to draw
            if r.successes == 0:
                ax.hlines(0.6, p - width / 2, p + width / 2, colors=[color], linewidth=2.5, gid="zero-rate")
            ax.text(p, top + 1.5, f"{r.successes}/{r.trials}", ha="center", va="bottom", fontsize=6, rotation=90)
    ax.set_xticks(x, suites)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 112)  # room for the k/n labels above a 100 % bar
    ax.set_title(title)
    # below the axes: above them it would hide the k/n labels of the highest bars
    ax.legend(fontsize=7, ncol=min(4, max(1, len(results))), loc="upper center", bbox_to_anchor=(0.5, -0.1))
    fig.tight_layout()
    return fig


def bar_chart(results: Sequence[EvalResults], path: str | Path, title: str) -> Path:
    return save_figure(bar_figure(results, title), path)


def protocol(res: EvalResults) -> dict[str, str]:
    """What a run's rates depend on besides the policy, as far as the run records it: its step limit and its
    initial states (trials per task, the first N of the fixed 50, and the env's placement of the objects)."""
    meta, out = res.meta, {}
    env = meta.get("env") if isinstance(meta.get("env"), dict) else None
    if "max_steps" in meta or env is not None:
        limit = meta.get("max_steps") or (env or {}).get("max_steps")
        out["step limits"] = f"{limit} steps" if limit else "each task's own"
    if env is not None and "trials" in meta:
        out["initial states"] = (f"the first {meta['trials']} per task, placement '{env.get('placement', 'layout')}' "
                                 f"(jitter {env.get('layout_jitter')} m, {env.get('layout_yaw_jitter')} rad)")
    return out


def check_comparable(results: Sequence[EvalResults]) -> None:
    """Refuse results run with different step limits or initial states (their rates do not compare),
    naming both runs and both settings; a setting a run does not record is not compared."""
    first: dict[str, tuple[EvalResults, str]] = {}
    for res in results:
        for what, value in protocol(res).items():
            other, seen = first.setdefault(what, (res, value))
            if value != seen:
                raise ValueError(f"{other.name} and {res.name} were evaluated with different {what}: {seen} against "
                                 f"{value}; their success rates do not compare — evaluate them alike "
                                 "(di2 eval --max-steps, --trials)")


def chart_paths(out_md: str | Path) -> list[Path]:
    """The bar charts :func:`build_report` writes beside ``out_md``."""
    out_md = Path(out_md)
    return [out_md.with_name(f"{out_md.stem}_{name}.png") for name in ("rgbd", "rgb")]


def first_states(results: Sequence[EvalResults]) -> tuple[list[EvalResults], int | None]:
    """The runs cut to the initial states every one of them ran (the first N per task, N the smallest trial count
    among them), and that N; None and the runs unchanged when they ran the same count. A study whose headline
    methods ran more states than the others (``cross_group: shared``) compares them all on the shared ones."""
    counts = {r.meta.get("trials") for r in results}
    if len(counts) < 2 or None in counts:
        return list(results), None
    n = min(counts)
    return [dataclasses.replace(r, episodes=[e for e in r.episodes if e.init_index < n], meta={**r.meta, "trials": n})
            for r in results], n


def build_report(results: Sequence[EvalResults], out_md: str | Path, *, reference: str | None = None,
                 note: str = "") -> Path:
    """Write the report Markdown and one bar chart PNG per input modality beside it. ``reference``: the
    method (a variant or a label) the "Δ vs" columns compare with; default: DI² (Ours* with RGB-D input).
    ``note``: a paragraph under the title (e.g. what the runs were cut to)."""
    out_md = Path(out_md)
    if not results:
        raise ValueError("no evaluation results given to the report")
    seen: dict[tuple[str, str, float], EvalResults] = {}
    for res in results:
        key = (label_of(res), res.modality, res.depth_noise)
        if key in seen:
            raise ValueError(f"two results for the same method and input: {seen[key].name} and {res.name} "
                             f"({key[0]}, {res.modality} input{f', depth noise {res.depth_noise:g}' * bool(key[2])}); "
                             "tell them apart with a label: di2 report ... --label RUN_DIR=NAME (or di2 eval --label)")
        seen[key] = res
    if reference is not None and not any(_matches(r, reference) for r in results):
        have = sorted({label_of(r) for r in results} | {r.variant for r in results})
        raise ValueError(f"reference '{reference}' is not among the runs (their methods: {', '.join(have)})")
    check_comparable(results)
    out_md.parent.mkdir(parents=True, exist_ok=True)
    clean = [r for r in results if r.depth_noise == 0.0]
    sections = [TITLE, "", *([note, ""] if note else [])]
    # an interrupted `di2 eval` leaves results marked incomplete: say so rather than compare silently
    partial = [r.checkpoint for r in results if r.meta.get("complete") is False]
    if partial:
        sections += ["**Incomplete evaluations** (rerun `di2 eval` to finish): " + ", ".join(sorted(partial)), ""]
    # a policy that emitted NaN/inf actions: its failures are a numerical fault, not the method's skill
    nonfinite = [(r, nonfinite_episodes(r)) for r in results]
    nonfinite = [(r, eps) for r, eps in nonfinite if eps]
    if nonfinite:
        sections += ["**Non-finite actions** (episodes that ended on a NaN/inf action of the policy, counted as "
                     "failures):", ""]
        sections += [f"- `{r.checkpoint}` ({label_of(r)}, {r.modality}): {len(eps)} episode(s) — {', '.join(eps)}"
                     for r, eps in sorted(nonfinite, key=lambda x: x[0].checkpoint)]
        sections.append("")
    for modality, title, name in (
        ("rgbd", "Table I — RGB-D input", "rgbd"),
        ("rgb", "Table II — RGB-only input", "rgb"),
    ):
        group = [r for r in clean if r.modality == modality]
        if not group:
            continue
        # with RGB-D input the default reference is Ours*: a di2_gt run, or the DI² checkpoint fed real depth
        ref = reference or ("di2_gt" if modality == "rgbd" and any(r.variant == "di2_gt" for r in group) else "di2")
        sections.append(table(group, title, reference=ref))
        png = bar_chart(group, out_md.with_name(f"{out_md.stem}_{name}.png"), title)
        sections += [f"![{title}]({png.name})", ""]
    ablation = [r for r in clean if r.modality == "rgb" and r.variant in ABLATION]
    if len(ablation) > 1:
        ref = reference if reference is not None and any(_matches(r, reference) for r in ablation) else "di2"
        sections.append(table(ablation, "Table III — ablation (RGB-only input)", reference=ref))
    sections.append("Sources: " + ", ".join(sorted({r.checkpoint for r in results})))
    atomic_write_text(out_md, "\n".join(sections) + "\n")
    return out_md
