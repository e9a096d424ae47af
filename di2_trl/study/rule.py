"""The verdict rule, written once (every claim of every report is decided by :func:`verdict`), and the pairing of
two evaluations' trials (refused unless they ran the same ones): the bottom of the study's reports."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from di2_trl.evaluation.report import PAPER_NAMES
from di2_trl.evaluation.results import EvalResults
from di2_trl.policies import VARIANTS

ALPHA = 0.05
OURS_STAR = "ours*"  # the RGB-D table's key of DI² with real depth


def label(method: str) -> str:
    """A table's name of ``method`` (``"ours*"``: DI² with real depth), from its VARIANTS entry."""
    return VARIANTS["di2"].rgbd_label if method == OURS_STAR else PAPER_NAMES.get(method, method)


def same_trials(a: EvalResults, b: EvalResults, what_a: str, what_b: str) -> None:
    """Refuse to pair two evaluations that did not run the same trials (another trial count, other tasks or
    states): a paired table over their intersection would silently mix them."""
    ta, tb = set(a.trials()), set(b.trials())
    if ta != tb:
        raise ValueError(f"{what_a} ({a.name}: {len(ta)} trials, {a.meta.get('trials', '?')} per task) and "
                         f"{what_b} ({b.name}: {len(tb)} trials, {b.meta.get('trials', '?')} per task) were "
                         "evaluated on different trials; a claim pairs only methods evaluated on the same "
                         "initial states at the same trial count (evaluate them again at one count)")


def _only(trials: dict[tuple[str, int], bool], states: Sequence[int] | None) -> dict[tuple[str, int], bool]:
    return trials if states is None else {k: v for k, v in trials.items() if k[1] in states}


HOLDS, SAME_DIRECTION, NOT_SHOWN, REVERSED = "holds", "same direction, not significant", "not shown", \
    "reversed (significant)"
EQUIVALENCE_MARGIN = 0.05  # the default margin of the "loses little" claims (ReproduceConfig.equivalence_margin)


def verdict(c: dict[str, Any], alpha: float = ALPHA) -> str:
    """The rule for a claim "A beats B" (``c``: ``difference``, the trial-level ``p``, the crossed ``ci95``):
    holds: A − B > 0, p < alpha and the CI's lower end > 0; same direction, not significant: A − B > 0
    otherwise; reversed (significant): A − B < 0, p < alpha and the CI's upper end < 0; not shown: the rest
    (A − B ≤ 0). A comparison without a CI (the action-error sign tests) is decided by p alone."""
    diff, p, ci = c["difference"], c["p"], c.get("ci95")
    if diff > 0:
        return HOLDS if p < alpha and (ci is None or ci[0] > 0) else SAME_DIRECTION
    if diff < 0 and p < alpha and (ci is None or ci[1] < 0):
        return REVERSED
    return NOT_SHOWN


def _lookup(tables: dict[str, dict[str, Any]], key: str) -> Any:
    """``"rgb:di2"`` / ``"rgbd:ours*"``: that input's result of that method, or None."""
    modality, method = key.split(":", 1)
    return tables[modality].get(method)


NOT_MEASURED = "not measured"


def shared_trials(a: dict[tuple[str, int], bool], b: dict[tuple[str, int], bool]
                  ) -> tuple[dict[tuple[str, int], bool], dict[tuple[str, int], bool]]:
    """A claim that explicitly asks for it (the study's ``cross_group: shared``): both sides on the trials both
    ran (a headline method's 50 states against another's first 20)."""
    both = set(a) & set(b)
    if not both:
        raise ValueError("shared trials: the two evaluations ran no trial in common")
    return {k: a[k] for k in both}, {k: b[k] for k in both}
