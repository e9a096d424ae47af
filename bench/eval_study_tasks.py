"""Evaluate a checkpoint on the small study's five tasks exactly as the study evaluates them (seed 0, the process
backend, 2 workers × 4 envs, RGB only). The model card's RGB-RF column (fine-tunability of a pre-trained policy)
is this at 50 initial states per task:

    di2 train baseline --config STUDY/seed0/train/di2/baselines/rgb/run.yaml init_from=POLICY out_dir=RUN
    python bench/eval_study_tasks.py RUN/model OUT --trials 50

``di2 eval`` takes one suite; the study's tasks come from four (di2_trl.study.config.SMALL_TASKS).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv: list[str] | None = None) -> None:
    from di2_trl.evaluation.runner import EvalConfig, evaluate
    from di2_trl.study.config import SMALL_TASKS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("out", type=Path, help="evaluation directory (new, or the same one to resume)")
    ap.add_argument("--trials", type=int, default=50, help="initial states per task (the first N of the fixed 50)")
    ap.add_argument("--label", default="")
    a = ap.parse_args(argv)
    r = evaluate(a.checkpoint, list(SMALL_TASKS), a.out, EvalConfig(
        trials=a.trials, workers=2, envs_per_worker=4, seed=0, backend="process", modality="rgb", progress=False,
        label=a.label))
    print(r.overall())


if __name__ == "__main__":
    main()
