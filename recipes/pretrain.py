"""Stage 0 — pre-train the RGB policy (the "pre-trained RGB-based policy" that DI² improves).

Trains the RGB perceiver, the gated cross-attention fusion and the LSTM head (and the ViT with
``model.vit.freeze=false use_cache=false``) with the action loss on RGB (+ proprio, instruction),
multi-task over the ``base`` suite. Windows come from a TorchRL replay buffer over the dataset on
disk; with the ViT frozen they read the frozen-feature cache, built on first use.

    di2 collect --suite base --demos 3 --size 64 --out runs/data/base_64
    di2 train pretrain datasets=[runs/data/base_64] out_dir=runs/pretrain
"""

from __future__ import annotations

from di2_trl.recipes.train_stage import cli, stage_main

main = stage_main("pretrain")  # the one loop (recipes/train_stage.py), for this stage's runs

if __name__ == "__main__":
    print(cli("pretrain"))
