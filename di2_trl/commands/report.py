from __future__ import annotations

import argparse

HELP = "Build the paper's tables (RGB-D input, RGB-only input, ablation) and bar charts from eval runs."


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("runs", nargs="+", help="eval run directories (each holding results.json)")
    p.add_argument("--out", required=True, help="Markdown file to write (new, or a report with --overwrite); "
                                                "PNG charts are written beside it")
    p.add_argument("--overwrite", action="store_true", help="replace a report that `di2 report` wrote there")


def run(args: argparse.Namespace) -> int:
    from di2_trl.evaluation.report import TITLE, build_report, chart_paths
    from di2_trl.evaluation.results import EvalResults
    from di2_trl.outfile import check_output_file, starts_with

    check_output_file(args.out, kind="report", is_own=starts_with(TITLE.encode()), overwrite=args.overwrite,
                      beside=chart_paths(args.out))
    out = build_report([EvalResults.load(r) for r in args.runs], args.out)
    print(f"wrote {out}")
    return 0
