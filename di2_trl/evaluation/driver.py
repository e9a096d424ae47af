"""One rollout driver for every consumer of whole episodes (demonstration collection, evaluation).

Given ``(task, init_seed)`` items, it spreads them over ``workers`` processes of ``envs_per_worker``
envs each — a :class:`~envs.parallel.SleepyParallelEnv` of :class:`~envs.vector.VectorEnv` s of
:class:`~envs.queue.EpisodeQueueEnv` s, each env running a contiguous share of the items, one per
reset, switching task envs as it moves on — and drives them with a TorchRL ``Collector`` that yields
complete trajectories one at a time (``trajs_per_batch=1, traj_format="cat"``). Each item's
trajectory is yielded exactly once, with the item's index: every queue env writes the index of its
current item (``QUEUE_ITEM``) into each step, and the repeats a queue env runs after its share are
dropped. Which episode runs from which initial state depends on neither the number of workers nor
of envs per worker.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Literal

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.envs import EnvBase, Transform, TransformedEnv
from torchrl.envs.utils import ExplorationType

from di2_trl import keys
from di2_trl.envs.parallel import SleepyParallelEnv
from di2_trl.envs.queue import QUEUE_ITEM, EpisodeQueueEnv, TaskEnvFactory, split_slots
from di2_trl.envs.vector import VectorEnv
from di2_trl.resources import torch_threads

# slot index (one per queue env, worker-major) -> that queue env's task-env factory
SlotFactory = Callable[[int], TaskEnvFactory]
STEPS_PER_BATCH = 16  # env steps per queue env between two looks at the finished trajectories


def queue_env(share: Sequence[tuple[str, int]], ids: Sequence[int], factory: TaskEnvFactory, *, strings: bool,
              threads: int | None, transform: Callable[[], Transform] | None = None) -> EnvBase:
    """One queue env (picklable as a ``functools.partial``), with ``transform()`` on top if given."""
    env: EnvBase = EpisodeQueueEnv(share, factory, strings=strings, threads=threads, ids=ids)
    return TransformedEnv(env, transform()) if transform is not None else env


def vector_queue_env(fns: Sequence[Callable[[], EnvBase]], transform: Callable[[], Transform] | None) -> EnvBase:
    """The queue envs of one worker as one batched env, with ``transform()`` over the batch."""
    env: EnvBase = VectorEnv(fns)
    return TransformedEnv(env, transform()) if transform is not None else env


def run_episodes(
    items: Sequence[tuple[str, int]],
    slot_factory: SlotFactory,
    policy: TensorDictModuleBase | None,
    *,
    workers: int = 1,
    envs_per_worker: int = 1,
    strings: bool = True,
    transform: Callable[[], Transform] | None = None,
    steps_per_batch: int = STEPS_PER_BATCH,
    num_threads: int | None = None,
    backend: Literal["parallel_env", "process", "ray"] = "parallel_env",
    policy_factory: Callable[[], Any] | None = None,
    exploration_type: ExplorationType = ExplorationType.DETERMINISTIC,
) -> Iterator[tuple[int, TensorDictBase]]:
    """Yield ``(index into items, complete trajectory [L])`` once per item, in completion order.

    ``slot_factory(s)`` gives the task-env factory ``(task, init_seeds) -> env`` of queue env ``s``
    (it must be picklable, e.g. a ``functools.partial`` of a module-level function, when envs run in
    workers). ``transform()`` builds the transform put over the batched env (e.g. ``InitTracker`` and a
    policy's primer); ``strings=False`` for task envs without string observations. ``backend``:
    ``"parallel_env"`` steps the envs in ``workers`` processes (one in-process env for a single
    worker) and runs ``policy`` batched here, on ``[workers, envs]``; ``"process"`` is TorchRL's process
    backend — ``workers`` collector processes, each with its own policy from ``policy_factory`` over its
    own env, or with ``envs_per_worker`` > 1 over its ``VectorEnv`` of that many (the policy batched in the
    worker, which then never waits for the others); ``"ray"``: one env per worker over ``workers`` Ray actors
    (:mod:`di2_trl.evaluation.ray_backend`: the Ray connection this process holds, else a local instance; a
    worker that dies has its unfinished episodes rerun; ``policy_factory`` defaults to copies of
    ``policy``). ``num_threads``: torch threads of this process when it drives worker processes
    (``ParallelEnv``'s default otherwise)."""
    if workers < 1 or envs_per_worker < 1:
        raise ValueError(f"workers and envs_per_worker must be >= 1, got {workers} and {envs_per_worker}")
    if backend not in ("process", "parallel_env", "ray"):
        raise ValueError(f"backend must be 'parallel_env', 'process' or 'ray', got {backend!r}")
    if not items:
        return
    indexed = list(enumerate((str(t), int(s)) for t, s in items))
    per_env_policy = backend != "parallel_env"  # each worker runs its own policy on its own env(s)
    # the process backend's workers may batch envs too; the transform then goes over each worker's batch
    vector_workers = backend == "process" and envs_per_worker > 1
    k, shares = split_slots(indexed, workers, 1 if backend == "ray" else envs_per_worker)
    n_workers = len(shares) // k
    threads = 1 if len(shares) > 1 else None  # several envs share the machine's cores
    # one worker's envs step here, under the one transform put over them below
    in_process = backend != "ray" and n_workers == 1
    each = transform if per_env_policy and not vector_workers and not in_process else None

    def env_fn(s: int, share: Sequence[tuple[int, tuple[str, int]]]) -> Callable[[], EnvBase]:
        return functools.partial(queue_env, [it for _, it in share], [i for i, _ in share], slot_factory(s),
                                 strings=strings, threads=threads, transform=each)

    fns = [env_fn(s, share) for s, share in enumerate(shares)]
    common: dict[str, Any] = dict(total_frames=-1, trajs_per_batch=1, traj_format="cat",
                                  exploration_type=exploration_type)
    env: EnvBase | None = None
    collector: Any = None
    if backend == "ray":
        from di2_trl.evaluation.ray_backend import ray_trajectories

        factory = policy_factory or functools.partial(_same, policy)
        trajs: Iterator[TensorDictBase] = ray_trajectories(shares, env_fn, factory, frames_per_batch=steps_per_batch,
                                                           exploration_type=exploration_type)
    elif backend == "process" and not in_process:
        if policy_factory is None:
            raise ValueError("backend 'process' needs a policy_factory (the policy is built in each worker)")
        if vector_workers:
            fns = [functools.partial(vector_queue_env, fns[j * k:(j + 1) * k], transform) for j in range(n_workers)]
        # use_buffers=False: with buffers, a worker sends its first batch in shared memory and later ones
        # by writing into it, which updates tensors but not the non-tensor leaves: the parent kept the
        # first episode's task name and instruction, so the episodes after a task switch were mislabelled
        collector = Collector(fns, policy_factory=policy_factory, backend="process", num_collectors=len(fns),
                              frames_per_batch=steps_per_batch * (k if vector_workers else 1), use_buffers=False,
                              **common)
        trajs = iter(collector)
    else:
        if k > 1:
            fns = [functools.partial(VectorEnv, fns[j * k:(j + 1) * k]) for j in range(len(fns) // k)]
        if len(fns) == 1:
            base: EnvBase = fns[0]()
        else:
            # this process runs the batched policy beside len(fns) env workers: it gets the cores they leave
            kw = {"num_threads": torch_threads(num_threads or 0, busy_processes=len(fns))}
            base = SleepyParallelEnv(len(fns), fns, mp_start_method="spawn", **kw)
        env = TransformedEnv(base, transform()) if transform is not None else base
        collector = Collector(env, policy, frames_per_batch=len(shares) * steps_per_batch, **common)
        trajs = iter(collector)
    pending = set(range(len(indexed)))
    try:
        for traj in trajs:
            index = int(traj.get(QUEUE_ITEM)[0])
            if index not in pending:
                continue  # a repeat after a queue env's share ran out
            _check_label(traj, index, indexed[index][1], strings)
            pending.discard(index)
            yield index, traj
            if not pending:
                break
    finally:
        if collector is not None:
            collector.shutdown()
        else:
            trajs.close()  # type: ignore[attr-defined]
        if env is not None and not env.is_closed:
            env.close()


def _same(policy: Any) -> Any:
    """``functools.partial(_same, policy)``: a factory of (pickled) copies of ``policy``."""
    return policy


def _check_label(traj: TensorDictBase, index: int, item: tuple[str, int], strings: bool) -> None:
    """Never yield a trajectory under another item's label (the process backend once kept a stale task name)."""
    task, seed = item
    got_seed = int(traj.get(keys.INIT_SEED)[0])
    got_task = traj_task(traj) if strings else None
    if got_seed != seed or (got_task is not None and got_task != task):
        raise RuntimeError(f"item {index} ({task}, init seed {seed}) came back labelled "
                           f"({got_task or '?'}, init seed {got_seed}): the rollout backend mixed up its episodes")


def traj_task(td: TensorDictBase) -> str:
    """The task of a trajectory (or of one step): its first ``task_name``."""
    names = td.get(keys.TASK_NAME)
    while not isinstance(names, str):
        names = names.tolist() if hasattr(names, "tolist") else names
        if isinstance(names, list):
            names = names[0]
        elif not isinstance(names, str):
            names = str(names)
    return names
