"""Stage 3 — the Depth-Aware Codebook: train only the codebook on the frozen depth branch's tokens.

Loss: β‖z − sg(z_q)‖² + ‖z_q − sg(z)‖², with the CVQ-style re-initialisation of unused codes
(``model.codebook.anchor``: probrandom (release), closest, random). Independent of the align stage;
the pipeline runs it after align so that one checkpoint carries both. Release: Adam lr 3e-4.
"""

from __future__ import annotations

from pathlib import Path

from recipes.common import RunConfig, cli, run_stage


def main(cfg: RunConfig, resume: bool = False, *, trust_code: bool = False) -> Path:
    if cfg.stage != "codebook":
        raise ValueError(f"recipes/codebook.py runs stage 'codebook', got '{cfg.stage}'")
    return run_stage(cfg, resume=resume, trust_code=trust_code)


if __name__ == "__main__":
    print(cli("codebook"))
