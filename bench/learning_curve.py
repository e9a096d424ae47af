"""Zero-shot success along a training run: one evaluation per checkpoint step, paired on the same trials.

    python bench/learning_curve.py STEP=EVAL_DIR [STEP=EVAL_DIR ...] [--out curve.md]

Each ``EVAL_DIR`` holds the ``results.json`` of ``di2 eval <run>/checkpoints/step_N ...`` (the same suite,
trials and initial states for every step). Prints, and writes to ``--out`` (Markdown, a JSON and a PNG
beside it): success with its Wilson interval per step, and each step against the first one as an exact
McNemar test over the shared trials; then the least-squares slope in points per 1,000 steps over the
last steps and the steps that slope would need to reach ``--target``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def parse_point(text: str) -> tuple[int, Path]:
    step, sep, path = text.partition("=")
    if not sep or not step.isdigit():
        raise argparse.ArgumentTypeError(f"{text!r}: expected STEP=EVAL_DIR, e.g. 6000=runs/eval_6k")
    return int(step), Path(path)


def slope_per_1k(points: list[tuple[int, float]]) -> float:
    n = len(points)
    mx = sum(s for s, _ in points) / n
    my = sum(r for _, r in points) / n
    var = sum((s - mx) ** 2 for s, _ in points)
    return 1000.0 * sum((s - mx) * (r - my) for s, r in points) / var


def main() -> None:
    from di2_trl.evaluation.results import EvalResults
    from di2_trl.evaluation.stats import paired

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("points", nargs="+", type=parse_point, metavar="STEP=EVAL_DIR")
    ap.add_argument("--target", type=float, default=60.0, help="success %% the extrapolation aims at")
    ap.add_argument("--fit-last", type=int, default=3, help="fit the slope over this many last steps")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    points = sorted(args.points)
    runs = [(s, EvalResults.load(p / "results.json")) for s, p in points]
    first_step, first = runs[0]
    for (step, res), (_, path) in zip(runs, points, strict=True):
        if set(res.trials()) != set(first.trials()):
            sys.exit(f"{path / 'results.json'}: step {step} was evaluated on other trials than step {first_step} "
                     "(the curve needs the same suite, trials and initial states at every step)")
    rows, curve = [], []
    for step, res in runs:
        rate = res.overall()
        lo, hi = rate.ci95
        cmp = paired(res.trials(), first.trials())
        vs = "—" if step == first_step else (f"{100 * cmp.difference:+.1f} pts (only this {cmp.only_a}, "
                                             f"only {first_step} {cmp.only_b}, p = {cmp.p_value:.3g})")
        rows.append(f"| {step:,} | {rate.successes}/{rate.trials} ({100 * rate.rate:.1f} %) "
                    f"| [{100 * lo:.1f}, {100 * hi:.1f}] % | {vs} |")
        curve.append({"step": step, "successes": rate.successes, "trials": rate.trials, "rate": rate.rate,
                      "ci95": [lo, hi], "vs_first": None if step == first_step else {
                          "difference": cmp.difference, "only_this": cmp.only_a, "only_first": cmp.only_b,
                          "p": cmp.p_value}})
    fit = [(c["step"], 100 * c["rate"]) for c in curve[-args.fit_last:]]
    slope = slope_per_1k(fit) if len(fit) >= 2 else float("nan")
    last_step, last_rate = fit[-1]
    need = (args.target - last_rate) / slope * 1000 if slope > 0 else float("inf")
    lines = [
        "| step | success | Wilson 95 % | against the first step (paired) |",
        "|---|---|---|---|",
        *rows,
        "",
        f"Slope over the last {len(fit)} steps: {slope:+.2f} points per 1,000 steps. At that rate "
        + (f"{args.target:.0f} % needs about {need:,.0f} more steps after {last_step:,} (a straight line; "
           "curves like this flatten, so it is a lower bound)." if slope > 0 else
           f"{args.target:.0f} % is not approached."),
    ]
    text = "\n".join(lines)
    print(text)
    if args.out is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
        args.out.with_suffix(".json").write_text(json.dumps(
            {"points": curve, "slope_pts_per_1k": slope, "fit_steps": [s for s, _ in fit],
             "target": args.target, "steps_to_target": need}, indent=2) + "\n")
        fig, ax = plt.subplots(figsize=(5, 3.2))
        xs = [c["step"] for c in curve]
        ax.errorbar(xs, [100 * c["rate"] for c in curve],
                    yerr=[[100 * (c["rate"] - c["ci95"][0]) for c in curve],
                          [100 * (c["ci95"][1] - c["rate"]) for c in curve]], marker="o", capsize=3)
        ax.axhline(args.target, color="grey", linestyle="--", linewidth=1)
        ax.set_xlabel("training steps")
        ax.set_ylabel("zero-shot success %")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(args.out.with_suffix(".png"), dpi=120)


if __name__ == "__main__":
    main()
