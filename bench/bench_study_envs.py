"""A study's own evaluation at several envs a worker: wall time, env steps per second, and whether the episodes are
the study's (its first ``--trials`` initial states of every task).

    python bench/bench_study_envs.py R/s21_study/seed0 rgb=di2/baselines/rgb di2=di2/finetune --envs 4 8

Each ``NAME=RUN`` evaluates ``<seed dir>/train/RUN/model`` RGB-only on the study's tasks (its ``reproduce.yaml``)
with its workers and backend, once per envs-a-worker value, the values alternating in order from one run to the
next (ABBA), and compares every episode with ``<seed dir>/eval/rgb/NAME``'s. Measures, never asserts; writes
only scratch directories.
"""

from __future__ import annotations

import argparse
import glob
import json
import shutil
import tempfile
import time
from pathlib import Path

from di2_trl.config import load_yaml
from di2_trl.evaluation.runner import EvalConfig, evaluate
from di2_trl.study.config import ReproduceConfig


def _episodes(run_dir: Path) -> dict[str, dict]:
    return {Path(f).name: json.loads(Path(f).read_text()) for f in glob.glob(str(run_dir / "episodes" / "*.json"))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seed_dir", type=Path)
    ap.add_argument("runs", nargs="+", metavar="NAME=RUN")
    ap.add_argument("--envs", type=int, nargs="+", default=[4, 8])
    ap.add_argument("--trials", type=int, default=20)
    args = ap.parse_args()
    cfg = load_yaml(ReproduceConfig, args.seed_dir / "reproduce.yaml")
    scratch = Path(tempfile.mkdtemp(prefix="bench_study_envs_"))
    print(f"{args.seed_dir}: {len(cfg.tasks)} tasks x {args.trials} states, {cfg.workers} {cfg.eval_backend} workers")
    print("\n| run | envs a worker | wall s | env steps | steps/s | episodes as the study's |")
    print("|---|---|---|---|---|---|")
    for i, spec in enumerate(args.runs):
        name, run = spec.split("=", 1)
        for k in args.envs if i % 2 == 0 else args.envs[::-1]:
            out = scratch / f"{name}_{k}"
            ecfg = EvalConfig(trials=args.trials, workers=cfg.workers, envs_per_worker=k, backend=cfg.eval_backend,
                              seed=cfg.seed, max_steps=cfg.max_steps, progress=False)
            t = time.perf_counter()
            evaluate(args.seed_dir / "train" / run / "model", cfg.tasks, out, ecfg)
            wall = time.perf_counter() - t
            mine, study = _episodes(out), _episodes(args.seed_dir / "eval" / "rgb" / name)
            same = sum(study.get(n) == e for n, e in mine.items())
            steps = sum(e["steps"] for e in mine.values())
            print(f"| {name} | {k} | {wall:.1f} | {steps} | {steps / wall:.1f} | {same}/{len(mine)} |", flush=True)
            shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
