"""Robustness to depth-sensor noise: success rate against the severity of the depth-noise transform.

Methods that read depth (``rgbd``, ``di2_gt``, … with ``--modality rgbd``) are evaluated once per
severity; an RGB-only evaluation (``di2``) does not depend on the depth sensor by construction and is
drawn as a flat line (with its interval band) across the severities.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from di2_trl.evaluation.report import label_of, rate_cell
from di2_trl.evaluation.results import EvalResults
from di2_trl.io import atomic_write_json, atomic_write_text
from di2_trl.media import save_figure


def _series(results: Sequence[EvalResults]) -> dict[str, list[tuple[float, Any]]]:
    series: dict[str, list[tuple[float, Any]]] = {}
    for r in results:
        name = f"{label_of(r)} ({r.modality})"
        series.setdefault(name, []).append((r.depth_noise, r.overall()))
    for name, pts in series.items():
        sev = [s for s, _ in pts]
        if len(set(sev)) != len(sev):
            raise ValueError(f"two evaluations of {name} at the same depth-noise severity: {sorted(sev)}")
        pts.sort(key=lambda p: p[0])
    return series


def robustness(results: Sequence[EvalResults], out_dir: str | Path) -> dict[str, Any]:
    """Write ``noise.png``, ``noise.json`` and ``noise.md`` into ``out_dir`` from evaluation results."""
    if not results:
        raise ValueError("no evaluation results given to the robustness analysis")
    tasks = {tuple(sorted({e.task for e in r.episodes})) for r in results}
    if len(tasks) > 1:
        raise ValueError("the evaluations cover different task sets; compare runs of the same tasks")
    series = _series(results)
    severities = sorted({r.depth_noise for r in results if r.modality == "rgbd"} | {0.0})
    table = {name: [{"severity": s, **rate.to_dict()} for s, rate in pts] for name, pts in series.items()}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _plot(series, severities, {f"{label_of(r)} ({r.modality})": r.modality for r in results}, out / "noise.png")
    atomic_write_json(out / "noise.json", {"severities": severities, "series": table,
                                           "sources": sorted({r.checkpoint for r in results})})
    head = ["method", *(f"s={s:g}" for s in severities)]
    lines = ["# Robustness to depth-sensor noise", "", "Success % [Wilson 95%] against the severity of "
             "`di2_trl.data.noise.DepthNoise` (RGB-only methods do not read depth: one evaluation holds for "
             "every severity).", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, pts in series.items():
        by = dict(pts)
        flat = len(pts) == 1 and all(r.modality == "rgb" for r in results if f"{label_of(r)} ({r.modality})" == name)
        cells = [rate_cell(by.get(s) if not flat else pts[0][1]) for s in severities]
        lines.append("| " + " | ".join([name, *cells]) + " |")
    lines += ["", "![noise](noise.png)", ""]
    atomic_write_text(out / "noise.md", "\n".join(lines))
    return table


def _plot(series: Mapping[str, list[tuple[float, Any]]], severities: list[float], modality: Mapping[str, str],
          path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(6.5, 4))
    xs = np.array(severities)
    for name, pts in series.items():
        if modality[name] == "rgb":
            rate = pts[0][1]
            lo, hi = rate.ci95
            line = ax.plot(xs, np.full_like(xs, 100 * rate.rate), "--", label=f"{name}: no depth input")[0]
            ax.fill_between(xs, 100 * lo, 100 * hi, color=line.get_color(), alpha=0.12)
            continue
        s = np.array([p[0] for p in pts])
        v = np.array([100 * p[1].rate for p in pts])
        lo = np.array([100 * p[1].ci95[0] for p in pts])
        hi = np.array([100 * p[1].ci95[1] for p in pts])
        ax.errorbar(s, v, yerr=[v - lo, hi - v], marker="o", capsize=3, label=name)
    ax.set_xlabel("depth-noise severity")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 100)
    ax.set_title("Robustness to depth-sensor noise")
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)


# the methods the paper evaluates on RGB-D input; every other variant is evaluated on RGB alone
DEPTH_INPUT_VARIANTS = ("rgbd", "data_aug", "mm_prompt", "di2_gt")


def parse_checkpoint_spec(spec: str | Path) -> tuple[Path, str | None]:
    """``PATH`` or ``PATH@rgb`` / ``PATH@rgbd`` (the input modality to evaluate it with)."""
    text = str(spec)
    if "@" in text:
        path, _, modality = text.rpartition("@")
        if modality not in ("rgb", "rgbd"):
            raise ValueError(f"checkpoint spec {text!r}: modality after '@' must be 'rgb' or 'rgbd'")
        return Path(path), modality
    return Path(text), None


def noise_sweep(checkpoints: Sequence[str | Path], tasks: Sequence[str], severities: Sequence[float],
                out_dir: str | Path, cfg: Any, reuse: Mapping[str, str | Path] | None = None) -> dict[str, Any]:
    """Evaluate each checkpoint — on RGB-D at every severity (default for rgbd, data_aug, mm_prompt,
    di2_gt) or once on RGB alone (every other variant, e.g. di2) — into ``out_dir/<variant>_<name>/...``
    (each run resumable), then write the robustness plot. ``reuse``: for a spec of ``checkpoints``, the directory
    of its evaluation without depth noise (same tasks' states, seed and env), whose episodes stand for its
    severity-0 (or RGB) run (``EvalConfig.reuse_from``)."""
    from di2_trl.evaluation.loading import check_checkpoint
    from di2_trl.evaluation.runner import evaluate

    out = Path(out_dir)
    plans = []
    for spec in checkpoints:  # check every checkpoint before the first evaluation starts
        ck, modality = parse_checkpoint_spec(spec)
        variant = check_checkpoint(ck, modality or "rgb")["variant"]
        plans.append((ck, variant, modality or ("rgbd" if variant in DEPTH_INPUT_VARIANTS else "rgb")))
    if any(s < 0 for s in severities):
        raise ValueError(f"severities must be >= 0, got {list(severities)}")
    results = []
    for spec, (ck, variant, modality) in zip(checkpoints, plans, strict=True):
        name = f"{variant}_{ck.name}"
        earlier = [str(reuse[str(spec)])] if reuse and str(spec) in reuse else []
        if modality == "rgbd":
            for s in severities:
                c = cfg.replace(modality="rgbd", depth_noise=float(s), video=0, reuse_from=[] if s else earlier)
                results.append(evaluate(ck, tasks, out / name / f"rgbd_s{s:g}", c))
        else:
            c = cfg.replace(modality="rgb", depth_noise=0.0, video=0, reuse_from=earlier)
            results.append(evaluate(ck, tasks, out / name / "rgb", c))
    return robustness(results, out)
