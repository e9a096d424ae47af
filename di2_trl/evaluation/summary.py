"""``results.md``: one evaluation run as tables people can read (per task, per suite, overall)."""

from __future__ import annotations

from di2_trl.evaluation.results import DIVERGED, FAILURES, EvalResults, nonfinite_episodes
from di2_trl.evaluation.stats import Rate


def _row(name: str, r: Rate, extra: str = "") -> str:
    lo, hi = r.ci95
    return f"| {name} | {r.successes}/{r.trials} | {100 * r.rate:.1f} | [{100 * lo:.1f}, {100 * hi:.1f}] |{extra}"


def results_markdown(res: EvalResults) -> str:
    from di2_trl.evaluation.report import label_of

    meta = res.meta
    steps: dict[str, list[int]] = {}
    for ep in res.episodes:
        steps.setdefault(ep.task, []).append(ep.steps)
    lines = [
        f"# Evaluation — {label_of(res)}",
        "",
        f"- checkpoint: `{res.checkpoint}` (variant `{res.variant}`)",
        f"- input: **{res.modality}**" + (f", depth noise severity {res.depth_noise:g}" if res.depth_noise else ""),
        f"- trials per task: {meta.get('trials', '?')} fixed evaluation initial states; deterministic policy",
        f"- episodes: {len(res.episodes)}" + ("" if meta.get("complete", True) else " (**incomplete run**: rerun "
                                                                                     "the same command to resume)"),
        "",
        "## Per task",
        "",
        "| task | successes | success % | Wilson 95% | mean steps |",
        "|---|---|---|---|---|",
    ]
    for task, r in res.per_task().items():
        s = steps.get(task, [])
        lines.append(_row(task, r, f" {sum(s) / len(s):.1f} |" if s else " – |"))
    lines += ["", "## Per suite", "", "| suite | successes | success % | Wilson 95% |", "|---|---|---|---|"]
    for suite, r in res.per_suite().items():
        lines.append(_row(suite, r))
    if res.episodes:
        lines.append(_row("**all**", res.overall()))
    lines += failures_markdown(res)
    lines += ["", "Success % with the Wilson score 95% interval (exact at 0 % and 100 %).", ""]
    return "\n".join(lines)


def failures_markdown(res: EvalResults) -> list[str]:
    """The failed episodes per task and reason (step limit, physics divergence, non-finite action)."""
    if not res.episodes:
        return []
    lines = ["", "## Failures", "", "| task | " + " | ".join(FAILURES) + " |", "|---|" + "---|" * len(FAILURES)]
    for task, counts in res.failures_per_task().items():
        lines.append(f"| {task} | " + " | ".join(str(counts[r]) for r in FAILURES) + " |")
    total = res.failures()
    lines.append("| **all** | " + " | ".join(str(total[r]) for r in FAILURES) + " |")
    if total[DIVERGED]:
        lines += ["", f"{total[DIVERGED]} episode(s) ended early because the physics diverged (counted as failures)."]
    bad = nonfinite_episodes(res)
    if bad:
        lines += ["", f"**{len(bad)} episode(s) ended on a non-finite (NaN/inf) action** of the policy "
                      f"`{res.checkpoint}` (counted as failures): " + ", ".join(bad) + "."]
    return lines
