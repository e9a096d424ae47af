"""A ``ParallelEnv`` whose parent process blocks instead of spinning while the workers step.

TorchRL 0.15's shared-memory path busy-waits on the workers' done flags. With as many workers as
cores (2 here) the spinning parent takes a core from the workers, so 2 workers ran at 0.7x one
process; polling with short sleeps still woke the parent thousands of times a second on a core a
worker was using. Here each worker's done flag also releases a semaphore, so the parent sleeps in
the kernel until a worker finishes (see docs/BENCHMARKS.md, "Env").

The parent wakes its workers one after the other through pipes. Linux treats a pipe write as a
"sync" wake-up (the writer is expected to sleep next), so a woken worker lands on, and preempts,
the parent's own core while it still has the other workers to wake. Workers therefore run under
``SCHED_BATCH`` (which never preempts on wake-up and keeps their share of the CPU); optionally each
is pinned to its own core, so that two never queue on one core while another idles.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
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


class _SleepyMeta(type(ParallelEnv)):
    def __call__(cls, *args, **kwargs):  # noqa: ANN204 - torchrl's metaclass signature
        n = kwargs.get("num_workers", args[0] if args else None)
        if kwargs.get("serial_for_single") and n == 1:  # torchrl builds a SerialEnv: no worker processes
            kwargs.pop("batch_workers", None)
            kwargs.pop("pin_workers", None)
        return super().__call__(*args, **kwargs)


class SleepyParallelEnv(ParallelEnv, metaclass=_SleepyMeta):
    """``ParallelEnv`` with a blocking wait (:class:`WakingFlags`). ``batch_workers``: run the workers
    under ``SCHED_BATCH`` (Linux; ignored elsewhere). ``pin_workers``: pin worker ``i`` to the
    ``i``-th core this process may use (modulo their number); best with no more workers than cores
    and nothing else busy, so it is off by default."""

    def __init__(self, *args, batch_workers: bool = True, pin_workers: bool = False, **kwargs) -> None:
        self._batch_workers, self._pin_workers = batch_workers, pin_workers
        super().__init__(*args, **kwargs)

    def _start_workers(self) -> None:
        super()._start_workers()
        cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
        for i, proc in enumerate(self._workers):
            # the worker's env steps in its main thread, whose pid this is; a sandbox that forbids
            # these calls only loses the speed-up
            with contextlib.suppress(OSError):
                if self._batch_workers and hasattr(os, "SCHED_BATCH"):
                    os.sched_setscheduler(proc.pid, os.SCHED_BATCH, os.sched_param(0))
                if self._pin_workers and cpus:
                    os.sched_setaffinity(proc.pid, {cpus[i % len(cpus)]})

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
