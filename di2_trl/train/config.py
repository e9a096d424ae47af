from __future__ import annotations

import re
import typing
from dataclasses import dataclass, field
from typing import ClassVar, Literal

import torch

from di2_trl.config import Config


@dataclass
class OptimConfig(Config):
    BOUNDS: ClassVar[dict[str, str]] = {
        "lr": "(0, 10]",
        "weight_decay": "[0, 10]",
        "warmup_steps": "[0, inf)",
        "grad_clip": "[0, inf)",
        "min_lr_ratio": "[0, 1]",
        "cosine_steps": "[0, inf)",
    }
    name: Literal["adamw", "adam"] = "adamw"
    lr: float = 1e-4
    weight_decay: float = 0.1
    # which parameters AdamW decays: "release" — those the recipe names (the release's rule: the linear weights
    # of the gated cross-attention, di2_trl.policies.decayed_parameters), every other one gets none;
    # "all" — every trainable parameter (the behaviour before)
    decay: Literal["release", "all"] = "release"
    betas: tuple[float, float] = (0.9, 0.999)
    # after the linear warm-up (torch.optim.lr_scheduler, di2_trl.train.loop.make_scheduler): "constant" (the
    # release's) or "cosine", a cosine decay from lr to lr * min_lr_ratio at train.steps
    schedule: Literal["constant", "cosine"] = "constant"
    min_lr_ratio: float = 0.0
    # the step at which the cosine reaches its floor; 0: train.steps. A run may stop before it, part-way down, as
    # the first train.steps of the longer run: the shipped recipe does (the cosine over 12,000 steps, stopped at
    # 6,000), because policies annealed to the floor fine-tuned worse (MODEL_CARD.md). Never before train.steps:
    # past its end the cosine rises again
    cosine_steps: int = 0
    warmup_steps: int = 50
    grad_clip: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.lr <= 0:
            raise ValueError(f"optim.lr must be > 0, got {self.lr}")
        if self.warmup_steps < 0:
            raise ValueError(f"optim.warmup_steps must be >= 0, got {self.warmup_steps}")
        if not 0 <= self.min_lr_ratio <= 1:
            raise ValueError(f"optim.min_lr_ratio must lie in [0, 1], got {self.min_lr_ratio}")
        if self.cosine_steps < 0:
            raise ValueError(f"optim.cosine_steps must be >= 0 (0: train.steps), got {self.cosine_steps}")
        if not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"optim.betas must lie in [0, 1), got {list(self.betas)}")


@dataclass
class TrainConfig(Config):
    BOUNDS: ClassVar[dict[str, str]] = {
        "num_threads": "[0, 1024]",
        "val_batches": "[0, inf)",
        "ema_decay": "[0, 1)",
    }
    steps: int = 1000
    batch_size: int = 32
    ckpt_every: int = 250
    keep_checkpoints: int = 2
    val_every: int = 250
    val_batches: int = 4
    log_every: int = 10
    # TorchRL's loggers (di2_trl.train.logging); wandb and mlflow when their package is installed
    logger: Literal["csv", "tensorboard", "wandb", "mlflow", "none"] = "csv"
    seed: int = 0
    num_threads: int = 0  # 0: one per free core (di2_trl.resources.torch_threads); > 0 wins
    # same data, seed and thread count -> the same weights (torch.use_deterministic_algorithms, warn_only)
    deterministic: bool = True
    device: str = "auto"  # "auto": CUDA when available, else the CPU; "cpu", "cuda", "cuda:1"
    precision: Literal["fp32", "bf16"] = "fp32"  # bf16: autocast of the forward passes
    optim: OptimConfig = field(default_factory=OptimConfig)
    # an exponential moving average of the trained weights (torch.optim.swa_utils, di2_trl.train.average), updated
    # after every optimiser step: ema = d * ema + (1 - d) * live. Checkpoints hold (evaluate, ship) the averaged
    # weights, the training state the live ones. 0: off, the checkpoints hold the trained weights
    ema_decay: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if not re.fullmatch(r"auto|cpu|cuda(:\d+)?", self.device):
            raise ValueError(f"train.device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {self.device!r}")
        loggers = typing.get_args(typing.get_type_hints(TrainConfig)["logger"])
        if self.logger not in loggers:
            raise ValueError(f"train.logger must be one of {', '.join(loggers)}, got {self.logger!r}")
        for name in ("steps", "batch_size", "ckpt_every", "val_every", "log_every", "keep_checkpoints"):
            if getattr(self, name) <= 0:
                raise ValueError(f"train.{name} must be > 0, got {getattr(self, name)}")
        if 0 < self.optim.cosine_steps < self.steps:
            raise ValueError(f"train.optim.cosine_steps = {self.optim.cosine_steps} ends the cosine before train.steps "
                             f"= {self.steps}, after which it would rise again: set it to {self.steps} or more (0: "
                             "train.steps)")


def resolve_device(name: str) -> torch.device:
    """The device ``train.device`` names; ``cuda`` where there is none is a clear error, not a crash later."""
    if not re.fullmatch(r"auto|cpu|cuda(:\d+)?", name):
        raise ValueError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {name!r}")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device = {name!r}, but this machine has no CUDA device "
                             "(torch.cuda.is_available() is False); use cpu or auto")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"device = {name!r}, but only {torch.cuda.device_count()} CUDA device(s) exist")
    return dev
