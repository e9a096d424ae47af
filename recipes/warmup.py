"""Stage 1 — warm-up: RGB + real depth from the pre-trained RGB policy.

The stage builds the ``di2`` chains (as every DI² stage does: no checkpoint is converted between variants);
its training chain fuses the *real, unquantised* depth tokens of the new depth perceiver (METHOD.md stage 1,
the stage table, :data:`di2_trl.stages.STAGES`), so the DCM and the codebook are in the model, untrained and
unused, until align and codebook train them. Trains the new depth perceiver, the RGB perceiver (the
release's choice; ``model_overrides=[warmup_train_rgb_perceiver=false]`` is the paper's), the gated
cross-attention fusion and the head with the action loss; the ViT is frozen (its features cached).

    di2 train warmup datasets=[DIR] out_dir=runs/di2/warmup
"""

from __future__ import annotations

from di2_trl.recipes.train_stage import cli, stage_main

main = stage_main("warmup")  # the one loop (recipes/train_stage.py), for this stage's runs

if __name__ == "__main__":
    print(cli("warmup"))
