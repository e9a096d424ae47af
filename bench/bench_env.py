"""Env speed: steps/s of one process (both cameras, RGB + depth at 128x128, expert acting) and
ParallelEnv scaling with 2 workers.

    python bench/bench_env.py [--task goal/red_cube_on_plate] [--steps 320] [--rounds 8] [--size 128]
                              [--envs-per-worker 4]

Every configuration is built first; then ``--rounds`` rounds each run ``--steps`` env steps of every
configuration in turn, and each ratio is taken against "one process" in the same round (this
machine's speed drifts by tens of percent from minute to minute; a round takes seconds). Each round
also runs two independent processes stepping their own envs, the most 2 cores give at that moment
(on this shared VM it ranged from 1.6x to 2.1x one process). Printed: median steps/s and the median
[min-max] of the per-round ratios.

The ParallelEnv rows are also compared with the same ParallelEnv of 1 worker (its scaling).
``--envs-per-worker K`` adds one process stepping ``K`` envs (``envs.VectorEnv``; TorchRL's
``SerialEnv`` for comparison) and 2 ParallelEnv workers each holding such a batch (ParallelEnv batch
``[2, K]``): one message then carries K env steps, so the parent's share of each step shrinks.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def make(task: str, size: int, render: bool = True, strings: bool = True):
    from di2_trl import envs
    return envs.make_env(task, envs.EnvConfig(height=size, width=size, render=render), expert=True,
                         strings=strings)


class _Factory:
    """Picklable env constructor for spawned ParallelEnv workers; ``strings=False`` drops the
    instruction / task-name strings from the env's output, as data collection does."""

    def __init__(self, task: str, size: int, strings: bool = True) -> None:
        self.task, self.size, self.strings = task, size, strings

    def __call__(self):
        import torch

        torch.set_num_threads(1)
        return make(self.task, self.size, strings=self.strings)


class _BatchFactory:
    """``k`` envs without their strings, as one env of batch ``[k]``: an ``envs.VectorEnv``, or
    TorchRL's ``SerialEnv`` with ``serial=True``."""

    def __init__(self, k: int, task: str, size: int, serial: bool = False) -> None:
        self.k, self.serial, self.inner = k, serial, _Factory(task, size, strings=False)

    def __call__(self):
        from torchrl.envs import SerialEnv

        from di2_trl.envs.vector import VectorEnv

        return SerialEnv(self.k, self.inner) if self.serial else VectorEnv([self.inner] * self.k)


def run(env, steps: int) -> tuple[float, float]:
    """(wall, CPU) seconds for ``steps`` expert steps, resetting finished episodes (after a warm-up).

    CPU time counts this process's threads only (for ParallelEnv, the parent): on a shared machine
    steps / CPU-seconds of one process estimates its speed on an idle core."""
    td = env.reset()
    for _ in range(5):  # warm-up: GL context, first renders
        td["action"] = td["expert_action"]
        _, td = env.step_and_maybe_reset(td)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        td["action"] = td["expert_action"]
        # resets only the workers whose episode ended
        _, td = env.step_and_maybe_reset(td)
    return time.perf_counter() - t0, time.process_time() - c0


def _alone(task: str, size: int, todo, out) -> None:  # noqa: ANN001 - mp queues
    import torch

    torch.set_num_threads(1)
    env = make(task, size)
    run(env, 5)
    while (steps := todo.get()) is not None:
        out.put(steps / run(env, steps)[0])
    env.close()


