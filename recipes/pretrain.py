"""Stage 0 — pre-train the RGB policy (the "pre-trained RGB-based policy" that DI² improves).

Trains the RGB perceiver, the gated cross-attention fusion and the LSTM head (and the ViT with
``model.vit.freeze=false use_cache=false``) with the action loss on RGB (+ proprio, instruction),
multi-task over the ``base`` suite. Windows come from a TorchRL replay buffer over the dataset on
disk; with the ViT frozen they read the frozen-feature cache, built on first use.

    di2 collect --suite base --demos 3 --size 64 --out runs/data/base_64
    di2 train pretrain datasets=[runs/data/base_64] out_dir=runs/pretrain
"""

from __future__ import annotations

from pathlib import Path

from recipes.common import RunConfig, cli, run_stage


def main(cfg: RunConfig, resume: bool = False, *, trust_code: bool = False) -> Path:
    if cfg.stage != "pretrain" or cfg.variant != "rgb":
        raise ValueError(f"recipes/pretrain.py trains stage 'pretrain' of variant 'rgb', got {cfg.stage}/{cfg.variant}")
    # a fresh model from cfg.model unless init_from names a checkpoint to continue from
    return run_stage(cfg, resume=resume, trust_code=trust_code)


if __name__ == "__main__":
    print(cli("pretrain"))
