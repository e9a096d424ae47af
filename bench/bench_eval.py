"""Evaluation throughput (policy + env, through the collector): episodes per minute with 1 and 2 env
workers, on one task's fixed initial states, a randomly initialised policy at the default CPU size.

    python bench/bench_eval.py [--variant di2] [--trials 8] [--max-steps 50] [--workers 1 2]
                               [--backend parallel_env process] [--size 128] [--envs-per-worker 1 4]
                               [--checkpoint shipped]

Episodes run to ``--max-steps`` (a random policy never succeeds), so episodes/min scales with
1/max-steps; steps/s is the length-independent figure. "total" includes starting the env (and, for
workers > 1, spawning the worker processes); "steady" is measured from the first finished episode
to the last one.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import torch


def random_checkpoint(tmp: str | Path, variant: str, size: int) -> Path:
    """A randomly initialised policy of the default CPU size for ``size``² envs (seeded by the caller)."""
    from di2_trl.checkpoint import save_checkpoint
    from di2_trl.modules.config import ModelConfig
    from di2_trl.policies import build_policy

    return save_checkpoint(Path(tmp) / "ckpt", build_policy(variant, ModelConfig()),
                           extra={"env": {"height": size, "width": size}})


def run_once(ck: Path, task: str | Sequence[str], trials: int, max_steps: int, workers: int, backend: str,
             envs_per_worker: int = 1) -> dict[str, float]:
    """One evaluation of the first ``trials`` initial states of each task (one task or several)."""
    from di2_trl import envs
    from di2_trl.evaluation.loading import load_for_eval, make_env_config
    from di2_trl.evaluation.rollout import DeployedPolicy, collect_episodes
    from di2_trl.evaluation.runner import make_policy

    t0 = time.perf_counter()
    loaded = load_for_eval(ck, "rgb")
    env_cfg = make_env_config(loaded.env, max_steps=max_steps, cameras=tuple(loaded.chains.cfg.cameras),
                              source=str(ck))
    tasks = [task] if isinstance(task, str) else list(task)
    items = [(t, s) for t in tasks for s in envs.get_task(t).eval_seeds[:trials]]
    stamps, steps = [], 0
    for traj in collect_episodes(items, loaded.chains.make_tensordict_primer(), DeployedPolicy(loaded.chain),
                                 env_cfg=env_cfg.to_dict(), max_steps=max_steps, modality="rgb", depth_noise=0.0,
                                 noise_seed=0, workers=workers, backend=backend, envs_per_worker=envs_per_worker,
                                 policy_factory=functools.partial(make_policy, str(ck), "rgb", ())):
        stamps.append(time.perf_counter())
        steps += traj.shape[0]
    total = stamps[-1] - t0
    out = {"episodes": len(stamps), "steps": steps, "total_s": total, "total_epm": 60 * len(stamps) / total,
           "total_sps": steps / total, "startup_s": stamps[0] - t0}
    first = workers * (envs_per_worker if backend != "ray" else 1)  # envs stepping at once
    if len(stamps) > first:
        span = stamps[-1] - stamps[first - 1]  # from the first round of episodes to the end
        n_after = len(stamps) - first
        out["steady_epm"] = 60 * n_after / span
        out["steady_sps"] = steps * n_after / len(stamps) / span
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--variant", default="di2")
    ap.add_argument("--task", default="spatial/bowl_behind_plate")
    ap.add_argument("--trials", type=int, default=8)
    ap.add_argument("--max-steps", type=int, default=50)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--backend", nargs="+", default=["parallel_env"], choices=["parallel_env", "process", "ray"])
    ap.add_argument("--size", type=int, default=128, help="env image size (the model's ViT size is 128)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the policy process")
    ap.add_argument("--envs-per-worker", type=int, nargs="+", default=[1],
                    help="envs per worker (a VectorEnv); one run per value")
    ap.add_argument("--checkpoint", default=None,
                    help="evaluate this checkpoint (e.g. 'shipped', the packaged policy at its own image size) "
                         "instead of a random one at the default CPU size")
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.1f}, torch {torch.__version__}, policy threads {args.threads}, "
          f"{args.checkpoint or f'random {args.variant} at env {args.size}²'}, {args.trials} episodes x "
          f"{args.max_steps} steps of {args.task}")
    with tempfile.TemporaryDirectory() as tmp:
        if args.checkpoint:
            from di2_trl.recipes.common import resolve_checkpoint

            ck = resolve_checkpoint(args.checkpoint)
        else:
            ck = random_checkpoint(tmp, args.variant, args.size)
        for backend in args.backend:
            for w in args.workers:
                if w == 1 and backend != args.backend[0]:
                    continue  # one worker is in-process whatever the backend
                for k in args.envs_per_worker if backend != "ray" else [1]:
                    r = run_once(ck, args.task, args.trials, args.max_steps, w, backend, k)
                    steady = (f"steady {r['steady_epm']:6.2f} episodes/min, {r['steady_sps']:6.1f} steps/s"
                              if "steady_epm" in r else "steady n/a")
                    where = backend if w > 1 else "in-process"
                    print(f"workers {w} x {k} envs ({where}): {r['episodes']} episodes in "
                          f"{r['total_s']:6.1f} s -> total {r['total_epm']:6.2f} episodes/min, "
                          f"{r['total_sps']:6.1f} steps/s; first episode after {r['startup_s']:5.1f} s; {steady}; "
                          f"load {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
