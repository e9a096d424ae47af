"""A ``ParallelEnv`` whose parent process blocks instead of spinning while the workers step.

TorchRL 0.15's shared-memory path busy-waits on the workers' done flags. With as many workers as
cores (2 here) the spinning parent takes a core from the workers, so 2 workers ran at 0.7x one
process; polling with short sleeps still woke the parent thousands of times a second on a core a
worker was using. Here each worker's done flag also releases a semaphore, so the parent sleeps in
the kernel until a worker finishes (see docs/BENCHMARKS.md, "Env").
"""

from __future__ import annotations

import multiprocessing as mp
import time

from torchrl.envs import ParallelEnv

HEALTH_S = 0.05  # how often a waiting parent checks that its workers are alive


class WakingFlags:
    """TorchRL's shared done flags (one byte per worker), where setting a flag also wakes the parent.

    The flags stay the truth; a semaphore release is only a wake-up, so a stale one costs the
    parent one extra look at the flags and never a wrong answer."""

    def __init__(self, flags, ctx) -> None:  # noqa: ANN001 - an mp.RawArray and an mp context
        self.flags = flags
        self.wake = [ctx.Semaphore(0) for _ in range(len(flags))]

    def __len__(self) -> int:
        return len(self.flags)

    def __getitem__(self, i: int) -> int:
        return self.flags[i]

    def __setitem__(self, i: int, value: int) -> None:
        self.flags[i] = value
        if value:
            self.wake[i].release()


class SleepyParallelEnv(ParallelEnv):
    @property
    def _shm_done_flags(self) -> WakingFlags | None:
        return self.__dict__.get("_waking_flags")

    @_shm_done_flags.setter
    def _shm_done_flags(self, flags) -> None:  # noqa: ANN001 - what ParallelEnv._start_workers makes
        ctx = mp.get_context(self._mp_start_method) if self._mp_start_method else mp.get_context()
        self.__dict__["_waking_flags"] = WakingFlags(flags, ctx)

    def _wait_for_workers(self, workers_range) -> None:  # noqa: ANN001 - torchrl signature
        if not self._use_buffers:
            return super()._wait_for_workers(workers_range)
        flags, index = self._shm_done_flags, self._worker_indices
        deadline = time.monotonic() + self.BATCHED_PIPE_TIMEOUT
        for i in workers_range:
            w = index[i]
            while not flags[w]:
                if flags.wake[w].acquire(timeout=HEALTH_S):
                    continue
                if not self._workers[i].is_alive():
                    try:
                        self._shutdown_workers()
                    finally:
                        raise RuntimeError(f"ParallelEnv worker {i} died")
                if time.monotonic() > deadline:
                    raise RuntimeError(
                        f"workers did not finish within {self.BATCHED_PIPE_TIMEOUT} s "
                        "(raise BATCHED_PIPE_TIMEOUT to wait longer)"
                    )
        for i in workers_range:
            flags[index[i]] = 0


def without_strings(env):  # noqa: ANN001, ANN201 - any TorchRL env
    """``env`` without its string observations. A NonTensor entry makes ``ParallelEnv`` pickle it
    through a pipe on every step, in both directions; a worker whose strings are known to the parent
    (data collection: one task per worker) does not need to send them."""
    from torchrl.envs import ExcludeTransform, TransformedEnv

    from di2_trl import keys

    return TransformedEnv(env, ExcludeTransform(keys.INSTRUCTION, keys.TASK_NAME))
