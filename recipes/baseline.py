"""The paper's baselines, fine-tuned from the same pre-trained RGB policy on the same data and
step budget as DI²: ``variant`` = rgb (RGB-RF), rgbd (RGB-D-RF), data_aug (modality dropout),
mm_prompt (missing-modality prompts), cmkd and crd (distillation from a warm-up run's frozen depth
branch: set ``teacher_from``).

    di2 train baseline variant=rgb datasets=[DIR] out_dir=runs/baselines/rgb
    di2 train cmkd teacher_from=runs/di2/warmup datasets=[DIR] out_dir=runs/baselines/cmkd
"""

from __future__ import annotations

from pathlib import Path

from recipes.common import BASELINE_VARIANTS, RunConfig, cli, run_stage


def main(cfg: RunConfig, resume: bool = False, *, trust_code: bool = False) -> Path:
    if cfg.stage != "baseline" or cfg.variant not in BASELINE_VARIANTS:
        raise ValueError(f"recipes/baseline.py trains one of {list(BASELINE_VARIANTS)} at stage 'baseline', "
                         f"got {cfg.variant}/{cfg.stage}")
    return run_stage(cfg, resume=resume, trust_code=trust_code)


if __name__ == "__main__":
    print(cli("baseline"))
