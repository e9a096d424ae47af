"""Several independent envs stepped in turn in one process, as one env of batch ``[K]``.

TorchRL's ``SerialEnv`` does the same through shared buffers: each step it writes every sub-env's
output into them, then clones them. Here each step's outputs are stacked once into fresh tensors.
As the worker of a ``ParallelEnv``, one message then carries ``K`` env steps, so the parent's
share of each step (waking the workers, copying their outputs) is paid once per ``K`` steps
(docs/BENCHMARKS.md, "Env").
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase


def _leaf_signature(spec: Any) -> dict:
    return {k: (tuple(v.shape), v.dtype) for k, v in spec.items(True, True)}


class VectorEnv(EnvBase):
    """``K`` batch-``[]`` envs, made by ``env_fns``, as one env of batch ``[K]``.

    The sub-envs must share their spec keys, shapes and dtypes; the batched specs are the first
    one's, expanded (so bounds that differ between tasks are the first task's: for a batch of
    different tasks use :class:`envs.queue.EpisodeQueueEnv` sub-envs, whose specs are
    task-independent). Partial resets (``"_reset"`` of shape ``[K, 1]``) reset only those sub-envs.
    ``set_seed(s)`` seeds the sub-envs in turn as ``SerialEnv`` does (each gets the seed the
    previous one returns), so their random streams differ."""

    def __init__(self, env_fns: Sequence[Callable[[], EnvBase]]) -> None:
        if not env_fns:
            raise ValueError("VectorEnv needs at least one env constructor")
        subs = [fn() for fn in env_fns]
        first = subs[0]
        for i, e in enumerate(subs):
            if e.batch_size != torch.Size([]):
                raise ValueError(f"VectorEnv sub-env {i} has batch size {list(e.batch_size)}; expected []")
            for name in ("full_observation_spec", "full_action_spec", "full_done_spec", "full_reward_spec",
                         "full_state_spec"):
                want, got = _leaf_signature(getattr(first, name)), _leaf_signature(getattr(e, name))
                if got != want:
                    bad = sorted(str(k) for k in set(want) ^ set(got) | {k for k in want if got.get(k) != want[k]})
                    raise ValueError(f"VectorEnv sub-env {i}: {name} differs from sub-env 0's at {bad}")
        k = len(subs)
        super().__init__(device=first.device, batch_size=torch.Size([k]))
        self._envs = subs
        self.full_observation_spec = first.full_observation_spec.expand(k).clone()
        self.full_action_spec = first.full_action_spec.expand(k).clone()
        self.full_reward_spec = first.full_reward_spec.expand(k).clone()
        self.full_done_spec = first.full_done_spec.expand(k).clone()
        self.full_state_spec = first.full_state_spec.expand(k).clone()
        self._in_keys = [*first.full_action_spec.keys(True, True), *first.full_state_spec.keys(True, True)]
        # each sub-env's last reset output: the placeholder for a sub-env that a partial reset skips
        # (EnvBase.reset puts the caller's own values back at those positions)
        self._last_reset: list[TensorDictBase | None] = [None] * k

    @property
    def envs(self) -> list[EnvBase]:
        return list(self._envs)

    @property
    def num_envs(self) -> int:
        return len(self._envs)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        ins = tensordict.select(*self._in_keys, strict=False).unbind(0)
        return self._stack([e._step(td) for e, td in zip(self._envs, ins, strict=True)])

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        k = len(self._envs)
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        todo = [True] * k if mask is None else mask.reshape(k, -1).any(-1).tolist()
        outs = []
        for i, e in enumerate(self._envs):
            if todo[i] or self._last_reset[i] is None:
                self._last_reset[i] = e.reset(**kwargs)
            outs.append(self._last_reset[i])
        return self._stack(outs)

    def _stack(self, outs: list[TensorDictBase]) -> TensorDictBase:
        # every output is made device-less before the stack and given this env's device after it. A collector
        # clears its carrier's device in place, and that carrier holds the string leaves of the cached reset
        # outputs (`_last_reset`), so a partial reset would otherwise stack device-less leaves with fresh ones
        # (tensordict: "devices differ"); and a ParallelEnv that caches a reset output and merges a step output
        # refuses to mix devices
        out = torch.stack([o.clear_device_() for o in outs])
        return out.to(self.device) if self.device is not None else out

    def _set_seed(self, seed: int | None) -> None:
        for e in self._envs:
            seed = e.set_seed(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        for e in self._envs:
            if not e.is_closed:
                e.close()
        super().close(raise_if_closed=raise_if_closed)


def make_vector_env(
    task: str,
    config: Any = None,
    num_envs: int = 4,
    *,
    seed: int | None = None,
    init_seeds: Sequence[Sequence[int]] | None = None,
    expert: bool = False,
    strings: bool = True,
) -> VectorEnv:
    """``num_envs`` envs of task ``"suite/task"`` as one env of batch ``[num_envs]``; ``init_seeds``,
    if given, is one queue of initial states per env (see :func:`envs.make_env`)."""
    from di2_trl.envs.env import make_env

    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    if init_seeds is not None and len(init_seeds) != num_envs:
        raise ValueError(f"init_seeds needs one queue per env: got {len(init_seeds)} for num_envs={num_envs}")
    fns = [functools.partial(make_env, task, config, expert=expert, strings=strings,
                             init_seeds=None if init_seeds is None else list(init_seeds[i]))
           for i in range(num_envs)]
    env = VectorEnv(fns)
    if seed is not None:
        env.set_seed(seed)
    return env
