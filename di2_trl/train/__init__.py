"""Generic imitation-training machinery shared by every recipe: loop, state, logging, DDP."""

from di2_trl.train.config import OptimConfig, TrainConfig
from di2_trl.train.trainer import Trainer

__all__ = ["OptimConfig", "TrainConfig", "Trainer"]
