"""Generic imitation-training machinery shared by every stage: the loop's helpers, state, logging, DDP. The one
loop is ``recipes/train_stage.py`` (:func:`di2_trl.recipes.train_stage.train_loop`)."""

from di2_trl.train.config import OptimConfig, TrainConfig

__all__ = ["OptimConfig", "TrainConfig"]
