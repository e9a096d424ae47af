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

``--ratio``: the env step evaluation runs against *bare MuJoCo* doing the same physics and the same renders.

    python bench/bench_env.py --ratio [--task base/stack_green_on_orange] [--size 64] [--steps 100] [--rounds 30]
                              [--modality rgb] [--envs-per-worker 1] [--against REV] [--profile-steps 300]

The env is evaluation's (``evaluation.rollout.TaskQueueEnv`` of ``make_task_env`` with ``InitTracker``: the
policy's history primer left out, its cost is the policy's; ``--envs-per-worker K``: ``InitTracker`` over a
``VectorEnv`` of K of them, as an evaluation worker of ``--envs-per-worker K`` steps them; times are per env
step), zero action, the step limit raised so that no reset falls in a timed window; ``--modality`` says what the
evaluated policy reads (``rgb``: the DI² RGB-only deployment). Bare MuJoCo is the task env(s) inside it,
stepped by hand between its steps: ``controller.apply`` +
``mj_step(nstep=substeps)`` + the same ``CameraRenderer.render`` call the env makes (RGB, and depth where the
env renders it), no TensorDict, no TorchRL; and the same with the RGB-D render (colour and depth read back:
the reference of issue 31, whatever the env reads). Each round times the three, step by step in turn, in a worker
process; printed: the per-round ratio env / bare, median [min-max], in the worker's CPU time (one thread, the
rasteriser included: LP_NUM_THREADS=0; on a shared machine it is steadier than wall time) and in wall time.
``--against REV`` runs a second worker on the tree of git revision ``REV`` (``git archive``, into a temporary
directory) in the same rounds: its ratio, and the env's speed here against there, per round (``--this REV2``:
REV2's tree stands for this one). Then a cProfile of ``--profile-steps`` env steps in a process of each tree,
its time grouped by where it goes.

    python bench/bench_env.py --same-as REV

checks that this tree's envs give exactly what revision ``REV``'s give: a short rollout (8 random actions, a
truncation and a reset) of the expert's env (RGB + depth), evaluation's RGB-only env and its RGB-D env with depth
noise; every entry of every output (keys, their order, dtypes, values bit for bit) and the specs. Exits 1 on
a difference.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_WORKER = next((f for f in ("--ratio-worker", "--dump-worker", "--profile-worker") if f in sys.argv), None)
if __name__ == "__main__" and _WORKER:  # a worker of --ratio / --same-as imports the tree it is given
    sys.path.insert(0, sys.argv[sys.argv.index(_WORKER) + 1])
else:
    sys.path.insert(0, str(ROOT))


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


RATIO_TASK = "base/stack_green_on_orange"
_READY = "RATIO-READY "
_TIMES = "RATIO-TIMES "
_PROFILE = "RATIO-PROFILE "


def _ratio_envs(task: str, size: int, modality: str, k: int = 1):  # noqa: ANN202 - TorchRL / MuJoCo objects
    """Evaluation's env of ``task`` (see ``--ratio``; ``k`` > 1: a ``VectorEnv`` of ``k`` queue envs, as a worker
    of ``--envs-per-worker k`` steps them), reset, and the task envs inside it (stepped by hand for bare MuJoCo)."""
    import functools

    from torchrl.envs import InitTracker, TransformedEnv

    from di2_trl import envs
    from di2_trl.envs.vector import VectorEnv
    from di2_trl.evaluation.rollout import TaskQueueEnv

    spec = envs.get_task(task)
    cfg = envs.EnvConfig(height=size, width=size, max_steps=100_000).to_dict()  # no reset in a timed window
    queues = [functools.partial(TaskQueueEnv, [(spec.name, spec.eval_seeds[i])], cfg, modality) for i in range(k)]
    base = queues[0]() if k == 1 else VectorEnv(queues)
    env = TransformedEnv(base, InitTracker())
    td = env.reset()
    inners = []
    for q in [base] if k == 1 else base._envs:
        inner = q._env
        while isinstance(inner, TransformedEnv):  # the depth keys' ExcludeTransform, where the tree has one
            inner = inner.base_env
        inners.append(inner)
    return env, td, inners


def _env_steps(env, td, n: int):  # noqa: ANN001, ANN202
    import torch

    zero = torch.zeros(env.action_spec.shape)
    for _ in range(n):
        td["action"] = zero
        _, td = env.step_and_maybe_reset(td)
    return td


