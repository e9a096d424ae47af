"""Stage 1 — warm-up: RGB + real depth, starting from the pre-trained RGB policy.

The ViT is frozen (features from the cache); a new depth perceiver learns depth tokens, and the RGB
perceiver (release; ``model_overrides=[warmup_train_rgb_perceiver=false]`` for the paper), the
fusion and the head adapt to them, with the action loss. Release: AdamW lr 1e-4, wd 0.1, constant
schedule with warm-up.
"""

from __future__ import annotations

from pathlib import Path

from recipes.common import RunConfig, cli, run_stage


def main(cfg: RunConfig, resume: bool = False, *, trust_code: bool = False) -> Path:
    if cfg.stage != "warmup":
        raise ValueError(f"recipes/warmup.py runs stage 'warmup', got '{cfg.stage}'")
    return run_stage(cfg, resume=resume, trust_code=trust_code)


if __name__ == "__main__":
    print(cli("warmup"))
