"""Stage 2 — align: train the Depth Completion Module only.

Loss: (1/cams)·Σ MSE(DCM(P, sg(f_rgb)), sg(f_depth)); the depth tokens come from the warm-up's
frozen depth branch. Start from the warm-up run: ``init_from=runs/di2/warmup``.
"""

from __future__ import annotations

from pathlib import Path

from recipes.common import RunConfig, cli, run_stage


def main(cfg: RunConfig, resume: bool = False, *, trust_code: bool = False) -> Path:
    if cfg.stage != "align":
        raise ValueError(f"recipes/align.py runs stage 'align', got '{cfg.stage}'")
    return run_stage(cfg, resume=resume, trust_code=trust_code)


if __name__ == "__main__":
    print(cli("align"))