def _bare_steps(inners, n: int, renderers=None) -> None:  # noqa: ANN001
    """Controller, physics and the renders the envs make (or ``renderers``'), nothing else."""
    import mujoco
    import numpy as np

    zero = np.zeros(7)
    for _ in range(n):
        for i, inner in enumerate(inners):
            inner.controller.apply(inner.data, zero)
            mujoco.mj_step(inner.model, inner.data, nstep=inner.config.substeps)
            (renderers[i] if renderers else inner._renderer).render(inner.data)


def _rgbd_renderers(inners):  # noqa: ANN001, ANN202
    """Renderers reading colour and depth (the issue's reference: bare physics + the RGB-D render), or None
    where the envs' own do (a tree whose renderer always reads depth, or envs with depth)."""
    import inspect

    from di2_trl.envs.render import CameraRenderer

    if "depth" not in inspect.signature(CameraRenderer).parameters or inners[0]._renderer.depth:
        return None
    return [CameraRenderer(e.model, e.config.cameras, e.config.height, e.config.width, depth=True) for e in inners]


_LOOPS = ("env", "bare", "bare rgbd")


def _ratio_worker(task: str, size: int, modality: str, k: int) -> None:
    """Reads ``[steps, env_first]`` lines on stdin, answers the seconds of each loop; ``null`` ends."""
    import torch

    import di2_trl

    torch.set_num_threads(1)
    env, td, inners = _ratio_envs(task, size, modality, k)
    rgbd = _rgbd_renderers(inners)
    td = _env_steps(env, td, 10)  # warm-up: GL context, first renders
    _bare_steps(inners, 10)
    _bare_steps(inners, 10, rgbd)
    print(_READY + json.dumps(str(Path(di2_trl.__file__).resolve().parents[1])), flush=True)
    for line in sys.stdin:
        cmd = json.loads(line)
        if cmd is None:
            break
        steps, env_first = cmd
        times = {f"{w}{c}": 0.0 for w in _LOOPS for c in ("", " cpu")}
        # step by step, in turn: a slow spell of this shared machine falls on all alike
        for i in range(steps):
            order = _LOOPS if (i % 2 == 0) == env_first else _LOOPS[::-1]
            for what in order:
                t0, c0 = time.perf_counter(), time.process_time()
                if what == "env":
                    td = _env_steps(env, td, 1)
                else:
                    _bare_steps(inners, 1, rgbd if what == "bare rgbd" else None)
                times[what] += time.perf_counter() - t0
                times[f"{what} cpu"] += time.process_time() - c0
        print(_TIMES + json.dumps({w: t / k for w, t in times.items()}), flush=True)  # per env step
    for r in rgbd or ():
        r.close()
    env.close()


def _export_tree(rev: str, dest: Path) -> Path:
    """The files of git revision ``rev`` under ``dest``, importable as ``di2_trl`` (its ``envs`` and
    ``recipes`` linked where the package maps them)."""
    import io
    import tarfile

    dest.mkdir(parents=True, exist_ok=True)
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", rev], capture_output=True, check=False)
    if tar.returncode != 0:
        raise SystemExit(f"--against {rev}: git archive failed: {tar.stderr.decode().strip()}")
    with tarfile.open(fileobj=io.BytesIO(tar.stdout)) as t:
        t.extractall(dest, filter="data")
    for sub in ("envs", "recipes"):
        (dest / "di2_trl" / sub).symlink_to(Path("..") / sub)
    return dest


class _RatioWorker:
    def __init__(self, tree: Path, task: str, size: int, modality: str, k: int) -> None:
        self.tree = tree.resolve()
        self.proc = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--ratio-worker", str(self.tree), task, str(size),
             modality, str(k)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=str(self.tree))
        got = Path(json.loads(self._read(_READY)))
        if got != self.tree:  # the worker must measure the tree it was given, not the installed one
            raise SystemExit(f"the worker for {self.tree} imported di2_trl from {got}")

    def _read(self, prefix: str) -> str:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if line.startswith(prefix):
                return line[len(prefix):]
        raise SystemExit(f"the worker on {self.tree} ended (exit {self.proc.wait()})")

    def times(self, steps: int, env_first: bool) -> dict[str, float]:
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps([steps, env_first]) + "\n")
        self.proc.stdin.flush()
        return json.loads(self._read(_TIMES))

    def close(self) -> None:
        if self.proc.poll() is None and self.proc.stdin is not None:
            self.proc.stdin.write("null\n")
            self.proc.stdin.close()
        self.proc.wait()


