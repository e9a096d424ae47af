"""``di2 quickstart --out DIR``: the whole method on a fresh machine in minutes (``recipes/quickstart.py``)."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "collect a small RGB-D dataset, run DI² and the RGB baseline from the shipped policy, evaluate (RGB only)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from di2_trl.recipes.quickstart import DEFAULT_TASKS

    p.add_argument("--out", required=True, help="output directory (rerun the same command to resume)")
    p.add_argument("--task", action="append", default=[], help=f"target task (repeatable; default: {DEFAULT_TASKS})")
    p.add_argument("--demos", type=int, default=10, help="demonstrations per task")
    p.add_argument("--size", type=int, default=None, help="image size (default: the shipped policy's)")
    p.add_argument("--steps", type=int, default=300, help="warm-up, align and fine-tune steps (codebook: half)")
    p.add_argument("--batch-size", type=int, default=16, help="windows per batch")
    p.add_argument("--trials", type=int, default=10, help="evaluation initial states per task")
    p.add_argument("--max-steps", type=int, default=None, help="evaluation step limit (default: the task's)")
    p.add_argument("--workers", type=int, default=2, help="env processes for collection and evaluation")
    p.add_argument("--init-from", default="shipped", help="pre-trained RGB policy (default: the shipped one)")
    p.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    from di2_trl.recipes.quickstart import run as run_quickstart

    out = Path(args.out)
    summary = run_quickstart(out, tasks=args.task, demos=args.demos, size=args.size, steps=args.steps,
                             batch_size=args.batch_size, trials=args.trials, max_steps=args.max_steps,
                             workers=args.workers, init_from=args.init_from, progress=not args.no_progress, log=print)
    print(summary["text"])
    print(f"wrote {out / 'quickstart.md'} and {out / 'quickstart.json'}")
    return 0
