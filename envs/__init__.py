"""Panda-like tabletop task suites as TorchRL envs, with scripted experts."""

from __future__ import annotations

import os

# EGL renders headless with the machine's Mesa; must be set before mujoco is imported
os.environ.setdefault("MUJOCO_GL", "egl")
# llvmpipe rasterises in the calling thread: its rasteriser threads cost more than they save at 128 px
# (one process: 138 steps/s with Mesa's default, 200-240 with 1 thread, 260-300 with none) and
# oversubscribe the cores when envs run in parallel workers
os.environ.setdefault("LP_NUM_THREADS", "0")

from di2_trl.envs.env import EnvConfig, TabletopEnv, make_env  # noqa: E402
from di2_trl.envs.experts import ExpertPolicy  # noqa: E402
from di2_trl.envs.parallel import SleepyParallelEnv  # noqa: E402
from di2_trl.envs.tasks import get_task, list_suites, list_tasks  # noqa: E402
from di2_trl.envs.tasks.spec import TaskSpec  # noqa: E402
from di2_trl.envs.vector import VectorEnv, make_vector_env  # noqa: E402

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