def _profile_breakdown(task: str, size: int, modality: str, steps: int, k: int = 1) -> list[tuple[str, float]]:
    """(part, seconds) of ``steps`` (batched) env steps under cProfile, the first being the total."""
    import cProfile
    import pstats

    env, td, _ = _ratio_envs(task, size, modality, k)
    td = _env_steps(env, td, 10)
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    _env_steps(env, td, steps)
    prof.disable()
    total = time.perf_counter() - t0
    env.close()
    stats = pstats.Stats(prof).stats  # type: ignore[attr-defined]

    def cum(func: str, file: str = "") -> float:
        return sum(v[3] for (f, _, fn), v in stats.items() if fn == func and f.endswith(file))

    def own(func: str) -> float:  # a C function's time (its callees are not profiled)
        return sum(v[2] for (_, _, fn), v in stats.items() if func in fn)

    render = cum("render", "envs/render.py")
    gl = {"mjr_render": own("mjr_render"), "mjr_readPixels": own("mjr_readPixels"),
          "mjv scene / camera / lights": own("mjv_updateScene") + own("mjv_updateCamera") + own("mjv_makeLights")}
    step = cum("_step", "envs/env.py")
    observation = cum("_observation", "envs/env.py")
    advance = cum("_advance", "envs/env.py")
    apply, mj_step = cum("apply", "envs/controller.py"), own("mj_step")
    success = cum("task_success", "envs/tasks/spec.py")
    checks = cum("_state_is_bad", "envs/env.py") + cum("_warning_counts", "envs/env.py")
    return [
        ("env step (step_and_maybe_reset), under cProfile", total),
        ("render (CameraRenderer.render)", render),
        *[(f"  {k}", v) for k, v in gl.items()],
        ("  the rest of render: read-back arrays, flips, depth linearisation", render - sum(gl.values())),
        ("mj_step", mj_step),
        ("controller.apply (IK)", apply),
        ("task_success", success),
        ("divergence checks (warnings, finite state)", checks),
        ("the rest of _advance", advance - apply - mj_step - success - checks),
        ("observation TensorDict (_observation less render)", observation - render),
        ("the rest of the task env's _step (reward, done flags)", step - observation - advance),
        ("TorchRL step, transforms, queue env, step_mdp", total - step),
    ]


def _dump_worker(out: str) -> None:
    """A short rollout of each env kind this bench knows (the expert's, evaluation's RGB-only and noisy RGB-D),
    every entry of every step and reset, and the specs, saved to ``out``."""
    import torch

    from di2_trl import envs
    from di2_trl.evaluation.rollout import make_task_env

    torch.set_num_threads(1)
    seeds = envs.get_task(RATIO_TASK).eval_seeds[:2]
    cfg = envs.EnvConfig(height=64, width=64, max_steps=6)  # 8 steps: a truncation and a reset
    makers = {
        "expert env, RGB + depth": lambda: envs.make_env(RATIO_TASK, cfg, init_seeds=seeds, expert=True),
        "evaluation, rgb": lambda: make_task_env(RATIO_TASK, cfg.to_dict(), seeds, "rgb", 0.0, 0),
        "evaluation, rgbd with depth noise": lambda: make_task_env(RATIO_TASK, cfg.to_dict(), seeds, "rgbd", 0.5, 3),
    }
    gen, res = torch.Generator().manual_seed(1), {}
    for name, make in makers.items():
        env = make()
        td = env.reset()
        seq = [td.clone()]
        for _ in range(8):
            td["action"] = torch.rand(7, generator=gen) * 2 - 1
            full, td = env.step_and_maybe_reset(td)
            seq += [full.clone(), td.clone()]
        flat = [[(k, v) for k in t.keys(True, True) for v in [t.get(k)]] for t in seq]
        res[name] = (flat, str(env.observation_spec), str(env.full_done_spec), str(env.full_reward_spec))
        env.close()
    torch.save(res, out)


