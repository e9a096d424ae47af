"""A ``ParallelEnv`` whose parent process sleeps instead of spinning while the workers step.

TorchRL 0.15's shared-memory path busy-waits on the workers' done flags. With as many workers as
cores (2 here) the spinning parent takes a core from the workers, so 2 workers ran at 0.7x one
process. Polling with short sleeps gives the core back (see docs/BENCHMARKS.md, "Env").
"""

from __future__ import annotations

import time

from torchrl.envs import ParallelEnv

POLL_S = 2e-4  # well under a 128 px render (~1.5 ms), so stepping latency barely changes


class SleepyParallelEnv(ParallelEnv):
    def _wait_for_workers(self, workers_range) -> None:  # noqa: ANN001 - torchrl signature
        if not self._use_buffers:
            return super()._wait_for_workers(workers_range)
        flags, index = self._shm_done_flags, self._worker_indices
        deadline = time.time() + self.BATCHED_PIPE_TIMEOUT
        while not all(flags[index[i]] for i in workers_range):
            time.sleep(POLL_S)
            if time.time() > deadline:
                raise RuntimeError(
                    f"workers did not finish within {self.BATCHED_PIPE_TIMEOUT} s "
                    "(raise BATCHED_PIPE_TIMEOUT to wait longer)"
                )
            dead = [i for i in workers_range if not flags[index[i]] and not self._workers[i].is_alive()]
            if dead:
                try:
                    self._shutdown_workers()
                finally:
                    raise RuntimeError(f"ParallelEnv worker {dead[0]} died")
        for i in workers_range:
            flags[index[i]] = 0


def without_strings(env):  # noqa: ANN001, ANN201 - any TorchRL env
    """``env`` without its string observations. A NonTensor entry makes ``ParallelEnv`` pickle it
    through a pipe on every step, in both directions; a worker whose strings are known to the parent
    (data collection: one task per worker) does not need to send them."""
    from torchrl.envs import ExcludeTransform, TransformedEnv

    from di2_trl import keys

    return TransformedEnv(env, ExcludeTransform(keys.INSTRUCTION, keys.TASK_NAME))
