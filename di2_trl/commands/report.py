from __future__ import annotations

import argparse

HELP = "Build the paper's tables (RGB-D input, RGB-only input, ablation) and bar charts from eval runs."


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("runs", nargs="+", help="eval run directories (each holding results.json)")
    p.add_argument("--out", required=True, help="Markdown file to write (new, or a report with --overwrite); "
                                                "PNG charts are written beside it")
    p.add_argument("--overwrite", action="store_true", help="replace a report that `di2 report` wrote there")
    p.add_argument("--reference", default=None, metavar="METHOD",
                   help="the method the 'Δ vs' columns compare with: a variant (di2, rgb, ...) or a label "
                        "(RGB-RF, ...); default DI² (Ours* with RGB-D input)")
    p.add_argument("--label", action="append", default=[], metavar="RUN_DIR=NAME",
                   help="name a run in the tables (repeatable), e.g. two evaluations of one variant")


def run(args: argparse.Namespace) -> int:
    from di2_trl.evaluation.report import TITLE, build_report, chart_paths
    from di2_trl.evaluation.results import EvalResults
    from di2_trl.outfile import check_output_file, starts_with

    check_output_file(args.out, kind="report", is_own=starts_with(TITLE.encode()), overwrite=args.overwrite,
                      beside=chart_paths(args.out))
    results = [EvalResults.load(r) for r in args.runs]
    apply_labels(results, args.runs, args.label)
    out = build_report(results, args.out, reference=args.reference)
    print(f"wrote {out}")
    return 0


def apply_labels(results: list, runs: list[str], specs: list[str]) -> None:
    """``RUN_DIR=NAME``: the run given as ``RUN_DIR`` (the same directory) is labelled ``NAME``."""
    from pathlib import Path

    def run_dir(p: str) -> Path:
        path = Path(p).resolve()
        return path.parent if path.is_file() else path  # results.json given for its directory

    where = [run_dir(r) for r in runs]
    for spec in specs:
        run, sep, name = spec.rpartition("=")
        if not sep or not run or not name.strip():
            raise ValueError(f"--label {spec!r}: expected RUN_DIR=NAME")
        path = run_dir(run)
        if path not in where:
            raise ValueError(f"--label {spec!r}: {run} is not one of the runs given ({', '.join(runs)})")
        for i, p in enumerate(where):
            if p == path:
                results[i].label = name.strip()
