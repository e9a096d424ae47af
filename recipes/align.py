"""Stage 2 — align: train the Depth Completion Module only.

Loss: (1/cams)·Σ MSE(DCM(P, sg(f_rgb)), sg(f_depth)); the depth tokens come from the warm-up's
frozen depth branch. Start from the warm-up run: ``init_from=runs/di2/warmup``.

    di2 train align datasets=[DIR] init_from=runs/di2/warmup out_dir=runs/di2/align
"""

from __future__ import annotations

from di2_trl.recipes.train_stage import cli, stage_main

main = stage_main("align")  # the one loop (recipes/train_stage.py), for this stage's runs

if __name__ == "__main__":
    print(cli("align"))
