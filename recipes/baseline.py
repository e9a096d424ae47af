"""The paper's baselines, fine-tuned from the same pre-trained RGB policy on the same data and
step budget as DI²: ``variant`` = rgb (RGB-RF), rgbd (RGB-D-RF), data_aug (modality dropout),
mm_prompt (missing-modality prompts), cmkd and crd (distillation from a warm-up run's frozen depth
branch: set ``teacher_from``).

    di2 train baseline variant=rgb datasets=[DIR] out_dir=runs/baselines/rgb
    di2 train cmkd teacher_from=runs/di2/warmup datasets=[DIR] out_dir=runs/baselines/cmkd
"""

from __future__ import annotations

from di2_trl.recipes.train_stage import cli, stage_main

main = stage_main("baseline")  # the one loop (recipes/train_stage.py), for this stage's runs

if __name__ == "__main__":
    print(cli("baseline"))
