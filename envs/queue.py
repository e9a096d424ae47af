"""An env that runs a queue of ``(task, initial state)`` episodes, one per reset, switching task envs
as the queue moves on — so that one set of worker processes serves many tasks (evaluation over a
suite, demonstration collection) instead of a ``ParallelEnv`` per task."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import NonTensor, Unbounded
from torchrl.envs import EnvBase

from di2_trl import keys

# (task, the initial states it will be reset to, in order) -> that task's env
TaskEnvFactory = Callable[[str, Sequence[int]], EnvBase]
# int64 []: with ``EpisodeQueueEnv(..., ids=)``, the id of the queue entry the step belongs to
QUEUE_ITEM = "queue_item"


def split_queue(items: Sequence[Any], workers: int) -> list[list[Any]]:
    """Dealt shares: item ``i`` goes to worker ``i % workers``, in order. An evaluation's queue is sorted by task
    and its tasks' episodes differ in length several-fold (a failed two-step task runs to its 320-step limit, a
    solved pick-and-place ends in ~100), so contiguous shares left the env holding the long task working alone
    at the end: 58-61 % of the envs' time was useful in the study's evaluations, 91-93 % dealt (measured on its
    seed-0 episodes, docs/BENCHMARKS.md). Each env then switches task envs once per task (~0.07 s each)."""
    workers = max(1, min(workers, len(items)))
    return [list(items[w::workers]) for w in range(workers)]


def split_slots(items: Sequence[Any], workers: int, envs_per_worker: int) -> tuple[int, list[list[Any]]]:
    """``(k, shares)`` for ``min(workers, len(items))`` workers of ``k`` envs each, with ``k`` at most
    ``envs_per_worker`` and small enough that every env gets a share from the start; share ``s``
    goes to worker ``s // k``, env ``s % k``."""
    w = max(1, min(workers, len(items)))
    k = max(1, min(envs_per_worker, len(items) // w))
    return k, split_queue(items, w * k)


class EpisodeQueueEnv(EnvBase):
    """Runs ``queue`` through task envs made by ``factory``; after the queue, the last episode is
    repeated (a collector or the caller discards those). Specs are the task-independent ones: depth
    bounds and strings vary per task, shapes do not. ``strings=False`` for task envs that output no
    instruction / task name (``envs.make_env(..., strings=False)``). ``ids`` (one int per queue entry):
    every step then carries its entry's id as ``QUEUE_ITEM`` (a repeat carries the last one's)."""

    def __init__(self, queue: Sequence[tuple[str, int]], factory: TaskEnvFactory, *, strings: bool = True,
                 threads: int | None = None, ids: Sequence[int] | None = None) -> None:
        super().__init__(device="cpu", batch_size=torch.Size([]))
        if not queue:
            raise ValueError(f"{type(self).__name__} needs at least one (task, init_seed)")
        if ids is not None and len(ids) != len(queue):
            raise ValueError(f"{type(self).__name__}: {len(ids)} ids for {len(queue)} queue entries")
        self._ids = None if ids is None else [int(i) for i in ids]
        if threads is not None:  # in a worker process: several of them share the machine's cores
            torch.set_num_threads(threads)
        self._queue = [(str(t), int(s)) for t, s in queue]
        self._factory = factory
        self._strings = strings
        self._pos = -1
        self._task: str | None = None
        self._env: EnvBase | None = None
        self._make_specs(self._open(self._queue[0][0], 0))

    @property
    def position(self) -> int:
        """Index in the queue of the current episode (-1 before the first reset)."""
        return self._pos

    def _open(self, task: str, pos: int) -> EnvBase:
        """The env of ``task`` whose own init-seed queue is this task's remaining episodes from ``pos``."""
        if self._task != task or self._env is None:
            if self._env is not None:
                self._env.close()
            self._env = self._factory(task, [s for t, s in self._queue[pos:] if t == task])
            self._task = task
        return self._env

    def _make_specs(self, env: EnvBase) -> None:
        obs = env.observation_spec.clone()
        for k in list(obs.keys(True, True)):
            if isinstance(k, tuple) and k[0] == keys.DEPTH:
                old = obs[k]
                obs[k] = Unbounded(old.shape, dtype=old.dtype)
        if self._strings:
            for k in (keys.INSTRUCTION, keys.TASK_NAME):
                obs[k] = NonTensor(shape=(), example_data="")
        if self._ids is not None:
            obs[QUEUE_ITEM] = Unbounded((), dtype=torch.int64)
        self.observation_spec = obs
        self.action_spec = env.action_spec.clone()
        self.reward_spec = env.reward_spec.clone()
        self.done_spec = env.done_spec.clone()

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        if self._pos + 1 < len(self._queue):
            self._pos += 1
        else:
            self._task = None  # a repeat of the last episode: a fresh env with that one initial state
        task, seed = self._queue[self._pos]
        td = self._open(task, self._pos).reset()
        got = int(td.get(keys.INIT_SEED))
        if got != seed:  # the task env's queue and ours went out of step: never mislabel an episode
            raise RuntimeError(f"{task}: expected initial state {seed}, the env reset to {got}")
        return self._tag(td)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._env is None:
            raise RuntimeError(f"{type(self).__name__}: step() after close()")
        return self._tag(self._env._step(tensordict))

    def _tag(self, td: TensorDictBase) -> TensorDictBase:
        if self._ids is not None:
            td.set(QUEUE_ITEM, torch.tensor(self._ids[self._pos], dtype=torch.int64))
        return td

    def _set_seed(self, seed: int | None) -> None:  # the queue fixes every initial state
        return None

    def close(self, *, raise_if_closed: bool = True) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None
        super().close(raise_if_closed=raise_if_closed)
