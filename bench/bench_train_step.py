"""The training step of a run as it trained: milliseconds per step from its own ``run.yaml`` (a study's stage, or
any `di2 train` run), under the loop's deterministic mode with torch's NaN fill of new tensors on and off.

    python bench/bench_train_step.py R/s21_study/seed0/train/di2/warmup/run.yaml --steps 15 --rounds 2
    python bench/bench_train_step.py RUN_YAML --profile     # + torch.profiler's ops by self CPU time

The run's data, model, trainable set and loss are its own (``stage_parts``: the loop's setup); the optimizer is
AdamW. Deterministic mode fills every new uninitialised tensor with NaN unless told not to; the loop turns that off
(di2_trl.train.loop.deterministic_algorithms). The two settings alternate within each round, so the ratio is read
within one run of this machine. Measures, never asserts; writes nothing but a scratch output directory.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch
from torch.utils import deterministic

from di2_trl.config import load_yaml
from di2_trl.recipes.common import RunConfig
from di2_trl.recipes.train_stage import stage_parts
from di2_trl.train.distributed import DistInfo
from di2_trl.train.loop import deterministic_algorithms, total_loss


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_yaml", type=Path)
    ap.add_argument("--steps", type=int, default=15)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--profile", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    scratch = tempfile.mkdtemp(prefix="bench_train_step_")
    cfg = load_yaml(RunConfig, args.run_yaml, [f"out_dir={scratch}", "train.logger=none"])
    run = stage_parts(cfg, DistInfo())
    opt = torch.optim.AdamW(run.params, lr=1e-4)
    run.loss.train()

    def step() -> tuple[float, float, float, float]:
        t0 = time.perf_counter()
        batch = run.data.train.sample()
        t1 = time.perf_counter()
        loss = total_loss(run.loss(batch))
        t2 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        t3 = time.perf_counter()
        opt.step()
        return t1 - t0, t2 - t1, t3 - t2, time.perf_counter() - t3

    def timed(fill: bool) -> list[float]:
        with deterministic_algorithms(True):
            deterministic.fill_uninitialized_memory = fill  # type: ignore[attr-defined]
            step()  # allocator warm-up: not counted
            parts = [step() for _ in range(args.steps)]
        return [1000 * sum(p) / args.steps for p in zip(*parts, strict=True)]

    print(f"{args.run_yaml}: stage {cfg.stage}, variant {cfg.variant}, batch {cfg.train.batch_size}, "
          f"{sum(p.numel() for p in run.params):,} trainable, {args.threads} threads, {args.steps} steps a cell")
    print("\n| round | NaN fill | sample | forward | backward | optimizer | ms a step |")
    print("|---|---|---|---|---|---|---|")
    totals: dict[bool, list[float]] = {True: [], False: []}
    for r in range(args.rounds):
        for fill in (True, False):
            ms = timed(fill)
            totals[fill].append(sum(ms))
            print(f"| {r + 1} | {'on' if fill else 'off'} | " + " | ".join(f"{m:.1f}" for m in ms)
                  + f" | {sum(ms):.1f} |", flush=True)
    ratios = ", ".join(f"{on / off:.3f}" for on, off in zip(totals[True], totals[False], strict=True))
    print(f"\nfill on / off per round: {ratios}")
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        with deterministic_algorithms(True), profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(args.steps):
                step()
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=20))


if __name__ == "__main__":
    main()
