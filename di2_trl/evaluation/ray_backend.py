"""The Ray backend of the rollout driver (:func:`di2_trl.evaluation.driver.run_episodes`): TorchRL's
``RayCollector`` runs one ``Collector`` per Ray actor, each over a queue env of its share of the episodes
with its own copy of the policy, and yields complete trajectories as they finish.

A worker that dies (its process killed, a node lost) takes with it only the episodes it had not
delivered: the run starts fresh actors for the episodes still pending (each on its original slot, so the
split does not change) and drops any episode delivered twice. A worker that dies more than ``retries``
times at the same episode (its first unfinished one) ends the run with :class:`WorkerDiedError`, naming
the worker and its unfinished episodes. An exception raised inside a worker (a bug, not a death) is
not retried.

Ray is an optional extra (``pip install 'di2-trl[ray]'``); nothing here imports it before it is used.
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import TYPE_CHECKING, Any

from torchrl.envs.utils import ExplorationType

if TYPE_CHECKING:
    from tensordict import TensorDictBase
    from torchrl.envs import EnvBase

INSTALL_HINT = "pip install 'di2-trl[ray]'"
RETRIES = 2  # reruns of an episode whose worker died, before the run fails
CONNECT_TIMEOUT_S = 15.0
# one queue env per actor: the policy runs there, on that env's observations
ACTOR_OPTIONS = {"num_cpus": 1, "num_gpus": 0}

# (slot, the slot's (index, (task, seed)) items still to run) -> a picklable env factory
EnvFn = Callable[[int, list[tuple[int, tuple[str, int]]]], Callable[[], "EnvBase"]]


class WorkerDiedError(ChildProcessError):
    """A Ray worker died too often; an ``OSError``, so ``di2`` prints it without a traceback."""


def import_ray() -> Any:
    try:
        import ray
    except ImportError as err:
        raise ValueError(f"backend 'ray' needs the optional extra: {INSTALL_HINT} (package ray)") from err
    return ray


def check_address(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Fail within ``timeout_s`` unless a Ray cluster answers at ``address`` (``host:port`` of its GCS,
    or ``ray://host:port`` of a Ray Client server). ``ray.init`` itself waits minutes for an address
    where nothing answers, or where something that is not Ray does."""
    if address in ("auto", "local"):
        return  # ray.init fails at once for "auto" without a cluster; "local" starts one
    hostport = address.removeprefix("ray://")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"Ray address {address!r}: expected host:port, ray://host:port, 'auto' or 'local'")
    try:
        with socket.create_connection((host, int(port)), timeout=min(timeout_s, 5.0)):
            pass
    except OSError as err:
        raise ConnectionError(f"cannot reach a Ray cluster at {address}: {err}") from None
    if address.startswith("ray://"):
        return
    # something listens there: ask it as Ray's own health check does, in a subprocess that a timeout can end
    cmd = [sys.executable, "-m", "ray.scripts.scripts", "health-check", "--address", hostport, "--skip-version-check"]
    try:
        ok = subprocess.run(cmd, capture_output=True, timeout=timeout_s).returncode == 0
    except subprocess.TimeoutExpired:
        ok = False
    if not ok:
        raise ConnectionError(f"{address} answers but no Ray cluster replied there within {timeout_s:g} s "
                              "(is it the address of the head node's GCS, usually port 6379?)")


@contextlib.contextmanager
def ray_session(address: str | None = None, num_cpus: int | None = None,
                timeout_s: float = CONNECT_TIMEOUT_S) -> Iterator[int]:
    """Connected to Ray for the block; yields the number of CPUs of the cluster. ``address=None``:
    the connection this process already holds, else a new local instance with ``num_cpus`` CPUs
    (default: this machine's), shut down on exit. An address is checked first (:func:`check_address`)."""
    ray = import_ray()
    if address is not None:
        check_address(address, timeout_s)
    started = False
    if ray.is_initialized():
        have = ray.get_runtime_context().gcs_address
        if address not in (None, "auto", have) and not address.startswith("ray://"):
            raise ValueError(f"this process is already connected to Ray at {have}, not {address}")
    elif address is None:
        ray.init(address="local", num_cpus=num_cpus or os.cpu_count() or 1, include_dashboard=False,
                 log_to_driver=False, logging_level="error")
        started = True
    else:
        ray.init(address=address, log_to_driver=False, logging_level="error")
        started = True
    try:
        yield max(1, int(ray.cluster_resources().get("CPU", 1)))
    finally:
        if started:
            ray.shutdown()


