"""Stage 4 — fine-tune (the release's last step): fusion and head on the frozen codebook fed with
real depth; perceivers, DCM and codebook frozen. At deployment the DCM's predicted depth tokens go
through the same codebook, so the policy runs on RGB alone.

    di2 train finetune datasets=[DIR] init_from=runs/di2/codebook out_dir=runs/di2/finetune
"""

from __future__ import annotations

from di2_trl.recipes.train_stage import cli, stage_main

main = stage_main("finetune")  # the one loop (recipes/train_stage.py), for this stage's runs

if __name__ == "__main__":
    print(cli("finetune"))
