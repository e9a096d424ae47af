"""A published study's reports rebuilt from its stored files alone (nothing trained or evaluated): each seed's
``claims.json`` and ``RESULTS.md`` and the pooled ones at the top, under the current statistics and verdict rule
(:mod:`di2_trl.study.report`), then the page (``docs/RESULTS.md``) with its links re-rooted as
:func:`~di2_trl.study.report.publish` writes them.

    python -m di2_trl.study.republish docs/results docs/RESULTS.md [HEADER_MD]
        [--headline di2_trl/assets/study_headline.json]

Reads, per seed ``seed<k>/``: ``reproduce.yaml``, ``eval/{rgb,rgbd}/<method>/results.json``,
``analysis/actions/action_error.json`` and ``analysis/closed_loop/closed_loop.json`` (where present),
``timing.json`` and ``machine.json`` (the machine that ran the study, not this one); at the top
``reproduce.yaml``, ``timing.json`` and ``machine.json`` (else seed 0's). Each seed's ``report.md`` and figures
are left as they are (their tables do not depend on the verdict rule).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import Any

from di2_trl.config import load_yaml
from di2_trl.evaluation.results import EvalResults
from di2_trl.io import atomic_write_json, atomic_write_text, read_json
from di2_trl.study.config import INIT_POLICY, ReproduceConfig, confirmatory_states
from di2_trl.study.headline import write_headline
from di2_trl.study.report import results_markdown, study_claims
from di2_trl.study.seeds_report import pooled_claims, seeds_markdown

CLAIM_KEYS = ("di2_beats_rgb_rf", "depth_removal", "codebook_lowers_action_error",
              "codebook_lowers_closed_loop_action_error", "each_component_adds_success",
              "di2_beats_distillation_and_dropout")


def _need(path: Path, what: str) -> Any:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing ({what}); the study's reports cannot be rebuilt without it")
    return read_json(path, what)


def load_seed(seed_dir: Path) -> tuple[ReproduceConfig, list[EvalResults], dict[str, Any]]:
    """One seed's config, evaluations and action-error analyses, read from its published files."""
    cfg_path = seed_dir / "reproduce.yaml"
    if not cfg_path.is_file():
        raise FileNotFoundError(f"{cfg_path}: missing (the seed's config)")
    cfg = load_yaml(ReproduceConfig, cfg_path)
    files = sorted(seed_dir.glob("eval/*/*/results.json"))
    if not files:
        raise FileNotFoundError(f"{seed_dir / 'eval'}: no results.json (no evaluation to report)")
    results = [EvalResults.load(f) for f in files]
    an = seed_dir / "analysis"
    analyses: dict[str, Any] = {"budget_probes": []}
    for key, rel, what in (("actions", "actions/action_error.json", "action error"),
                           ("closed_loop", "closed_loop/closed_loop.json", "closed-loop action error")):
        analyses[key] = read_json(an / rel, what) if (an / rel).is_file() else {}
    return cfg, results, analyses


def rebuild(results_dir: str | Path) -> Path:
    """Rewrite every seed's ``claims.json`` / ``RESULTS.md`` and the top ones from the stored files; returns
    the top ``RESULTS.md``."""
    root = Path(results_dir)
    top = load_yaml(ReproduceConfig, root / "reproduce.yaml") if (root / "reproduce.yaml").is_file() else None
    seed_dirs = sorted((d for d in root.glob("seed*") if d.is_dir()), key=lambda d: int(d.name[4:]))
    if not seed_dirs:  # a one-seed study: the directory is the seed
        seed_dirs = [root]
    loaded = [load_seed(d) for d in seed_dirs]
    for d, (cfg, results, ana) in zip(seed_dirs, loaded, strict=True):
        cl = study_claims(results, ana, cfg.equivalence_margin, confirmatory_states(cfg),
                          cfg.cross_group == "shared")
        atomic_write_json(d / "claims.json", cl)
        text = results_markdown(cfg, results, ana, cl, _need(d / "timing.json", "timing"),
                                _need(d / "machine.json", "machine"), d)
        atomic_write_text(d / "RESULTS.md", text)
    if seed_dirs == [root]:
        return root / "RESULTS.md"
    if top is None:
        raise FileNotFoundError(f"{root / 'reproduce.yaml'}: missing (the several-seed study's config)")
    cl = pooled_claims([r for _, r, _ in loaded], [a for _, _, a in loaded], top.equivalence_margin,
                       confirmatory_states(top), top.cross_group == "shared")
    atomic_write_json(root / "claims.json", cl)
    machine = _need(root / "machine.json" if (root / "machine.json").is_file() else seed_dirs[0] / "machine.json",
                    "machine")
    text = seeds_markdown(top, [c.seed for c, _, _ in loaded], [r for _, r, _ in loaded], cl,
                          [_need(d / "timing.json", "timing") for d in seed_dirs],
                          _need(root / "timing.json", "timing"), machine)
    atomic_write_text(root / "RESULTS.md", text)
    return root / "RESULTS.md"


