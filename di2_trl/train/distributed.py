"""Data-parallel training with ``torchrun``: every rank samples its own batch, the loss module runs inside
``torch.nn.parallel.DistributedDataParallel`` (gloo for CPU tensors, NCCL for CUDA ones), and only rank 0
writes files.

Global batch: each of the ``world_size`` ranks draws ``train.batch_size`` windows per step with its own
sampler seed, and DDP averages the ranks' gradients, so one step follows the gradient of the mean loss over
``world_size × train.batch_size`` windows (exactly, for a loss that is a mean over equal-sized per-rank
batches). The learning rate and the step count are not scaled.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_distributed() -> DistInfo:
    """Join the process group that ``torchrun`` describes in the environment; single process otherwise.

    With CUDA, each rank takes the GPU ``LOCAL_RANK`` (so ``train.device=auto|cuda`` is the rank's own GPU) and
    collectives of CUDA tensors go through NCCL, those of CPU tensors (objects, metrics) through gloo."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    if not dist.is_initialized():
        backend = "gloo"
        if torch.cuda.is_available():
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")) % torch.cuda.device_count())
            backend = "cpu:gloo,cuda:nccl"
        dist.init_process_group(backend=backend)
    return DistInfo(rank=dist.get_rank(), world_size=dist.get_world_size())


def data_parallel(module: nn.Module, info: DistInfo) -> nn.Module:
    """``module`` in ``DistributedDataParallel`` when several ranks train, ``module`` itself otherwise.

    Call it after freezing (``requires_grad_(False)``): DDP syncs and averages only the parameters that
    require a gradient, so a frozen ViT or teacher costs no communication. Building it broadcasts rank 0's
    parameters and buffers, so every rank starts from the same weights. ``static_graph``: DDP finds in the
    first step which trainable parameters the loss does not reach (none in the recipes' stages, but a
    component given by import path may have some) instead of failing or searching the graph every step.
    Keep a reference to ``module`` for checkpoints: its ``state_dict`` keys have no ``module.`` prefix."""
    if not info.enabled:
        return module
    if not any(p.requires_grad for p in module.parameters()):
        raise ValueError(f"data_parallel: {type(module).__name__} has no parameter that requires a gradient")
    return DistributedDataParallel(module, static_graph=True)


def all_reduce_mean(value: float, info: DistInfo) -> float:
    if not info.enabled:
        return value
    t = torch.tensor([value], dtype=torch.float64)
    dist.all_reduce(t)
    return float(t.item() / info.world_size)


def gather_objects(obj: object, info: DistInfo) -> list[object]:
    if not info.enabled:
        return [obj]
    out: list[object] = [None] * info.world_size
    dist.all_gather_object(out, obj)
    return out


def barrier(info: DistInfo) -> None:
    if info.enabled:
        dist.barrier()
