"""The published study's headline (DI² − RGB-RF, pooled over its seeds) as a small file shipped in the package
(``di2_trl/assets/study_headline.json``), so that a short run such as the quickstart can set its own few trials
beside it. Written by ``python -m di2_trl.study.republish ... --headline PATH`` from the study's ``claims.json``."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from di2_trl.evaluation.stats import PairedComparison, mcnemar_exact, wilson_interval
from di2_trl.io import atomic_write_json, read_json

HEADLINE_FILE = Path(__file__).resolve().parent.parent / "assets" / "study_headline.json"
FORMAT = "di2-study-headline/1"
_FIELDS = ("claim", "a", "b", "difference", "ci95", "n", "seeds", "verdict")


def headline_of(claims: dict[str, Any], protocol: str, policy_sha256: str | None = None) -> dict[str, Any]:
    """The headline record of a pooled ``claims.json`` (its ``di2_beats_rgb_rf``); ``protocol``: one line saying
    what was run (tasks, trials, seeds), for the reader of the short run; ``policy_sha256``: the weights of the
    pre-trained policy the study fine-tuned from (its ``init_policy.json``), so a short run from another one
    can say so."""
    c = claims.get("di2_beats_rgb_rf")
    if not isinstance(c, dict) or any(k not in c for k in _FIELDS):
        raise ValueError(f"claims: 'di2_beats_rgb_rf' missing or without {list(_FIELDS)}; not a pooled study's "
                         "claims.json")
    rec = {"format": FORMAT, **{k: c[k] for k in _FIELDS}, "protocol": protocol, "page": "docs/RESULTS.md"}
    return rec | ({"policy_sha256": policy_sha256} if policy_sha256 else {})


def write_headline(claims: dict[str, Any], protocol: str, path: str | Path = HEADLINE_FILE,
                   policy_sha256: str | None = None) -> Path:
    path = Path(path)
    atomic_write_json(path, headline_of(claims, protocol, policy_sha256))
    return path


def read_headline(path: str | Path = HEADLINE_FILE) -> dict[str, Any]:
    rec = read_json(Path(path), "the published study's headline")
    if not isinstance(rec, dict) or rec.get("format") != FORMAT or any(k not in rec for k in _FIELDS):
        raise ValueError(f"{path}: not a {FORMAT} record (rewrite it with `python -m di2_trl.study.republish "
                         "docs/results docs/RESULTS.md --headline PATH`)")
    return rec


def smallest_significant_split(n: int, alpha: float = 0.05) -> int | None:
    """The fewest discordant pairs, all won by one method, that the exact McNemar test calls significant at
    ``alpha`` among ``n`` paired trials (None: no split of n pairs can be)."""
    return next((d for d in range(1, n + 1) if mcnemar_exact(d, 0) < alpha), None)


def what_trials_show(pair: PairedComparison, a: str, b: str, headline: dict[str, Any],
                     policy_sha256: str | None = None) -> str:
    """Two Markdown lines: what ``pair`` (``a`` against ``b`` on the short run's paired trials) can show, and the
    published study's pooled DI² − RGB-RF (the only claim the headline file holds) beside it. ``policy_sha256``:
    the weights the short run fine-tuned from; where the study started from other ones, the line says so."""
    n = pair.n
    d = smallest_significant_split(n)
    lo, hi = wilson_interval(n // 2, n) if n else (0.0, 1.0)
    need = (f"a gap is significant only if one method wins at least {d} discordant trials and loses none" if d
            else "no gap can be significant")
    line1 = (f"**What {n} paired trials can show:** here {a} − {b} = {100 * pair.difference:+.0f} pts "
             f"({pair.only_a} vs {pair.only_b} discordant, exact McNemar p = {pair.p_value:.2g}); at n = {n} {need}, "
             f"and a rate's 95 % interval is up to ±{50 * (hi - lo):.0f} pts wide.")
    ci = headline["ci95"]
    if not all(math.isfinite(float(x)) for x in (headline["a"], headline["b"], headline["difference"], *ci)):
        raise ValueError(f"the study headline has non-finite numbers: {headline}")
    study_policy = headline.get("policy_sha256")
    other = (f"; another pre-trained policy: its weights `{study_policy[:8]}…`, this run's `{policy_sha256[:8]}…`"
             if study_policy and policy_sha256 and study_policy != policy_sha256 else "")
    line2 = (f"**What they cannot:** which method is better. The study ({headline['protocol']}{other}; "
             f"{headline['page']}) measured DI² {100 * headline['a']:.1f} % against RGB-RF "
             f"{100 * headline['b']:.1f} %, "
             f"{100 * headline['difference']:+.1f} pts, 95 % CI [{100 * ci[0]:+.1f}, {100 * ci[1]:+.1f}], over "
             f"{headline['n']} pairs at {headline['seeds']} seeds: *{headline['verdict']}*.")
    return line1 + "\n" + line2