def verdict_changes(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """A Markdown table of each claim's verdict before (``old``: a claims.json) and now (``new``)."""
    lines = ["| claim | verdict before | verdict now |", "|---|---|---|"]
    for key in CLAIM_KEYS:
        if key in old or key in new:
            o, n = old.get(key, {}), new.get(key, {})
            lines.append(f"| {n.get('claim', o.get('claim', key))} | {o.get('verdict', '–')} | "
                         f"**{n.get('verdict', '–')}** |")
    return lines


def republish(results_dir: str | Path, dest_md: str | Path, header: str = "") -> Path:
    """Rebuild the reports in ``results_dir`` (the published ``docs/results``) and write ``dest_md`` from the
    top ``RESULTS.md``, its links re-rooted at ``results_dir`` and ``header`` (Markdown) under its title."""
    root, dest_md = Path(results_dir), Path(dest_md)
    had_top = (root / "RESULTS.md").is_file()
    src = rebuild(root)
    rel = Path(root.resolve()).relative_to(dest_md.parent.resolve()).as_posix()
    text = re.sub(r"\]\((?!https?:|#)([^)]+)\)", lambda m: f"]({rel}/{m.group(1)})", src.read_text())
    if not had_top and src == root / "RESULTS.md":
        src.unlink()  # publish() keeps the page only at dest_md; the published files stay as they were
    if header:
        title, _, body = text.partition("\n")
        text = f"{title}\n\n{header.strip()}\n{body}"
    atomic_write_text(dest_md, text)
    return dest_md


def protocol_line(cfg: ReproduceConfig, seeds: int) -> str:
    """What a study ran, in one line (for the headline file)."""
    return (f"{len(cfg.tasks)} tasks × {cfg.headline_trials or cfg.trials} initial states × {seeds} seeds, "
            f"{cfg.demos} demonstrations per task, fine-tuned from `{cfg.init_from}`")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m di2_trl.study.republish", description=__doc__.split("\n\n")[0])
    p.add_argument("results_dir")
    p.add_argument("dest_md")
    p.add_argument("header_md", nargs="?", help="Markdown put under the page's title")
    p.add_argument("--headline", metavar="PATH", help="also write the pooled DI² − RGB-RF headline there "
                   "(the package's copy: di2_trl/assets/study_headline.json, which the quickstart cites)")
    args = p.parse_args(argv)
    republish(args.results_dir, args.dest_md, Path(args.header_md).read_text() if args.header_md else "")
    if args.headline:
        root = Path(args.results_dir)
        cfg = load_yaml(ReproduceConfig, root / "reproduce.yaml")
        seeds = sum(1 for d in root.glob("seed*") if d.is_dir()) or 1
        policy = root / INIT_POLICY  # absent in a study older than the file: the headline then names no weights
        sha = read_json(policy, "the study's pre-trained policy").get("weights_sha256") if policy.is_file() else None
        write_headline(read_json(root / "claims.json", "the pooled claims"), protocol_line(cfg, seeds), args.headline,
                       policy_sha256=sha)
    return 0


if __name__ == "__main__":
    sys.exit(main())