class Independent:
    """Two separate processes that each step their own env, on command: what the 2 cores give with
    no communication at all (the machine's ceiling for 2 workers), measured in every round."""

    def __init__(self, task: str, size: int) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self._todo = [ctx.Queue() for _ in range(2)]
        self._out = ctx.Queue()
        self._procs = [ctx.Process(target=_alone, args=(task, size, q, self._out)) for q in self._todo]
        for p in self._procs:
            p.start()

    def rate(self, env_steps: int) -> float:
        for q in self._todo:
            q.put(env_steps // 2)
        return sum(self._out.get() for _ in self._procs)

    def close(self) -> None:
        for q in self._todo:
            q.put(None)
        for p in self._procs:
            p.join()


def _rate(env, env_steps: int, width: int) -> float:
    steps = max(1, env_steps // width)
    return width * steps / run(env, steps)[0]


def main() -> int:
    import torch

    from di2_trl.envs.parallel import SleepyParallelEnv

    torch.set_num_threads(1)
    load = os.getloadavg()[0]
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="goal/red_cube_on_plate")
    p.add_argument("--steps", type=int, default=320, help="env steps per configuration per round")
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--envs-per-worker", type=int, default=4, help="K for the batched rows; 0: skip")
    a = p.parse_args()
    task, size, k = a.task, a.size, a.envs_per_worker

    def par(fn, n: int = 2, **kw):  # noqa: ANN001, ANN003, ANN202
        env = SleepyParallelEnv(n, fn, mp_start_method="spawn", **kw)
        env.set_seed(0)
        return env

    quiet = _Factory(task, size, strings=False)
    # label -> (env, env steps per call); ParallelEnv workers run under SCHED_BATCH unless said otherwise
    configs = {
        "one process": (make(task, size), 1),
        "one process, no strings": (make(task, size, strings=False), 1),
        "ParallelEnv 2 workers": (par(_Factory(task, size)), 2),
        "ParallelEnv 1 worker, no strings": (par(quiet, 1), 1),
        "ParallelEnv 2 workers, no strings": (par(quiet), 2),
        "ParallelEnv 2 workers, no strings, not SCHED_BATCH": (par(quiet, batch_workers=False), 2),
        "ParallelEnv 2 workers, no strings, pinned": (par(quiet, pin_workers=True), 2),
    }
    if k > 0:
        vec, ser = _BatchFactory(k, task, size), _BatchFactory(k, task, size, serial=True)
        configs |= {
            f"one process, VectorEnv of {k}": (vec(), k),
            f"one process, SerialEnv of {k}": (ser(), k),
            f"ParallelEnv 1 worker x VectorEnv of {k}": (par(vec, 1), k),
            f"ParallelEnv 2 workers x VectorEnv of {k}": (par(vec), 2 * k),
            f"ParallelEnv 2 workers x VectorEnv of {k}, pinned": (par(vec, pin_workers=True), 2 * k),
            f"ParallelEnv 2 workers x SerialEnv of {k}": (par(ser), 2 * k),
        }
    ceiling = "2 independent processes, no ParallelEnv (the ceiling)"
    pair = Independent(task, size)
    rates: dict[str, list[float]] = {name: [] for name in [*configs, ceiling]}
    try:
        for _ in range(a.rounds):
            for name, (env, width) in configs.items():
                rates[name].append(_rate(env, a.steps, width))
            rates[ceiling].append(pair.rate(a.steps))
    finally:
        for env, _ in configs.values():
            env.close()
        pair.close()
    phys = make(task, size, render=False)
    physics_only = a.steps / run(phys, a.steps)[0]
    phys.close()

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, MUJOCO_GL="
          f"{os.environ.get('MUJOCO_GL')}, LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS')}")
    print(f"task {task}, cameras front+wrist, RGB+depth {size}x{size}, expert acting")
    print(f"load average before: {load:.1f}; {a.rounds} rounds of {a.steps} env steps per configuration")
    base = rates["one process"]

    def ratio(num: list[float], den: list[float]) -> str:
        r = [x / y for x, y in zip(num, den, strict=True)]
        return f"{statistics.median(r):.2f}x [{min(r):.2f}-{max(r):.2f}]"

    for name, v in rates.items():
        extra = ""
        if name.startswith("ParallelEnv"):
            extra = f"; {ratio(v, rates[ceiling])} the ceiling"
        if k > 0 and name.startswith("ParallelEnv 2 workers x"):
            same = rates[name.replace("ParallelEnv 2 workers x", "one process,").removesuffix(", pinned")]
            extra += f"; {ratio(v, same)} one process with the same {k} envs"
        one_worker = name.replace("2 workers", "1 worker").removesuffix(", pinned")
        if name.startswith("ParallelEnv 2 workers") and one_worker in rates:
            extra += f"; {ratio(v, rates[one_worker])} 1 worker (scaling)"
        print(f"{name:54s} {statistics.median(v):6.1f} env steps/s  {ratio(v, base)} one process{extra}")
    print(f"{'one process, no rendering':54s} {physics_only:6.1f} env steps/s (measured once)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
