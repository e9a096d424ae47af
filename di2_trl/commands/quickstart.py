"""``di2 quickstart --out DIR``: the whole method on a fresh machine in minutes.

Collects a small RGB-D dataset on a few target-suite tasks, runs warm-up → align → codebook →
fine-tune from the shipped pre-trained RGB policy, fine-tunes the RGB baseline on the same data with
the same action-loss budget, evaluates both with RGB-only input and writes a small table.
Every step is resumable: rerun the same command after an interruption.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

HELP = "collect a small RGB-D dataset, run DI² and the RGB baseline from the shipped policy, evaluate (RGB only)"

# the drawer tasks are the ones the CPU-sized policies learn from a few demonstrations (docs/RESULTS.md)
DEFAULT_TASKS = ("goal/open_drawer", "goal/close_drawer")


def add_arguments(p: argparse.ArgumentParser) -> None:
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
    from di2_trl.checkpoint import read_header
    from di2_trl.data.collect import CollectConfig, collect
    from di2_trl.evaluation.runner import EvalConfig, evaluate
    from di2_trl.io import atomic_write_json, atomic_write_text
    from recipes import pipeline
    from recipes.common import resolve_checkpoint

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    init = resolve_checkpoint(args.init_from)
    header = read_header(init)
    size = args.size or int(header.get("extra", {}).get("image_size") or header["config"]["vit"]["image_size"])
    tasks = list(args.task) or list(DEFAULT_TASKS)
    window = int(header["config"]["head"]["window"])

    print(f"[1/4] collecting {args.demos} demos x {len(tasks)} tasks at {size}px -> {out / 'data'}")
    suite = tasks[0].split("/", 1)[0]
    ccfg = CollectConfig(suite=suite, tasks=tasks, demos=args.demos, size=size)
    data = collect(ccfg, out / "data", workers=args.workers, progress=not args.no_progress)

    print(f"[2/4] DI² (warmup -> align -> codebook -> finetune) and the RGB baseline from {init}")
    steps = args.steps
    train = {"batch_size": args.batch_size, "ckpt_every": max(1, steps // 2), "val_every": max(1, steps // 2),
             "val_batches": 2, "log_every": 10}
    pcfg = pipeline.PipelineConfig.from_dict({
        "variant": "di2",
        "datasets": [str(data)],
        "init_from": str(init),
        "out_dir": str(out / "train"),
        "window": {"window": window, "stride": max(1, window // 2), "pad": window - 1},
        "warmup": {**train, "steps": steps, "optim": {"name": "adamw", "lr": 3e-4, "warmup_steps": 10}},
        "align": {**train, "steps": steps, "optim": {"name": "adamw", "lr": 1e-3, "warmup_steps": 10}},
        "codebook": {**train, "steps": max(1, steps // 2), "optim": {"name": "adam", "lr": 3e-4, "warmup_steps": 0}},
        "finetune": {**train, "steps": steps, "optim": {"name": "adamw", "lr": 3e-4, "warmup_steps": 10}},
        "baselines": ["rgb"],
    }, source="quickstart")
    ckpts = pipeline.main(pcfg, resume=True)

    print(f"[3/4] evaluating with RGB-only input: {args.trials} trials x {len(tasks)} tasks")
    ecfg = EvalConfig(modality="rgb", trials=args.trials, workers=args.workers, max_steps=args.max_steps,
                      progress=not args.no_progress)
    methods = {"RGB-RF (rgb fine-tune)": ckpts["rgb"], "DI² (ours)": ckpts["finetune"]}
    results = {}
    for name, ck in methods.items():
        tag = "di2" if "DI²" in name else "rgb"
        results[name] = evaluate(ck, tasks, out / "eval" / tag, ecfg.replace(label=name))

    print("[4/4] results")
    table = results_table(results, tasks)
    elapsed = time.perf_counter() - t0
    text = (f"# di2 quickstart\n\nRGB-only evaluation, {args.trials} initial states per task; "
            f"{args.demos} demos per task; {steps} warm-up/fine-tune steps. Wall time {elapsed / 60:.1f} min.\n\n"
            + table + "\n")
    atomic_write_text(out / "quickstart.md", text)
    summary = {"tasks": tasks, "trials": args.trials, "elapsed_s": elapsed,
               "checkpoints": {k: str(v) for k, v in ckpts.items()},
               "results": {k: r.overall().to_dict() for k, r in results.items()}}
    atomic_write_json(out / "quickstart.json", summary)
    print(text)
    print(f"wrote {out / 'quickstart.md'} and {out / 'quickstart.json'}")
    return 0


def results_table(results: dict, tasks: list[str]) -> str:
    short = [t.split("/", 1)[1] for t in tasks]
    head = "| method | overall: success % (k/n) [Wilson 95%] | " + " | ".join(short) + " |"
    lines = [head, "|---|---|" + "---|" * len(tasks)]
    for name, res in results.items():
        per = res.per_task()
        cells = [_pct(per[t]) if t in per else "-" for t in tasks]
        lines.append(f"| {name} | {_pct(res.overall())} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _pct(rate) -> str:  # noqa: ANN001 - di2_trl.evaluation.stats.Rate
    k, n = rate.successes, rate.trials
    if not n:
        return "-"
    lo, hi = rate.ci95
    return f"{100.0 * k / n:.0f}% ({k}/{n}) [{100 * lo:.0f}, {100 * hi:.0f}]"
