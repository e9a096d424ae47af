"""A small real regression problem for exercising the generic trainer (and its DDP path)."""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from tensordict import TensorDict
from torch import nn

from di2_trl.train import TrainConfig, Trainer
from di2_trl.train.distributed import DistInfo, init_distributed


class MSELoss(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(4, 16), nn.Tanh(), nn.Linear(16, 1))

    def forward(self, td: TensorDict) -> TensorDict:
        return TensorDict({"loss_mse": ((self.net(td["x"]) - td["y"]) ** 2).mean()}, [])


W = torch.tensor([[1.0], [-2.0], [0.5], [3.0]])


def sample(batch: int = 16) -> TensorDict:
    x = torch.randn(batch, 4)
    return TensorDict({"x": x, "y": x @ W}, [batch])


def make_trainer(out: Path, cfg: TrainConfig, dist_info: DistInfo | None = None, on_step=None) -> Trainer:
    torch.manual_seed(0)
    model = MSELoss()

    def save(d: Path) -> None:
        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(d / "model.safetensors"))

    def load(d: Path) -> None:
        model.load_state_dict(load_file(str(d / "model.safetensors")))

    return Trainer(
        model, list(model.parameters()), sample, cfg, out, save_model=save, load_model=load,
        val_batches=lambda: [sample(32)], dist_info=dist_info, on_step=on_step,
    )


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
