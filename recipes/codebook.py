"""Stage 3 — codebook: the Depth-Aware Codebook only (depth branch frozen), with CVQ re-initialisation
of unused codes; independent of align (release: Adam lr 3e-4).

Loss: the codebook's own VQ loss over the quantised real-depth tokens of all cameras, read from the
TensorDict it writes (with its perplexity and dead-code fraction, which are logged).

    di2 train codebook datasets=[DIR] init_from=runs/di2/align out_dir=runs/di2/codebook
"""

from __future__ import annotations

from di2_trl.recipes.train_stage import cli, stage_main

main = stage_main("codebook")  # the one loop (recipes/train_stage.py), for this stage's runs

if __name__ == "__main__":
    print(cli("codebook"))
