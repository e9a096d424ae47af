"""An exponential moving average of the trained weights (``train.ema_decay``), the weights a run ships.

torch's :class:`~torch.optim.swa_utils.AveragedModel` with :func:`~torch.optim.swa_utils.get_ema_multi_avg_fn`
holds the average of the parameters of the modules a stage trains: after the first optimiser step it is a copy of
them, after each later one ``ema = d · ema + (1 − d) · live``. Buffers (the codebook's usage statistics, running
norms) are not averaged: the shipped weights carry the live ones.

What a run writes with it on: the step checkpoints' and the final ``model/`` weights are the averaged ones (what
``di2 eval`` evaluates and the next stage starts from), and so is what validation measures; the live parameters that
training continues from, and the number of updates, go in the verified training state
(:mod:`di2_trl.train.state`, under ``live/`` and ``ema/``). A resume loads the checkpoint's (averaged) weights as
the average and the state's ``live/`` ones as the weights to train, so it continues the same average exactly.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping
from pathlib import Path

import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from di2_trl.tensors import CheckpointError
from di2_trl.train.state import EMA_PREFIX, LIVE_PREFIX

LIVE = LIVE_PREFIX  # the training state's tensors of the live parameters (the checkpoint holds the averaged ones)
COUNT = f"{EMA_PREFIX}n_averaged"  # the number of averaged updates (one per optimiser step)


class WeightAverage:
    """The EMA of the parameters of ``modules`` (the trained modules of a stage, by name) with decay ``decay``."""

    def __init__(self, modules: Mapping[str, nn.Module], decay: float) -> None:
        if not 0.0 < decay < 1.0:
            raise ValueError(f"train.ema_decay must lie in (0, 1) to average (0 turns it off), got {decay}")
        # a container only: the chains keep owning the modules; AveragedModel deep-copies them once
        self.live = nn.ModuleDict(dict(sorted(modules.items())))
        self.averaged = AveragedModel(self.live, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=False)
        self.averaged.requires_grad_(False)
        self.decay = decay

    def _pairs(self) -> Iterator[tuple[str, nn.Parameter, nn.Parameter]]:
        for (name, live), avg in zip(self.live.named_parameters(), self.averaged.module.parameters(), strict=True):
            yield name, live, avg

    @torch.no_grad()
    def update(self) -> None:
        """One update, after an optimiser step."""
        self.averaged.update_parameters(self.live)

    @property
    def n_averaged(self) -> int:
        return int(self.averaged.n_averaged)

    @contextlib.contextmanager
    def shipped(self) -> Iterator[None]:
        """Inside the block the live modules hold the averaged parameters (their own buffers), for a checkpoint to
        save or validation to measure; after it, their live parameters again, exactly. Before the first update
        there is no average: the live weights are the shipped ones."""
        if self.n_averaged == 0:
            yield
            return
        kept = [live.detach().clone() for _, live, _ in self._pairs()]
        try:
            with torch.no_grad():
                for _, live, avg in self._pairs():
                    live.copy_(avg)
            yield
        finally:
            with torch.no_grad():
                for (_, live, _), own in zip(self._pairs(), kept, strict=True):
                    live.copy_(own)

    def state(self) -> dict[str, torch.Tensor]:
        """The training state's part (``live/<module>.<param>``, ``ema/n_averaged``); the averaged parameters are
        the checkpoint's weights."""
        out = {f"{LIVE}{name}": live.detach().cpu().contiguous().clone() for name, live, _ in self._pairs()}
        out[COUNT] = self.averaged.n_averaged.detach().cpu().clone()
        return out

    @torch.no_grad()
    def restore(self, state: Mapping[str, torch.Tensor], step: int, source: str | Path) -> None:
        """Resume from a step checkpoint whose (averaged) weights the live modules hold now, with its training state
        ``state``: they become the average, ``live/*`` the live parameters, ``ema/n_averaged`` the count."""
        names = [name for name, _, _ in self._pairs()]
        saved = {k[len(LIVE):] for k in state if k.startswith(LIVE)}
        if COUNT not in state:
            raise CheckpointError(f"{source}: no weight average (ema/n_averaged) in its training state; it was "
                                  "saved with train.ema_decay=0: resume it with that, or start over")
        missing, unexpected = sorted(set(names) - saved), sorted(saved - set(names))
        if missing or unexpected:
            raise CheckpointError(f"{source}: the live weights of its training state do not match the averaged "
                                  f"modules ({sorted(self.live)}): missing {missing}, unexpected {unexpected}")
        count = int(state[COUNT])
        if count != step:
            raise CheckpointError(f"{source}: its weight average has {count} updates, the state is at step {step}; "
                                  "refusing to resume from a state that disagrees with itself")
        for name, live, avg in self._pairs():
            value = state[f"{LIVE}{name}"]
            if value.shape != live.shape or value.dtype != live.dtype:
                raise CheckpointError(f"{source}: live weight {name} is {value.dtype} {list(value.shape)}, the model's "
                                      f"{live.dtype} {list(live.shape)}")
            avg.copy_(live)  # the checkpoint's weights are the average
            live.copy_(value)
        self.averaged.n_averaged.fill_(count)


@contextlib.contextmanager
def shipped_weights(average: WeightAverage | None) -> Iterator[None]:
    """:meth:`WeightAverage.shipped`, or nothing without an average."""
    if average is None:
        yield
    else:
        with average.shipped():
            yield


__all__ = ["COUNT", "LIVE", "WeightAverage", "shipped_weights"]
