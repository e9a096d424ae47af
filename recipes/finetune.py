"""Stage 4 — fine-tune (the release's last step): fusion and head on the frozen codebook fed with
real depth; perceivers, DCM and codebook frozen. At deployment the DCM's predicted depth tokens go
through the same codebook, so the policy runs on RGB alone.
"""

from __future__ import annotations

from pathlib import Path

from recipes.common import RunConfig, cli, run_stage


def main(cfg: RunConfig, resume: bool = False, *, trust_code: bool = False) -> Path:
    if cfg.stage != "finetune":
        raise ValueError(f"recipes/finetune.py runs stage 'finetune', got '{cfg.stage}'")
    return run_stage(cfg, resume=resume, trust_code=trust_code)


if __name__ == "__main__":
    print(cli("finetune"))