def same_as_main(rev: str) -> int:
    """Whether this tree's envs give exactly the outputs of revision ``rev``'s (see ``--same-as``)."""
    import torch

    with tempfile.TemporaryDirectory(prefix="bench_env_") as tmp:
        got = {}
        for name, tree in (("this tree", ROOT), (rev, _export_tree(rev, Path(tmp) / "tree"))):
            out = Path(tmp) / f"{len(got)}.pt"
            subprocess.run([sys.executable, str(Path(__file__).resolve()), "--dump-worker", str(tree), str(out)],
                           check=True, cwd=str(tree), stdout=subprocess.DEVNULL)
            got[name] = torch.load(out, weights_only=False)
    here, there = got["this tree"], got[rev]
    bad = 0
    for name in there:
        (a, *spec_a), (b, *spec_b) = there[name], here[name]
        diff = [f"specs: {w}" for w, x, y in zip(("observation", "done", "reward"), spec_a, spec_b, strict=True)
                if x != y]
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            if [k for k, _ in x] != [k for k, _ in y]:
                diff.append(f"output {i}: other keys or order")
                continue
            for (k, u), (_, v) in zip(x, y, strict=True):
                same = u == v if isinstance(u, str) else (
                    isinstance(v, torch.Tensor) and u.dtype == v.dtype and u.shape == v.shape and torch.equal(u, v))
                if not same:
                    diff.append(f"output {i}: {k}")
        n = sum(len(x) for x in a)
        print(f"{name}: {len(a)} outputs, {n} entries: " + ("identical (keys, order, dtypes, values), same specs"
                                                            if not diff else "DIFFERENT: " + "; ".join(diff[:8])))
        bad += bool(diff)
    return 1 if bad else 0


def ratio_main(a: argparse.Namespace) -> int:
    load = os.getloadavg()[0]
    tmp = tempfile.TemporaryDirectory(prefix="bench_env_") if a.against or a.this else None
    here = _export_tree(a.this, Path(tmp.name) / "this") if a.this else ROOT
    trees = {"this tree": here}
    if a.against:
        trees[a.against] = _export_tree(a.against, Path(tmp.name) / "against")
    workers = {name: _RatioWorker(tree, a.task, a.size, a.modality, a.envs_per_worker) for name, tree in trees.items()}
    rounds: dict[str, list[dict[str, float]]] = {name: [] for name in workers}
    try:
        for r in range(a.rounds):
            names = list(workers) if r % 2 == 0 else list(workers)[::-1]
            for name in names:
                rounds[name].append(workers[name].times(a.steps, env_first=r % 2 == 0))
    except BaseException:
        if tmp is not None:
            tmp.cleanup()
        raise
    finally:
        for w in workers.values():
            w.close()

    def spread(r: list[float], unit: str = "x") -> str:
        return f"{statistics.median(r):.2f}{unit} [{min(r):.2f}-{max(r):.2f}]"

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load average before "
          f"{load:.1f}; MUJOCO_GL={os.environ.get('MUJOCO_GL')}")
    print(f"task {a.task}, {a.size}x{a.size}, cameras front+wrist, modality {a.modality} (evaluation's env"
          + (f", a VectorEnv of {a.envs_per_worker}" if a.envs_per_worker > 1 else "")
          + f"), zero action; {a.rounds} rounds of {a.steps} steps; times per env step")
    for clock, sfx in (("CPU time", " cpu"), ("wall time", "")):
        print(f"{clock} of the worker process:")
        for name, rs in rounds.items():
            env_ms = [1e3 * t["env" + sfx] / a.steps for t in rs]
            bare_ms = [1e3 * t["bare" + sfx] / a.steps for t in rs]
            rgbd_ms = [1e3 * t["bare rgbd" + sfx] / a.steps for t in rs]
            print(f"  {name:12s} env step {statistics.median(env_ms):5.2f} ms, bare MuJoCo "
                  f"{statistics.median(bare_ms):5.2f} ms, bare with the RGB-D render "
                  f"{statistics.median(rgbd_ms):5.2f} ms")
            print(f"  {'':12s} env / bare {spread([e / b for e, b in zip(env_ms, bare_ms, strict=True)])}; "
                  f"env / bare RGB-D {spread([e / b for e, b in zip(env_ms, rgbd_ms, strict=True)])}")
        if a.against:
            here, there = rounds["this tree"], rounds[a.against]
            print(f"  env step speed, this tree / {a.against}: "
                  f"{spread([o['env' + sfx] / n['env' + sfx] for n, o in zip(here, there, strict=True)])}")
            # across two processes the machine's spells do not cancel; within one they do: bare MuJoCo with the
            # RGB-D render is (nearly) the same code in both trees, so the quotient of the ratios to it is the
            # steadier speed-up of the env step
            quot = [(o["env" + sfx] / o["bare rgbd" + sfx]) / (n["env" + sfx] / n["bare rgbd" + sfx])
                    for n, o in zip(here, there, strict=True)]
            print(f"  (env / bare RGB-D) {a.against} / (env / bare RGB-D) this tree: {spread(quot)}")
    if a.profile_steps > 0:
        profiles = {}
        for name, tree in trees.items():  # in a process of each tree, one after the other
            cmd = [sys.executable, str(Path(__file__).resolve()), "--profile-worker", str(tree), a.task, str(a.size),
                   a.modality, str(a.profile_steps), str(a.envs_per_worker)]
            out = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=str(tree)).stdout
            profiles[name] = json.loads(next(x for x in out.splitlines() if x.startswith(_PROFILE))[len(_PROFILE):])
        batch = f" of the VectorEnv of {a.envs_per_worker}" if a.envs_per_worker > 1 else ""
        print(f"where the env step goes (cProfile of {a.profile_steps} steps{batch}, ms per step and share; the "
              "profiler inflates the Python parts):")
        print(f"  {'':66s}" + "".join(f"{name:>22s}" for name in profiles))
        for i, (part, _) in enumerate(next(iter(profiles.values()))):
            cells = []
            for parts in profiles.values():
                total, sec = parts[0][1], parts[i][1]
                cells.append(f"{1e3 * sec / a.profile_steps:10.3f} ms {100 * sec / total:5.1f} %")
            print(f"  {part:66s}" + "".join(f"{c:>22s}" for c in cells))
    if tmp is not None:
        tmp.cleanup()
    return 0


