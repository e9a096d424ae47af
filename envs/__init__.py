"""Panda-like tabletop task suites as TorchRL envs, with scripted experts."""

from __future__ import annotations

import importlib
import os
from typing import Any

# EGL renders headless with the machine's Mesa; must be set before mujoco is imported
os.environ.setdefault("MUJOCO_GL", "egl")
# llvmpipe rasterises in the calling thread: its rasteriser threads cost more than they save at 128 px
# (one process: 138 steps/s with Mesa's default, 200-240 with 1 thread, 260-300 with none) and
# oversubscribe the cores when envs run in parallel workers
os.environ.setdefault("LP_NUM_THREADS", "0")

# the names below are imported on first use (PEP 562): `di2 tasks` and `di2 --help` read the task table without
# paying for torch, TorchRL and MuJoCo
_LAZY = {
    "EnvConfig": "di2_trl.envs.env",
    "TabletopEnv": "di2_trl.envs.env",
    "make_env": "di2_trl.envs.env",
    "ExpertPolicy": "di2_trl.envs.experts",
    "SleepyParallelEnv": "di2_trl.envs.parallel",
    "get_task": "di2_trl.envs.tasks",
    "list_suites": "di2_trl.envs.tasks",
    "list_tasks": "di2_trl.envs.tasks",
    "TaskSpec": "di2_trl.envs.tasks.spec",
    "VectorEnv": "di2_trl.envs.vector",
    "make_vector_env": "di2_trl.envs.vector",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})


__all__ = [
    "EnvConfig",
    "ExpertPolicy",
    "SleepyParallelEnv",
    "TabletopEnv",
    "TaskSpec",
    "VectorEnv",
    "get_task",
    "list_suites",
    "list_tasks",
    "make_env",
    "make_vector_env",
]
