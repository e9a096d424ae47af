"""Panda-like tabletop task suites as TorchRL envs, with scripted experts."""

from __future__ import annotations

import os

# EGL renders headless with the machine's Mesa; must be set before mujoco is imported
os.environ.setdefault("MUJOCO_GL", "egl")
# Mesa's llvmpipe splits each frame over threads; at 128 px that costs more than it saves (measured
# 138 -> 240 steps/s in one process) and oversubscribes the cores when envs run in parallel workers
os.environ.setdefault("LP_NUM_THREADS", "1")

from envs.env import EnvConfig, TabletopEnv, make_env  # noqa: E402
from envs.experts import ExpertPolicy  # noqa: E402
from envs.parallel import SleepyParallelEnv  # noqa: E402
from envs.tasks import get_task, list_suites, list_tasks  # noqa: E402
from envs.tasks.spec import TaskSpec  # noqa: E402

__all__ = [
    "EnvConfig",
    "ExpertPolicy",
    "SleepyParallelEnv",
    "TabletopEnv",
    "TaskSpec",
    "get_task",
    "list_suites",
    "list_tasks",
    "make_env",
]
