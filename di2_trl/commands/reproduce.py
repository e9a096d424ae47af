"""``di2 reproduce --scale small|paper [key=value ...]``: the paper's study (``recipes/reproduce.py``)."""

from __future__ import annotations

import argparse

HELP = "reproduce the paper's experiments on the project's suites (resumable: rerun the same command)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scale", choices=("small", "paper"), default="small",
                   help="small: a few tasks, runs here in under 90 min; paper: the full protocol")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.add_argument("--publish", default=None, metavar="FILE.md",
                   help="after the study, write FILE.md from its RESULTS.md, with the figures and result files "
                        "copied into results/ beside it (e.g. docs/RESULTS.md)")
    p.add_argument("--notes", default=None, metavar="NOTES.md", help="Markdown appended to the published file")
    p.add_argument("--probe-budget", type=int, default=0, metavar="K",
                   help="after the study: DI² and RGB-RF again with K times every step budget (probe.json)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. trials=30")


def run(args: argparse.Namespace) -> int:
    import json

    from di2_trl.evaluation.study_report import publish
    from di2_trl.recipes.reproduce import load_config
    from di2_trl.recipes.reproduce import run as run_study

    cfg = load_config(args.scale, list(args.overrides))
    if args.print_config:
        print(json.dumps(cfg.to_dict(), indent=2))
        return 0
    path = run_study(cfg, progress=not args.no_progress, log=print, probe_budget=args.probe_budget)
    print(f"wrote {path}")
    if args.publish:
        print(f"published {publish(cfg.out_dir, args.publish, args.notes)}")
    return 0
