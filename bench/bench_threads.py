"""Torch threads per training step: 1 vs 2 threads (or --threads A B), alone (idle if nothing else
runs) and beside a busy neighbour process this script starts itself (a CPU-bound torch loop, like another
training job), as ratios measured in one run.
What :func:`di2_trl.resources.torch_threads` chooses is printed beside them.

    python bench/bench_threads.py                     # pre-training step, cached features, synthetic 64 px data
    python bench/bench_threads.py --steps 20 --rounds 3 --neighbour-threads 2
    python bench/bench_threads.py --neighbour training  # the neighbour is the same training (two side by side)

Measures, never asserts. Other load on the machine (other users' jobs) skews every figure: say what it was.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from di2_trl.config import load_yaml
from di2_trl.recipes.common import CONFIG_DIR, RunConfig
from di2_trl.recipes.train_stage import stage_parts
from di2_trl.resources import available_cores, torch_threads
from di2_trl.train.distributed import DistInfo
from di2_trl.train.loop import total_loss

NEIGHBOUR = """
import sys, torch
torch.set_num_threads(int(sys.argv[1]))
a = torch.randn(512, 512)
while True:
    a = torch.tanh(a @ a) * 0.5
"""


def step_seconds(parts, opt, steps: int) -> float:
    """Mean seconds of a full training step (sample, forward, backward, optimiser) over ``steps`` steps."""
    parts.loss.train()
    total = 0.0
    for i in range(steps + 1):  # the first step warms up allocators: not counted
        t0 = time.perf_counter()
        loss = total_loss(parts.loss(parts.data.train.sample()))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if i:
            total += time.perf_counter() - t0
    return total / steps


def measure(parts, opt, threads: list[int], steps: int, rounds: int) -> dict[int, float]:
    """Best-of-``rounds`` step seconds per thread count, the counts interleaved so drift hits all alike."""
    best = {n: float("inf") for n in threads}
    for _ in range(rounds):
        for n in threads:
            torch.set_num_threads(n)
            best[n] = min(best[n], step_seconds(parts, opt, steps))
    return best


def _parts(data: str, batch_size: int, cache: bool, out: Path):
    cfg = load_yaml(RunConfig, CONFIG_DIR / "pretrain.yaml",
                    [f"datasets=[{data}]", f"train.batch_size={batch_size}", "train.steps=1", "train.logger=none",
                     f"use_cache={str(cache).lower()}", f"out_dir={out}"])
    parts = stage_parts(cfg, DistInfo())
    return parts, torch.optim.AdamW(parts.params, lr=1e-4)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None, help="dataset dir (default: a synthetic 64 px dataset)")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--threads", type=int, nargs=2, default=[1, 2], metavar=("A", "B"))
    ap.add_argument("--neighbour-threads", type=int, default=1, help="torch threads of the busy neighbour")
    ap.add_argument("--no-cache", action="store_true", help="images through the frozen ViT every step")
    ap.add_argument("--neighbour", choices=("matmul", "training"), default="matmul",
                    help="the busy neighbour: a matmul loop, or the same training step in a loop")
    ap.add_argument("--spin", action="store_true", help=argparse.SUPPRESS)  # the training neighbour itself
    args = ap.parse_args()
    if args.spin:
        torch.set_num_threads(args.neighbour_threads)
        parts, opt = _parts(args.data, args.batch_size, not args.no_cache, Path(tempfile.mkdtemp()) / "pre")
        while True:
            step_seconds(parts, opt, 10)
    tmp = Path(tempfile.mkdtemp(prefix="bench_threads_"))
    data = args.data
    if data is None:
        from di2_trl.data.synthetic import make_synthetic_dataset

        data = str(make_synthetic_dataset(tmp / "data", episodes_per_task=4, tasks=2, lengths=(60, 80), size=64))
    parts, opt = _parts(data, args.batch_size, not args.no_cache, tmp / "pre")
    threads = list(args.threads)
    load = os.getloadavg()
    print(f"cores available: {available_cores()}; load average before: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; "
          f"pretrain step, batch {args.batch_size}, {'images' if args.no_cache else 'cached features'}")
    idle = measure(parts, opt, threads, args.steps, args.rounds)
    if args.neighbour == "training":
        cmd = [sys.executable, __file__, "--spin", "--data", data, "--batch-size", str(args.batch_size),
               "--neighbour-threads", str(args.neighbour_threads), *(["--no-cache"] if args.no_cache else [])]
    else:
        cmd = [sys.executable, "-c", NEIGHBOUR, str(args.neighbour_threads)]
    neighbour = subprocess.Popen(cmd)
    try:
        time.sleep(1.0 if args.neighbour == "matmul" else 15.0)  # let it start spinning (a training builds first)
        busy = measure(parts, opt, threads, args.steps, args.rounds)
    finally:
        neighbour.kill()
        neighbour.wait()
    a, b = threads
    print(f"\n| machine | {a} thread(s), ms/step | {b} threads, ms/step | {b} vs {a} threads | rule picks |")
    print("|---|---|---|---|---|")
    rows = (("no neighbour started", idle, 0),
            (f"busy {args.neighbour} neighbour ({args.neighbour_threads} thr)", busy, 1))
    for name, res, n_busy in rows:
        print(f"| {name} | {1000 * res[a]:.1f} | {1000 * res[b]:.1f} | {res[b] / res[a]:.2f}× | "
              f"{torch_threads(0, busy_processes=n_busy)} (busy_processes={n_busy}) |")
    print(f"\nwith vs without the neighbour at {a} thread(s): {busy[a] / idle[a]:.2f}×; "
          f"at {b} threads: {busy[b] / idle[b]:.2f}×")
    if args.neighbour == "training" and args.neighbour_threads == a:
        print(f"two {a}-thread trainings side by side against one at {b} threads: "
              f"{2 * idle[b] / busy[a]:.2f}× the steps per second (if the neighbour steps as fast as this one)")


if __name__ == "__main__":
    main()
