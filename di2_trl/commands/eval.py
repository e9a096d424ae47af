"""``di2 eval``: evaluate a checkpoint on the fixed evaluation initial states (resumable)."""

from __future__ import annotations

import argparse

from di2_trl.views import FRONT_VIEW_NAMES

HELP = "evaluate a checkpoint on a suite's fixed evaluation initial states (rerun the same command to resume)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoint", help="'shipped' (the packaged pre-trained RGB policy), a checkpoint directory "
                                      "(checkpoint.json + weights.safetensors) or a run directory (its final model/)")
    p.add_argument("--suite", required=True, help="task suite (see `di2 tasks`)")
    p.add_argument("--task", action="append", default=[], help="task of the suite (repeatable; default: all)")
    p.add_argument("--modality", choices=["rgb", "rgbd"], default="rgb",
                   help="rgb: the env renders no depth; rgbd: the checkpoint's RGB-D chain")
    p.add_argument("--trials", type=int, default=50, help="initial states per task (the first N of the fixed 50)")
    p.add_argument("--out", required=True, help="run directory (new, or the same run to resume)")
    p.add_argument("--workers", type=int, default=1, help="env worker processes (results do not depend on it)")
    p.add_argument("--backend", choices=["process", "parallel_env", "ray"], default="parallel_env",
                   help="with --workers > 1: process = a collector process (env + policy) per worker; "
                        "parallel_env = one batched policy over a ParallelEnv; ray = a collector per Ray actor "
                        "(--ray-workers of them; pip install 'di2-trl[ray]')")
    p.add_argument("--address", default=None, metavar="ADDR",
                   help="ray: the cluster (host:port of its head, ray://host:port, auto); default: a local instance")
    p.add_argument("--ray-workers", type=int, default=None, metavar="N",
                   help="ray: actors, each with its env and policy (default: one per CPU of the cluster)")
    p.add_argument("--envs-per-worker", type=int, default=1, metavar="K",
                   help="envs each worker steps in turn; the policy batch is workers x K (parallel_env) or K in "
                        "each worker (process)")
    p.add_argument("--depth-noise", type=float, default=0.0, help="depth-sensor noise severity (rgbd only)")
    p.add_argument("--video", type=int, default=0, metavar="K", help="write K episodes as MP4")
    p.add_argument("--max-steps", type=int, default=None, help="override the tasks' step limit")
    p.add_argument("--seed", type=int, default=0, help="seeds the depth noise")
    p.add_argument("--label", default="", help="the method's name in reports")
    p.add_argument("--device", default="auto", help="where the policy runs: auto (CUDA when available), cpu, cuda[:N]")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--front-view", choices=FRONT_VIEW_NAMES, default=None,
                   help="the front camera's framing (default: the one the checkpoint was trained on)")
    p.add_argument("--allow-front-view-change", action="store_true",
                   help="evaluate in another --front-view than the checkpoint's training data (refused otherwise)")
    p.add_argument("--trust-code", action="store_true",
                   help="import the components that the checkpoint's config names by import path (pkg.mod:Obj); "
                        "without it such a checkpoint is refused (importing a path runs the code it names)")


def run(args: argparse.Namespace) -> int:
    from di2_trl.evaluation.runner import EvalConfig, evaluate, resolve_tasks
    from di2_trl.evaluation.summary import results_markdown

    cfg = EvalConfig(modality=args.modality, trials=args.trials, workers=args.workers, backend=args.backend,
                     ray_address=args.address, ray_workers=args.ray_workers,
                     envs_per_worker=args.envs_per_worker, depth_noise=args.depth_noise,
                     video=args.video, seed=args.seed, max_steps=args.max_steps, label=args.label, device=args.device,
                     progress=not args.no_progress, trust_code=args.trust_code, front_view=args.front_view,
                     allow_front_view_change=args.allow_front_view_change)
    tasks = resolve_tasks(args.task, args.suite)
    res = evaluate(args.checkpoint, tasks, args.out, cfg)
    print(results_markdown(res))
    print(f"wrote {args.out}/results.json and results.md")
    return 0
