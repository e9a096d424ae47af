from __future__ import annotations

import argparse

HELP = "Build the paper's tables (RGB-D input, RGB-only input, ablation) and bar charts from eval runs."


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("runs", nargs="+", help="eval run directories (each holding results.json)")
    p.add_argument("--out", required=True, help="Markdown file to write; PNG charts are written beside it")


def run(args: argparse.Namespace) -> int:
    from di2_trl.evaluation.report import build_report
    from di2_trl.evaluation.results import EvalResults

    out = build_report([EvalResults.load(r) for r in args.runs], args.out)
    print(f"wrote {out}")
    return 0
