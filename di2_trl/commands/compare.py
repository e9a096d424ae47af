from __future__ import annotations

import argparse

HELP = ("compare two recipes over their training seeds: evaluations of the same trials, seed i of --a paired with "
        "seed i of --b (pooled rates, crossed-bootstrap CI, trial- and seed-level tests, the study's verdict)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--a", nargs="+", required=True, metavar="EVAL_DIR",
                   help="recipe A's evaluation directories (results.json), one per training seed")
    p.add_argument("--b", nargs="+", required=True, metavar="EVAL_DIR",
                   help="recipe B's, the same seeds in the same order")
    p.add_argument("--name-a", default="A", help="recipe A's name in the page")
    p.add_argument("--name-b", default="B", help="recipe B's name in the page")
    p.add_argument("--margin", type=float, default=None,
                   help="also test equivalence within this rate difference (two one-sided tests, e.g. 0.05)")
    p.add_argument("--out", default=None,
                   help="write the page (Markdown) here and its figures as JSON beside it (.json)")
    p.add_argument("--overwrite", action="store_true", help="replace a page that `di2 compare` wrote there")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from di2_trl.evaluation.results import EvalResults
    from di2_trl.io import atomic_write_json, atomic_write_text
    from di2_trl.outfile import check_output_file, starts_with
    from di2_trl.study.compare import TITLE, compare_markdown, compare_runs

    if args.margin is not None and not 0.0 < args.margin < 1.0:
        raise ValueError(f"--margin {args.margin}: a rate difference in (0, 1), e.g. 0.05")
    if args.name_a == args.name_b:
        raise ValueError(f"--name-a and --name-b are both {args.name_a!r}: name the two recipes apart")
    if args.out:  # refused before any work: never over a file it did not write, never inside a data directory
        check_output_file(args.out, kind="comparison", is_own=starts_with(TITLE.encode()), overwrite=args.overwrite,
                          beside=[Path(args.out).with_suffix(".json")])
    c = compare_runs([EvalResults.load(r) for r in args.a], [EvalResults.load(r) for r in args.b],
                     name_a=args.name_a, name_b=args.name_b, margin=args.margin)
    text = compare_markdown(c)
    print(text, end="")
    if args.out:
        out = Path(args.out)
        atomic_write_text(out, text)
        atomic_write_json(out.with_suffix(".json"), c)
        print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0
