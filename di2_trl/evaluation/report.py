"""The paper's tables from evaluation results: RGB-D input (Table I), RGB-only input (Table II) and the
ablation (Table III), with Wilson intervals, paired exact McNemar tests and a bar chart."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

from di2_trl.evaluation.results import EvalResults
from di2_trl.evaluation.stats import Rate, paired
from di2_trl.evaluation.summary import nonfinite_episodes
from di2_trl.io import atomic_write_text
from di2_trl.media import save_figure

PAPER_NAMES: dict[str, str] = {
    "rgb": "RGB-RF",
    "rgbd": "RGB-D-RF",
    "data_aug": "Data Aug",
    "mm_prompt": "MM Prompt",
    "cmkd": "CMKD",
    "crd": "CRD",
    "di2_gt": "Ours* (real depth)",
    "di2": "DI²",
    "di2_mlp_no_dac": "DI² w/o DCM, w/o DAC (MLP)",
    "di2_no_dac": "DI² w/o DAC (DCM only)",
    "di2_mlp": "DI² MLP + DAC (not in the paper)",
}
METHOD_ORDER = list(PAPER_NAMES)
ABLATION = ("di2_mlp_no_dac", "di2_no_dac", "di2", "di2_mlp")  # Table III, then the extra row
SUITE_ORDER = ("object", "spatial", "long", "goal")
TITLE = "# DI² evaluation report"  # the first line: how `di2 report --overwrite` knows a report of its own


def label_of(res: EvalResults) -> str:
    return res.label or PAPER_NAMES.get(res.variant, res.variant)


def _sort(results: Sequence[EvalResults]) -> list[EvalResults]:
    rank = {v: i for i, v in enumerate(METHOD_ORDER)}
    return sorted(results, key=lambda r: (rank.get(r.variant, len(rank)), label_of(r)))


def suites_of(results: Sequence[EvalResults]) -> list[str]:
    """The suites the results cover, the paper's first (``SUITE_ORDER``), then any other alphabetically."""
    present = {s for r in results for s in r.per_suite()}
    return [s for s in SUITE_ORDER if s in present] + sorted(present - set(SUITE_ORDER))


def rate_cell(rate: Rate | None) -> str:
    if rate is None or rate.trials == 0:
        return "–"
    lo, hi = rate.ci95
    return f"{100 * rate.rate:.1f} [{100 * lo:.0f}, {100 * hi:.0f}]"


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


def table(results: Sequence[EvalResults], title: str, reference: str = "di2") -> str:
    """One Markdown table: a row per method, a column per suite, the mean of the suite rates, and the
    paired difference to ``reference`` over the trials both evaluated (exact McNemar p)."""
    results = _sort(results)
    suites = suites_of(results)
    ref = next((r for r in results if r.variant == reference), None)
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
    lines += [
        "",
        "Cells: success % [Wilson 95% interval]. Δ: paired difference in success rate on the same",
        "initial states, two-sided exact McNemar test.",
        "",
    ]
    return "\n".join(lines)


def bar_chart(results: Sequence[EvalResults], path: str | Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    results = _sort(results)
    suites = suites_of(results)
    width = 0.8 / max(1, len(results))
    fig, ax = plt.subplots(figsize=(max(6, 1.6 * len(suites) + 2), 4))
    x = np.arange(len(suites))
    for i, res in enumerate(results):
        per_suite = res.per_suite()
        rates = [per_suite[s] if s in per_suite else Rate(0, 0) for s in suites]
        vals = np.array([100 * r.rate if r.trials else 0.0 for r in rates])
        lo = np.array([100 * r.ci95[0] if r.trials else 0.0 for r in rates])
        hi = np.array([100 * r.ci95[1] if r.trials else 0.0 for r in rates])
        ax.bar(
            x + (i - (len(results) - 1) / 2) * width,
            vals,
            width,
            yerr=[vals - lo, hi - vals],
            capsize=2,
            label=label_of(res),
        )
    ax.set_xticks(x, suites)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 100)
    ax.set_title(title)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return save_figure(fig, path)


def chart_paths(out_md: str | Path) -> list[Path]:
    """The bar charts :func:`build_report` writes beside ``out_md``."""
    out_md = Path(out_md)
    return [out_md.with_name(f"{out_md.stem}_{name}.png") for name in ("rgbd", "rgb")]


def build_report(results: Sequence[EvalResults], out_md: str | Path) -> Path:
    """Write the report Markdown and one bar chart PNG per input modality beside it."""
    out_md = Path(out_md)
    out_md.parent.mkdir(parents=True, exist_ok=True)
    if not results:
        raise ValueError("no evaluation results given to the report")
    seen: dict[tuple[str, str, float, str], str] = {}
    for res in results:
        key = (res.variant, res.modality, res.depth_noise, res.label)
        if key in seen:
            raise ValueError(f"two results for the same method and input: {seen[key]} and {res.checkpoint}")
        seen[key] = res.checkpoint
    clean = [r for r in results if r.depth_noise == 0.0]
    sections = [TITLE, ""]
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
        # with RGB-D input the reference is Ours*: a di2_gt run, or the DI² checkpoint fed real depth
        ref = "di2_gt" if modality == "rgbd" and any(r.variant == "di2_gt" for r in group) else "di2"
        sections.append(table(group, title, reference=ref))
        png = bar_chart(group, out_md.with_name(f"{out_md.stem}_{name}.png"), title)
        sections += [f"![{title}]({png.name})", ""]
    ablation = [r for r in clean if r.modality == "rgb" and r.variant in ABLATION]
    if len(ablation) > 1:
        sections.append(table(ablation, "Table III — ablation (RGB-only input)"))
    sections.append("Sources: " + ", ".join(sorted({r.checkpoint for r in results})))
    atomic_write_text(out_md, "\n".join(sections) + "\n")
    return out_md