def main() -> int:
    import torch

    from di2_trl.envs.parallel import SleepyParallelEnv

    torch.set_num_threads(1)
    load = os.getloadavg()[0]
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default=None, help=f"default goal/red_cube_on_plate; --ratio: {RATIO_TASK}")
    p.add_argument("--steps", type=int, default=None, help="env steps per configuration per round (320; --ratio 100)")
    p.add_argument("--rounds", type=int, default=None, help="8; --ratio: 30")
    p.add_argument("--size", type=int, default=None, help="image size (128; --ratio: 64, evaluation's)")
    p.add_argument("--envs-per-worker", type=int, default=None,
                   help="K for the batched rows, default 4; 0: skip. --ratio: the env is a VectorEnv of K (default 1)")
    p.add_argument("--ratio", action="store_true", help="evaluation's env step against bare MuJoCo (see above)")
    p.add_argument("--modality", default="rgb", choices=("rgb", "rgbd"), help="--ratio: what the policy reads")
    p.add_argument("--against", default="", help="--ratio: also measure the tree of this git revision")
    p.add_argument("--this", default="", metavar="REV", help="--ratio: measure REV's tree instead of this one")
    p.add_argument("--profile-steps", type=int, default=300, help="--ratio: env steps to profile; 0: skip")
    p.add_argument("--same-as", default="", metavar="REV", help="check that the envs' outputs equal REV's (above)")
    a = p.parse_args()
    a.task = a.task or (RATIO_TASK if a.ratio else "goal/red_cube_on_plate")
    if a.envs_per_worker is None:
        a.envs_per_worker = 1 if a.ratio else 4
    a.size = a.size or (64 if a.ratio else 128)
    a.steps = a.steps or (100 if a.ratio else 320)
    a.rounds = a.rounds or (30 if a.ratio else 8)
    if a.same_as:
        return same_as_main(a.same_as)
    if a.ratio:
        return ratio_main(a)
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
    if "--ratio-worker" in sys.argv:
        _tree, _task, _size, _modality, _k = sys.argv[sys.argv.index("--ratio-worker") + 1:][:5]
        _ratio_worker(_task, int(_size), _modality, int(_k))
        sys.exit(0)
    if "--dump-worker" in sys.argv:
        _dump_worker(sys.argv[sys.argv.index("--dump-worker") + 2])
        sys.exit(0)
    if "--profile-worker" in sys.argv:
        import torch

        torch.set_num_threads(1)
        _task, _size, _modality, _steps, _k = sys.argv[sys.argv.index("--profile-worker") + 2:][:5]
        print(_PROFILE + json.dumps(_profile_breakdown(_task, int(_size), _modality, int(_steps), int(_k))),
              flush=True)
        sys.exit(0)
    sys.exit(main())
