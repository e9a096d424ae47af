"""Env speed: steps/s of one process (both cameras, RGB + depth at 128x128, expert acting) and
ParallelEnv scaling with 2 workers.

    python bench/bench_env.py [--task goal/red_cube_on_plate] [--steps 400] [--size 128] [--envs-per-worker 4]

``--envs-per-worker K`` also runs each worker as a ``SerialEnv`` of K envs (ParallelEnv of 2 workers,
batch [2, K]), against one process stepping a ``SerialEnv`` of K envs: one message then carries K
env steps, so the parent's share of each step shrinks.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def make(task: str, size: int, render: bool = True):
    import envs

    return envs.make_env(task, envs.EnvConfig(height=size, width=size, render=render), expert=True)


class _Factory:
    """Picklable env constructor for spawned ParallelEnv workers; ``strings=False`` drops the
    instruction / task-name strings from the worker's output, as data collection does."""

    def __init__(self, task: str, size: int, strings: bool = True) -> None:
        self.task, self.size, self.strings = task, size, strings

    def __call__(self):
        import torch

        torch.set_num_threads(1)
        env = make(self.task, self.size)
        if self.strings:
            return env
        from envs.parallel import without_strings

        return without_strings(env)


class _SerialFactory:
    """A worker holding ``k`` envs (a ``SerialEnv``), without their strings."""

    def __init__(self, k: int, task: str, size: int) -> None:
        self.k, self.inner = k, _Factory(task, size, strings=False)

    def __call__(self):
        from torchrl.envs import SerialEnv

        return SerialEnv(self.k, self.inner)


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


def _alone(task: str, size: int, steps: int, out) -> None:  # noqa: ANN001 - an mp queue
    import torch

    torch.set_num_threads(1)
    env = make(task, size)
    out.put(steps / run(env, steps)[0])


def independent(task: str, size: int, steps: int) -> float:
    """Summed steps/s of two separate processes that each step their own env: what 2 cores give
    with no communication at all."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    procs = [ctx.Process(target=_alone, args=(task, size, steps // 2, q)) for _ in range(2)]
    for p in procs:
        p.start()
    rates = [q.get() for _ in procs]
    for p in procs:
        p.join()
    return sum(rates)


def main() -> int:
    import torch

    from envs.parallel import SleepyParallelEnv

    torch.set_num_threads(1)
    load = os.getloadavg()[0]
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="goal/red_cube_on_plate")
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--envs-per-worker", type=int, default=4, help="K for the SerialEnv-per-worker rows; 0: skip")
    a = p.parse_args()

    env = make(a.task, a.size)
    dt, cpu = run(env, a.steps)
    single, single_cpu = a.steps / dt, a.steps / cpu
    env.close()
    phys = make(a.task, a.size, render=False)
    physics_only = a.steps / run(phys, a.steps)[0]

    par = {}
    for strings in (True, False):
        penv = SleepyParallelEnv(2, _Factory(a.task, a.size, strings), mp_start_method="spawn")
        penv.set_seed(0)
        dt2, _ = run(penv, a.steps // 2)
        par[strings] = 2 * (a.steps // 2) / dt2
        penv.close()
    k = a.envs_per_worker
    if k > 0:
        ser = _SerialFactory(k, a.task, a.size)()
        ser_rate = k * (a.steps // k) / run(ser, a.steps // k)[0]
        ser.close()
        penv = SleepyParallelEnv(2, _SerialFactory(k, a.task, a.size), mp_start_method="spawn")
        penv.set_seed(0)
        n = a.steps // (2 * k)
        par_k = 2 * k * n / run(penv, n)[0]
        penv.close()
    ceiling = independent(a.task, a.size, a.steps)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, MUJOCO_GL="
          f"{os.environ.get('MUJOCO_GL')}")
    print(f"task {a.task}, cameras front+wrist, RGB+depth {a.size}x{a.size}, expert acting")
    print(f"load average before: {load:.1f} (other processes share these cores)")
    print(f"one process:          {single:7.1f} env steps/s (per CPU-second: {single_cpu:.1f})")
    print(f"one process, no render: {physics_only:5.1f} env steps/s")
    print(f"LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS')} (llvmpipe rasteriser threads)")
    for strings, label in ((True, "ParallelEnv 2 workers"), (False, "  without the strings")):
        note = "; as `di2 collect` runs it" if not strings else ""
        print(f"{label:22s} {par[strings]:7.1f} env steps/s ({par[strings] / single:.2f}x one process{note})")
    if k > 0:
        print(f"one process, SerialEnv of {k}: {ser_rate:5.1f} env steps/s")
        print(f"ParallelEnv 2 workers x SerialEnv of {k}, no strings: {par_k:5.1f} env steps/s "
              f"({par_k / single:.2f}x one process, {par_k / ser_rate:.2f}x one process with the same {k} envs)")
    print(f"2 independent processes: {ceiling:5.1f} env steps/s ({ceiling / single:.2f}x; no ParallelEnv: the "
          "machine's ceiling)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
