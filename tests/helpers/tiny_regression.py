"""A small real regression problem driven through the stages' one loop (``recipes/train_stage.train_loop``),
for the loop's own tests (resume, checkpoints, DDP)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from tensordict import TensorDict
from torch import nn

from di2_trl.recipes.train_stage import train_loop
from di2_trl.train import TrainConfig
from di2_trl.train.distributed import DistInfo, data_parallel, init_distributed
from di2_trl.train.logging import make_logger
from di2_trl.train.loop import RunState, make_optimizer, make_scheduler


class MSELoss(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(4, 16), nn.Tanh(), nn.Linear(16, 1))

    def forward(self, td: TensorDict) -> TensorDict:
        return TensorDict({"loss_mse": ((self.net(td["x"]) - td["y"]) ** 2).mean()}, [])


class Parallel(nn.Module):
    """Training forward under DDP, validation on the module itself (as the stages' StageLoss does)."""

    def __init__(self, loss: nn.Module, dist: DistInfo) -> None:
        super().__init__()
        self.loss = loss
        self._ddp = [data_parallel(loss, dist)]

    def forward(self, td: TensorDict) -> TensorDict:
        return (self._ddp[0] if self.training and torch.is_grad_enabled() else self.loss)(td)


W = torch.tensor([[1.0], [-2.0], [0.5], [3.0]])


def sample(batch: int = 16) -> TensorDict:
    x = torch.randn(batch, 4)
    return TensorDict({"x": x, "y": x @ W}, [batch])


class TinyRun:
    """A model, its optimiser and run state, trained by :func:`train_loop`; ``history``: each step's metrics."""

    def __init__(self, model: nn.Module, cfg: TrainConfig, out: Path, sample_fn=sample, val=None,
                 dist_info: DistInfo | None = None, on_step=None, save=None, load=None) -> None:
        self.model, self.cfg, self.out, self.sample, self.on_step = model, cfg, Path(out), sample_fn, on_step
        self.val = val or (lambda: [sample(32)])
        self.dist = dist_info or DistInfo()
        self.loss = Parallel(model, self.dist)
        self.params = list(model.parameters())
        self.optimizer = make_optimizer(self.params, cfg)
        self.scheduler = make_scheduler(self.optimizer, cfg)
        self.run = RunState(self.out, self.optimizer, self.scheduler, save or (lambda d: None),
                            load or (lambda d: None), self.dist, cfg.keep_checkpoints)
        self.history: list[dict[str, float]] = []

    def fit(self, resume: bool = False) -> dict[str, Any]:
        logger = make_logger(self.cfg.logger, self.out / "logs", "train") if self.dist.is_main else None
        summary, self.history = train_loop(self.run, self.loss, self.params, self.sample, self.val, self.cfg,
                                           "train", self.dist, logger, resume=resume, on_step=self.on_step)
        return summary


def make_trainer(out: Path, cfg: TrainConfig, dist_info: DistInfo | None = None, on_step=None) -> TinyRun:
    torch.manual_seed(0)
    model = MSELoss()

    def save(d: Path) -> None:
        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(d / "model.safetensors"))

    def load(d: Path) -> None:
        model.load_state_dict(load_file(str(d / "model.safetensors")))

    return TinyRun(model, cfg, out, dist_info=dist_info, on_step=on_step, save=save, load=load)


if __name__ == "__main__":  # torchrun entry: python -m torch.distributed.run ... tiny_regression.py OUT
    info = init_distributed()
    out = Path(sys.argv[1])
    cfg = TrainConfig(steps=6, ckpt_every=3, val_every=3, log_every=1)
    trainer = make_trainer(out, cfg, info)
    grads: list[list[float]] = []
    orig = trainer.optimizer.step

    def step_and_record(*a, **k):
        grads.append([float(p.grad.abs().sum()) for p in trainer.params])
        return orig(*a, **k)

    trainer.optimizer.step = step_and_record  # type: ignore[method-assign]
    trainer.fit()
    flat = torch.cat([p.detach().reshape(-1) for p in trainer.params])
    torch.save({"params": flat, "grads": torch.tensor(grads)}, out / f"rank{info.rank}.pt")