def ray_trajectories(
    shares: Sequence[Sequence[tuple[int, tuple[str, int]]]],
    env_fn: EnvFn,
    policy_factory: Callable[[], Any],
    *,
    frames_per_batch: int,
    exploration_type: ExplorationType = ExplorationType.DETERMINISTIC,
    retries: int | None = None,
) -> Iterator[TensorDictBase]:
    """One complete trajectory per item of ``shares`` (``(index, (task, seed))``, one share per actor),
    each exactly once, in completion order; ``env_fn(slot, items)`` builds a slot's queue env (its steps
    carry ``QUEUE_ITEM``). Uses the Ray connection this process holds, or a local instance. ``retries``:
    reruns of an episode whose worker died (default :data:`RETRIES`)."""
    from di2_trl.envs.queue import QUEUE_ITEM  # the simulator package: imported only when episodes run

    ray = import_ray()
    retries = RETRIES if retries is None else retries
    pending = {i for share in shares for i, _ in share}
    deaths: dict[int, int] = {}  # index of the first unfinished episode of a dead worker -> deaths
    with ray_session() as cpus:
        if len(shares) > cpus:  # an actor that never gets a CPU never runs its share: the run would not end
            raise ValueError(f"{len(shares)} Ray workers need {len(shares)} CPUs; the cluster has {cpus} "
                             "(use fewer ray_workers)")
        while pending:
            slots = [(s, [it for it in share if it[0] in pending]) for s, share in enumerate(shares)]
            slots = [(s, left) for s, left in slots if left]
            collector, actor_ids = _start(ray, slots, env_fn, policy_factory, frames_per_batch, exploration_type)
            try:
                for traj in _iterate(collector):
                    index = int(traj.get(QUEUE_ITEM)[0])
                    if index in pending:  # a queue env repeats its last episode after its share
                        pending.discard(index)
                        yield traj
                        if not pending:
                            break
            except ray.exceptions.RayTaskError as err:
                w = _worker(err, actor_ids)
                raise RuntimeError(f"Ray worker {_name(w, slots)} failed{_running(w, slots, pending)}: {err}") from err
            except (ray.exceptions.RayActorError, ray.exceptions.WorkerCrashedError,
                    ray.exceptions.NodeDiedError, ray.exceptions.ObjectLostError) as err:
                w = _worker(err, actor_ids)
                first = _unfinished(w, slots, pending)[0][0]
                deaths[first] = deaths.get(first, 0) + 1
                if deaths[first] > retries:
                    raise WorkerDiedError(
                        f"Ray worker {_name(w, slots)} died {deaths[first]} times{_running(w, slots, pending)}; "
                        f"gave up after {retries} reruns ({type(err).__name__}: {str(err).splitlines()[0]})"
                    ) from err
                # the other workers are stopped too (RayCollector shuts all down on an error): their
                # unfinished episodes rerun with this one's
            finally:
                collector.shutdown()


def _start(ray: Any, slots: list[tuple[int, list]], env_fn: EnvFn, policy_factory: Callable[[], Any],
           frames_per_batch: int, exploration_type: ExplorationType) -> tuple[Any, list[str]]:
    from torchrl.collectors import Collector

    with warnings.catch_warnings():
        # the policy is built in each actor and never updated: no weights to synchronise
        warnings.filterwarnings("ignore", message=".*(not an nn.Module|weight synchronization).*")
        collector = Collector(
            [env_fn(s, left) for s, left in slots], policy_factory=policy_factory, backend="ray",
            num_collectors=len(slots), frames_per_batch=frames_per_batch, total_frames=sys.maxsize,
            trajs_per_batch=1, exploration_type=exploration_type,
            backend_options={"collector_kwargs": {"traj_format": "cat"}, "remote_configs": dict(ACTOR_OPTIONS)},
        )
    return collector, [_actor_id(h) for h in collector.remote_collectors]


def _iterate(collector: Any) -> Iterator[TensorDictBase]:
    it = iter(collector)
    while True:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*weight synchronization.*")
            try:
                traj = next(it)
            except StopIteration:
                return
        yield traj


def _actor_id(handle: Any) -> str:
    return handle._actor_id.hex()  # what Ray's errors carry as actor_id


def _worker(err: Exception, actor_ids: list[str]) -> int | None:
    aid = getattr(err, "actor_id", None) or getattr(getattr(err, "cause", None), "actor_id", None)
    return actor_ids.index(aid) if aid in actor_ids else None


def _name(w: int | None, slots: list[tuple[int, list]]) -> str:
    return "(unknown: the error names no actor)" if w is None else str(slots[w][0])


def _unfinished(w: int | None, slots: list[tuple[int, list]], pending: set[int]) -> list[tuple[int, tuple[str, int]]]:
    """The undelivered items of worker ``w`` (of every worker when unknown), in the order it runs them."""
    return [it for j in ([w] if w is not None else range(len(slots))) for it in slots[j][1] if it[0] in pending]


def _running(w: int | None, slots: list[tuple[int, list]], pending: set[int]) -> str:
    items = _unfinished(w, slots, pending)
    if not items:
        return ""
    shown = ", ".join(f"{t} init seed {s}" for _, (t, s) in items[:3]) + (", ..." if len(items) > 3 else "")
    # the first is the episode it was running, or the one just before it when that ended in the same batch
    return f" with {len(items)} unfinished episode(s), starting with {shown}"
