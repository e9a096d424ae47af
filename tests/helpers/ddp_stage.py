"""A tiny policy's stage losses trained for a few steps on fixed global batches, on one process or as one
rank of ``torchrun`` (tests/test_ddp.py): ``python -m torch.distributed.run ... ddp_stage.py OUT``."""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from di2_trl.modules.config import tiny_config
from di2_trl.objectives import make_loss
from di2_trl.policies import PolicyChains, build_policy, set_trainable, stage_train_depth
from di2_trl.recipes.common import StageLoss
from di2_trl.train import TrainConfig
from di2_trl.train.distributed import DistInfo, init_distributed
from di2_trl.train.loop import clip_gradients, deterministic_algorithms, make_optimizer, total_loss
from tests._di2_batch import open_gates, window_batch

CFG = tiny_config().replace(head={"use_proprio": True, "window": 4, "hidden": 32, "layers": 1, "dropout": 0.0},
                            codebook={"num_codes": 16})
GLOBAL_BATCH, STEPS = 4, 3
# cmkd: a loss that is a mean over windows, with a frozen ViT and a frozen depth teacher beside the trained
# modules; codebook: the one trained parameter is also changed in the forward pass (re-initialisation)
CASES = (("baseline", "cmkd"), ("codebook", "di2"))


def train(stage: str, variant: str, dist: DistInfo) -> PolicyChains:
    """``STEPS`` steps of the stage's loss; rank r of W trains on its 1/W of each global batch."""
    torch.manual_seed(0)
    chains = build_policy(variant, CFG, from_cache=False, train_depth=stage_train_depth(stage, variant))
    open_gates(chains)  # closed gates would give the visual side no gradient to average
    chains.train.train()
    params = set_trainable(chains, stage)
    loss = StageLoss(make_loss(variant, stage, chains), chains, stage, TrainConfig(device="cpu"), dist)
    optimizer = make_optimizer(params, TrainConfig.from_dict({"optim": {"lr": 1e-2, "warmup_steps": 0}}))
    share = GLOBAL_BATCH // dist.world_size
    loss.train()
    with deterministic_algorithms(True):
        for step in range(STEPS):
            batch = window_batch(CFG, GLOBAL_BATCH, seed=step, pad=0)  # no padding: equal per-rank means
            out = loss(batch[dist.rank * share:(dist.rank + 1) * share])
            optimizer.zero_grad(set_to_none=True)
            total_loss(out).backward()
            clip_gradients(params, 1.0)
            optimizer.step()
    return chains


if __name__ == "__main__":
    from di2_trl.checkpoint import save_checkpoint

    torch.set_num_threads(1)
    info = init_distributed()
    for stage, variant in CASES:
        save_checkpoint(Path(sys.argv[1]) / f"{stage}-{variant}" / f"rank{info.rank}", train(stage, variant, info))
