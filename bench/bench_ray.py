"""Ray against the local backends, in one run: a 40-episode evaluation (4 tasks x 10 fixed initial
states, a randomly initialised policy at the default CPU size) with the 1-process path, the
``parallel_env`` backend over ``--workers`` env processes and Ray actors on a local instance of
``--ray-cpus`` CPUs; episodes/s of each and the ratios to the 1-process rate (the target: Ray >= 1.6x
on 2 cores).

    python bench/bench_ray.py [--trials 10] [--max-steps 50] [--workers 2] [--ray-cpus 2] [--size 128]

"total" counts from the start of the evaluation (loading, starting the workers or actors) to its last
episode; "steady" from the first round of finished episodes to the last one. Starting the local Ray
instance itself is timed apart (a cluster is started once, not per evaluation). Needs
``pip install 'di2-trl[ray]'``.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_eval import random_checkpoint, run_once  # noqa: E402 - the same measurement as bench/bench_eval.py

TASKS = ["spatial/bowl_behind_plate", "goal/open_drawer", "object/red_can_in_basket", "goal/close_drawer"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=10, help="initial states per task (4 tasks)")
    ap.add_argument("--max-steps", type=int, default=50)
    ap.add_argument("--workers", type=int, default=2, help="parallel_env env processes")
    ap.add_argument("--ray-cpus", type=int, default=2, help="CPUs of the local Ray instance = its actors")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--variant", default="di2")
    args = ap.parse_args()

    from di2_trl.evaluation.ray_backend import ray_session

    torch.set_num_threads(1)
    torch.manual_seed(0)
    n = len(TASKS) * args.trials
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.1f}, torch {torch.__version__}, variant {args.variant}, env {args.size}², "
          f"{n} episodes x {args.max_steps} steps over {len(TASKS)} tasks")
    with tempfile.TemporaryDirectory() as tmp:
        ck = random_checkpoint(tmp, args.variant, args.size)
        runs = {}
        runs["1 process"] = run_once(ck, TASKS, args.trials, args.max_steps, 1, "parallel_env")
        runs[f"parallel_env x {args.workers}"] = run_once(ck, TASKS, args.trials, args.max_steps, args.workers,
                                                          "parallel_env")
        t = time.perf_counter()
        with ray_session(num_cpus=args.ray_cpus):
            print(f"local Ray instance ({args.ray_cpus} CPUs) started in {time.perf_counter() - t:.1f} s")
            runs[f"ray x {args.ray_cpus}"] = run_once(ck, TASKS, args.trials, args.max_steps, args.ray_cpus, "ray")
    base = runs["1 process"]
    for name, r in runs.items():
        steady = r.get("steady_sps")
        ratio = f"{r['total_sps'] / base['total_sps']:.2f}x total"
        if steady and base.get("steady_sps"):
            ratio += f", {steady / base['steady_sps']:.2f}x steady"
        print(f"{name:>18}: {r['episodes']} episodes in {r['total_s']:6.1f} s -> {r['episodes'] / r['total_s']:.3f} "
              f"episodes/s total ({r['total_sps']:.1f} steps/s), "
              + (f"{r['steady_epm'] / 60:.3f} episodes/s steady ({steady:.1f} steps/s)" if steady else "steady n/a")
              + f"; first episode after {r['startup_s']:.1f} s; {ratio} the 1-process rate")
    print(f"load average at the end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
