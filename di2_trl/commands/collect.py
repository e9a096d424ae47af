"""``di2 collect``: record scripted-expert demonstrations into a dataset directory (resumable)."""

from __future__ import annotations

import argparse

from di2_trl.views import DEFAULT_FRONT_VIEW, FRONT_VIEW_NAMES

HELP = "collect scripted-expert demonstrations into a dataset (rerun the same command to resume)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--suite", required=True, help="task suite (see `di2 tasks`)")
    p.add_argument("--task", nargs="+", action="extend", default=[],
                   help="task name(s), repeatable (default: the whole suite)")
    p.add_argument("--demos", type=int, required=True, help="episodes kept per task")
    p.add_argument("--out", required=True, help="output dataset directory (new, or the same run to resume)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=None,
                   help="parallel env workers (default 2; results do not depend on it)")
    p.add_argument("--backend", choices=["parallel_env", "ray"], default="parallel_env",
                   help="ray: the episodes run on Ray actors (--ray-workers of them; pip install 'di2-trl[ray]')")
    p.add_argument("--address", default=None, metavar="ADDR",
                   help="ray: the cluster (host:port of its head, ray://host:port, auto); default: a local instance")
    p.add_argument("--ray-workers", type=int, default=None, metavar="N",
                   help="ray: actors, each stepping one env (default: one per CPU of the cluster)")
    p.add_argument("--envs-per-worker", type=int, default=None,
                   help="envs each worker steps in turn (default 4; results do not depend on it)")
    p.add_argument("--size", type=int, default=128, help="image height = width in pixels")
    p.add_argument("--keep-failed", action="store_true",
                   help="keep unsuccessful episodes too (never one whose physics diverged)")
    p.add_argument("--expert-noise", type=float, default=0.0, help="std of noise on the expert's pose actions")
    p.add_argument("--expert-noise-phases", choices=("all", "free"), default="all",
                   help="free: no noise while the expert is in contact (closing on, pushing, pulling or "
                        "releasing an object)")
    p.add_argument("--layout", choices=("raw", "zstd", "zlib"), default="raw",
                   help="image storage: raw memory maps, or lossless compressed chunks (zstd: 10-20x smaller; "
                        "see docs/CONTRACTS.md)")
    p.add_argument("--front-view", choices=FRONT_VIEW_NAMES, default=DEFAULT_FRONT_VIEW,
                   help="the front camera's framing (envs.cameras.FRONT_VIEWS; recorded in the manifest's env)")
    p.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    from di2_trl.data.collect import ENVS_PER_WORKER, CollectConfig, collect
    from di2_trl.data.storage import describe, open_dataset

    cfg = CollectConfig(suite=args.suite, tasks=list(args.task), demos=args.demos, seed=args.seed, size=args.size,
                        keep_failed=args.keep_failed, expert_noise=args.expert_noise,
                        expert_noise_phases=args.expert_noise_phases, layout=args.layout,
                        env={"front_view": args.front_view} if args.front_view != DEFAULT_FRONT_VIEW else {})
    if args.backend == "ray" and (args.workers is not None or args.envs_per_worker is not None):
        raise ValueError("with --backend ray the workers are Ray actors: use --ray-workers, not --workers / "
                         "--envs-per-worker")
    if args.backend != "ray" and (args.address is not None or args.ray_workers is not None):
        raise ValueError("--address / --ray-workers need --backend ray")
    k = ENVS_PER_WORKER if args.envs_per_worker is None else args.envs_per_worker
    out = collect(cfg, args.out, workers=2 if args.workers is None else args.workers, envs_per_worker=k,
                  progress=not args.no_progress, backend=args.backend, ray_address=args.address,
                  ray_workers=args.ray_workers)
    print(describe(open_dataset(out, verify="size").manifest))
    return 0
