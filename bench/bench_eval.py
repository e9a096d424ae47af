"""Evaluation throughput (policy + env, through the collector): episodes per minute with 1 and 2 env
workers, on one task's fixed initial states, a randomly initialised policy at the default CPU size.

    python bench/bench_eval.py [--variant di2] [--trials 4] [--max-steps 50] [--workers 1 2] [--size 128]

Episodes run to ``--max-steps`` (a random policy never succeeds), so episodes/min scales with
1/max-steps; steps/s is the size-independent figure. Timings include env start-up (worker spawn).
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from pathlib import Path

import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--variant", default="di2")
    ap.add_argument("--task", default="spatial/bowl_behind_plate")
    ap.add_argument("--trials", type=int, default=4)
    ap.add_argument("--max-steps", type=int, default=50)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--size", type=int, default=128, help="env image size (the model's ViT size is 128)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the policy process")
    args = ap.parse_args()

    from di2_trl.checkpoint import save_checkpoint
    from di2_trl.evaluation.runner import EvalConfig, evaluate
    from di2_trl.modules.config import ModelConfig
    from di2_trl.policies import build_policy

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
          f"policy threads {args.threads}, variant {args.variant}, env {args.size}², task {args.task}, "
          f"{args.trials} episodes x {args.max_steps} steps")
    with tempfile.TemporaryDirectory() as tmp:
        ck = save_checkpoint(Path(tmp) / "ckpt", build_policy(args.variant, ModelConfig()),
                             extra={"env": {"height": args.size, "width": args.size}})
        for w in args.workers:
            cfg = EvalConfig(trials=args.trials, max_steps=args.max_steps, workers=w, progress=False)
            t0 = time.perf_counter()
            res = evaluate(ck, [args.task], Path(tmp) / f"run_w{w}", cfg)
            dt = time.perf_counter() - t0
            steps = sum(e.steps for e in res.episodes)
            print(f"workers {w}: {len(res.episodes)} episodes, {steps} steps in {dt:6.1f} s -> "
                  f"{60 * len(res.episodes) / dt:6.2f} episodes/min, {steps / dt:6.1f} steps/s")


if __name__ == "__main__":
    main()
