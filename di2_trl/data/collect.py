"""Collecting demonstrations: scripted experts in TorchRL ``ParallelEnv`` workers, one chunk per
episode on disk (atomic), resumable, and deterministic in (seed, task, attempt index).

Determinism: attempt k of task T starts from init seed ``episode_seed(seed, T, k)``; the env and its
expert are a pure function of that seed, so results do not depend on the worker count or on how
often the run was interrupted. The dataset keeps, per task, the first ``demos`` successful attempts
in attempt order (or the first ``demos`` attempts with ``keep_failed``); the failed attempts before
them are counted as discarded. An attempt whose physics diverged (``diverged``: MuJoCo reset or
invalidated the state, see ``envs.env.DIVERGENCE_WARNINGS``) is never stored, even with ``keep_failed``:
its last transition jumps into another state (the model's default pose), which no consumer of the data
should learn from; it is counted as discarded (and in the task table's ``diverged``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import math
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, ClassVar, Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tqdm.auto import tqdm

from di2_trl import keys
from di2_trl.config import Config, save_yaml
from di2_trl.data import manifest as mf
from di2_trl.data.storage import CHUNKS_DIR, chunk_name, episode_to_steps, finalize, read_chunk_info, write_chunk
from di2_trl.evaluation.ray_backend import ray_session
from di2_trl.io import atomic_write_json, read_json
from di2_trl.resources import check_disk, check_memory, exclusive_dir, remove_stale_temporaries

COLLECT_INFO = "collect.json"
# envs per worker process: 2 workers x 4 envs stepped 1.25-1.8x one env in one process here, 1 env each
# 1.1-1.5x (docs/BENCHMARKS.md "Env")
ENVS_PER_WORKER = 4
DEMO_SEED_LIMIT = 1_000_000_000  # envs.tasks.spec.EVAL_SEED_BASE: evaluation seeds start here


@dataclasses.dataclass
class CollectConfig(Config):
    BOUNDS: ClassVar[dict[str, str]] = {
        "demos": "[1, inf)",
        "size": "[8, 2048]",
        "expert_noise": "[0, 1]",
        "max_attempts_factor": "[1, inf)",
    }
    suite: str = ""
    tasks: list[str] = dataclasses.field(default_factory=list)  # empty: every task of the suite
    demos: int = 50  # episodes kept per task
    seed: int = 0
    size: int = 128  # image height = width
    keep_failed: bool = False
    expert_noise: float = 0.0  # std of Gaussian noise on the expert's 6 pose dims (per-episode RNG)
    # "free": none on the actions the expert makes in contact (closing, pushing, pulling, releasing)
    expert_noise_phases: Literal["all", "free"] = "all"
    max_attempts_factor: int = 10  # give up on a task after demos * factor + 10 attempts
    env: dict[str, Any] = dataclasses.field(default_factory=dict)  # extra EnvConfig fields
    # image storage of the dataset (zstd / zlib: lossless, 10-20x smaller; di2_trl.data.frames)
    layout: Literal["raw", "zstd", "zlib"] = "raw"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.demos < 1:
            raise ValueError(f"demos must be >= 1, got {self.demos}")
        if self.size < 8:
            raise ValueError(f"size must be >= 8, got {self.size}")
        if self.expert_noise < 0:
            raise ValueError(f"expert_noise must be >= 0, got {self.expert_noise}")
        if "depth" in self.env:  # not an EnvConfig field: an env's depth=False is for RGB-only evaluation
            raise ValueError(f"env.depth = {self.env['depth']!r}: a dataset records depth (the stages that inject it "
                             "read it), so collection always renders it; leave env.depth out")
        if self.expert_noise_phases not in ("all", "free"):
            raise ValueError(f"expert_noise_phases must be 'all' or 'free', got {self.expert_noise_phases!r}")


def episode_seed(seed: int, task: str, attempt: int, forbidden: Sequence[int] = ()) -> int:
    """Initial-state seed of attempt ``attempt`` of ``task``: a pure function of its arguments, below
    the evaluation seed range and never one of ``forbidden`` (the task's evaluation seeds)."""
    bad = set(forbidden)
    salt = 0
    while True:
        h = hashlib.sha256(f"di2-demo|{seed}|{task}|{attempt}|{salt}".encode()).digest()
        s = int.from_bytes(h[:8], "little") % DEMO_SEED_LIMIT
        if s not in bad:
            return s
        salt += 1


def _fingerprint(cfg: CollectConfig) -> dict[str, Any]:
    return {"format": "di2-trl-collect", "version": mf.FORMAT_VERSION, "config": cfg.to_dict()}


def prepare_output(out: Path, cfg: CollectConfig) -> bool:
    """Create or validate the output directory. Returns True when the dataset is already complete.
    Never touches a directory holding anything but this same collection."""
    fp = _fingerprint(cfg)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        info_path = out / COLLECT_INFO
        if not info_path.is_file():
            raise FileExistsError(f"{out}: directory is not empty and is not a di2 collection; refusing to overwrite")
        old = read_json(info_path, "collection info")
        if old != fp:
            prev = CollectConfig.from_dict(old.get("config", {}), source=str(info_path))
            diff = "; ".join(prev.diff(cfg)) or "format version"
            raise FileExistsError(
                f"{out}: holds another dataset/collection (differs in: {diff}); refusing to overwrite — "
                "choose another --out"
            )
        return (out / mf.MANIFEST).is_file()
    out.mkdir(parents=True, exist_ok=True)
    save_yaml(cfg, out / mf.CONFIG)
    atomic_write_json(out / COLLECT_INFO, fp)
    return False


def _done_attempts(chunks: Path, task_index: int) -> dict[int, dict[str, Any]]:
    out = {}
    for p in chunks.glob(f"t{task_index:03d}_a*"):
        if p.name.startswith(".") or not (p / "episode.json").is_file():
            continue  # a temp dir from an interrupted write
        out[int(p.name.split("_a", 1)[1])] = read_chunk_info(p)
    return out


def _keeps(info: dict[str, Any], keep_failed: bool) -> bool:
    """Whether an attempt (its chunk info) is stored: a success, or with ``keep_failed`` any attempt whose
    physics did not diverge. A diverged attempt is never a success (the env guarantees it; checked here too)."""
    if info.get("diverged"):
        return False
    return bool(info["success"]) or keep_failed


def _selection(done: dict[int, dict[str, Any]], demos: int, keep_failed: bool) -> tuple[list[int], int, int]:
    """(kept attempts, discarded count, first missing attempt) over the contiguous prefix of done attempts."""
    kept, discarded, k = [], 0, 0
    while k in done and len(kept) < demos:
        if _keeps(done[k], keep_failed):
            kept.append(k)
        else:
            discarded += 1
        k += 1
    return kept, discarded, k


def collect(
    cfg: CollectConfig,
    out: str | Path,
    *,
    workers: int = 1,
    envs_per_worker: int = ENVS_PER_WORKER,
    progress: bool = True,
    env_fn: Callable[..., Any] | None = None,
    backend: Literal["parallel_env", "ray"] = "parallel_env",
    ray_address: str | None = None,
    ray_workers: int | None = None,
) -> Path:
    """Run the collection (or resume it) and finalise the dataset at ``out``. Each of ``workers``
    processes steps up to ``envs_per_worker`` envs (an ``envs.VectorEnv``), so that one message to a
    worker carries several env steps; the stored data do not depend on either number.
    ``backend="ray"``: ``ray_workers`` Ray actors (default: one per CPU of the cluster at ``ray_address``,
    or of a local instance) instead of ``workers`` x ``envs_per_worker`` (see :mod:`di2_trl.evaluation.ray_backend`).
    ``env_fn(task, env_cfg, init_seeds=..., expert=True, strings=False)`` replaces ``envs.make_env``."""
    if workers < 1 or envs_per_worker < 1:
        raise ValueError(f"workers and envs_per_worker must be >= 1, got {workers} and {envs_per_worker}")
    if backend not in ("parallel_env", "ray"):
        raise ValueError(f"backend must be 'parallel_env' or 'ray', got {backend!r}")
    if ray_workers is not None and ray_workers < 1:
        raise ValueError(f"ray_workers must be >= 1, got {ray_workers}")
    out = Path(out)
    # Ray missing or its cluster unreachable: refused before anything is written
    session = ray_session(ray_address) if backend == "ray" else contextlib.nullcontext(workers)
    with session as cpus:
        if backend == "ray":
            workers, envs_per_worker = ray_workers or cpus, 1
        # a bad task, env field or a collection that cannot fit: refused before the directory is made
        tasks, specs, env_cfg = _resolve(cfg)
        if not out.exists() or (out.is_dir() and not any(out.iterdir())):
            _check_plan(out, cfg, specs, env_cfg, min(workers * envs_per_worker, len(tasks) * cfg.demos))
        if prepare_output(out, cfg):
            shutil.rmtree(out / CHUNKS_DIR, ignore_errors=True)  # killed after the manifest, before the cleanup
            return out
        with exclusive_dir(out, "`di2 collect`"):
            if (out / mf.MANIFEST).is_file():  # finished by a concurrent run while we waited
                return out
            return _collect(cfg, out, workers=workers, envs_per_worker=envs_per_worker, progress=progress,
                            env_fn=env_fn, backend=backend)


def _resolve(cfg: CollectConfig) -> tuple[list[str], list[Any], Any]:
    """The collection's task names, their specs and the env config (raising on a bad suite, task or field)."""
    from di2_trl import envs  # the simulator is needed only here

    tasks = list(cfg.tasks) or envs.list_tasks(cfg.suite)
    tasks = [t if "/" in t else f"{cfg.suite}/{t}" for t in tasks]
    specs = [envs.get_task(t) for t in tasks]  # raises listing the valid names
    return tasks, specs, envs.EnvConfig(**{"height": cfg.size, "width": cfg.size, **cfg.env})


def _collect(
    cfg: CollectConfig, out: Path, *, workers: int, envs_per_worker: int, progress: bool,
    env_fn: Callable[..., Any] | None, backend: Literal["parallel_env", "ray"],
) -> Path:
    from di2_trl import envs  # the simulator is needed only here

    tasks, specs, env_cfg = _resolve(cfg)
    chunks = out / CHUNKS_DIR
    # under the lock: a temporary here was left by a run that died mid-write
    remove_stale_temporaries(out)
    remove_stale_temporaries(chunks)
    chunks.mkdir(exist_ok=True)
    _check_plan(out, cfg, specs, env_cfg, min(workers * envs_per_worker, len(tasks) * cfg.demos))
    make = env_fn or envs.make_env
    total = len(tasks) * cfg.demos
    with tqdm(total=total, desc="collect", unit="ep", disable=not progress) as bar:
        # rounds: every task's missing attempts go to one set of workers, until each task has its demos
        while True:
            plan: list[tuple[int, int]] = []  # (task index, attempt)
            have = 0
            for ti, task in enumerate(tasks):
                done = _done_attempts(chunks, ti)
                kept, _, first_missing = _selection(done, cfg.demos, cfg.keep_failed)
                have += min(cfg.demos, len(kept))
                if len(kept) >= cfg.demos:
                    continue
                ok = sum(_keeps(d, cfg.keep_failed) for d in done.values())
                rate = 1.0 if not done else max(ok / len(done), 0.2)
                count = math.ceil((cfg.demos - len(kept)) / rate * 1.1)
                attempts = [k for k in range(first_missing, first_missing + 10 * count + len(done) + 1)
                            if k not in done][:count]
                cap = cfg.demos * cfg.max_attempts_factor + 10
                if attempts[-1] >= cap:
                    diverged = sum(bool(d.get("diverged")) for d in done.values())
                    raise ValueError(
                        f"{task}: only {len(kept)} of {cfg.demos} demonstrations could be kept in {len(done)} attempts "
                        f"({diverged} of them diverged); the scripted expert fails too often (check the task"
                        + (", or use --keep-failed)" if not cfg.keep_failed else "; diverged attempts are never kept)")
                    )
                plan += [(ti, k) for k in attempts]
            bar.n = have
            bar.refresh()
            if not plan:
                break
            _run_attempts(make, tasks, specs, env_cfg, cfg, plan, chunks, workers, envs_per_worker, bar, backend)
    # every task complete: assemble in task order, attempts ascending
    paths, table = [], []
    for ti, (task, spec) in enumerate(zip(tasks, specs, strict=True)):
        done = _done_attempts(chunks, ti)
        kept, discarded, _ = _selection(done, cfg.demos, cfg.keep_failed)
        paths += [chunks / chunk_name(ti, k) for k in kept]
        diverged = sum(bool(done[k].get("diverged")) for k in range(kept[-1] + 1))
        table.append({"index": ti, "name": task, "instruction": spec.instruction, "max_steps": spec.max_steps,
                      "discarded": discarded, "diverged": diverged, "attempts": kept[-1] + 1})
    probe = make(tasks[0], env_cfg, expert=False)
    try:
        cameras = probe.camera_info()
    finally:
        probe.close()
    cameras = {c: _plain(v) for c, v in cameras.items()}
    extra = {
        "suite": cfg.suite,
        "seed": cfg.seed,
        "collect": cfg.to_dict(),
        "env": _plain(env_cfg.to_dict()),
        "episode_seeds": "sha256('di2-demo|seed|task|attempt|salt') mod 1e9 (di2_trl.data.collect.episode_seed)",
        "extrinsics_note": "camera-to-world at the initial arm pose; the wrist camera moves with the hand",
    }
    finalize(out, paths, tasks=table, cameras=cameras, extra=extra, layout=cfg.layout)
    shutil.rmtree(chunks, ignore_errors=True)
    return out


# the scripted experts finish in 35-45 % of a task's step limit (docs/EXPERTS.md): plan disk for half
EXPECTED_LENGTH_FRACTION = 0.5
# zstd stores the base suite's frames at 6.1 % (64 px) and 4.7 % (128 px) of their raw bytes
# (docs/RELIABILITY.md): plan for a quarter, so a scene that compresses worse still fits
COMPRESSED_FRACTION = 0.25


def _check_plan(out: Path, cfg: CollectConfig, specs: Sequence[Any], env_cfg: Any, num_envs: int) -> None:
    """Refuse up front a collection that cannot fit: the disk (the chunks, then the dataset built from
    them, side by side until the chunks are removed) and the memory (each env holds its episode's
    steps, observation and next observation, until the episode ends)."""
    pixels = env_cfg.height * env_cfg.width * len(env_cfg.cameras)
    stored = pixels * (3 + 2) + 256  # uint8 RGB + uint16 depth + the small per-step columns
    in_memory = 2 * pixels * (3 + 4) + 512  # float32 depth, root and "next" observations
    total = sum(cfg.demos * s.max_steps for s in specs)
    kept = [len(_selection(_done_attempts(out / CHUNKS_DIR, ti), cfg.demos, cfg.keep_failed)[0])
            for ti in range(len(specs))]
    left = sum(max(0, cfg.demos - k) * s.max_steps for k, s in zip(kept, specs, strict=True))
    size = f"{env_cfg.height}x{env_cfg.width}"
    dataset = total * (COMPRESSED_FRACTION if cfg.layout != "raw" else 1.0)  # the chunks stay raw
    check_disk(out, int(stored * EXPECTED_LENGTH_FRACTION * (left + dataset)),
               f"collecting {len(specs)} task(s) x {cfg.demos} demos at {size} (new chunks, then the dataset)")
    longest = max(s.max_steps for s in specs)
    check_memory(num_envs * longest * in_memory,
                 f"collecting with {num_envs} env(s) at {size} (episodes of up to {longest} steps held in memory)",
                 hint="use fewer --workers / --envs-per-worker or a smaller --size")


def _plain(v: Any) -> Any:
    if isinstance(v, torch.Tensor):
        return v.tolist()
    if hasattr(v, "tolist"):
        return v.tolist()
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    return v


def _run_attempts(
    make: Callable[..., Any],
    tasks: Sequence[str],
    specs: Sequence[Any],
    env_cfg: Any,
    cfg: CollectConfig,
    plan: Sequence[tuple[int, int]],
    chunks: Path,
    workers: int,
    envs_per_worker: int,
    bar: Any,
    backend: Literal["parallel_env", "ray"] = "parallel_env",
) -> None:
    """Roll out the ``(task index, attempt)`` episodes of ``plan`` through the shared rollout driver
    (:func:`di2_trl.evaluation.driver.run_episodes`, which evaluation uses too): ``min(workers, len(plan))``
    ParallelEnv workers of up to ``envs_per_worker`` envs each, every env running a contiguous share of
    the plan and switching task envs as it goes; each finished episode is written as a chunk as soon as
    the driver yields it."""
    from torchrl.envs import InitTracker

    from di2_trl.evaluation.driver import run_episodes

    seeds = [episode_seed(cfg.seed, tasks[ti], k, specs[ti].eval_seeds) for ti, k in plan]
    items = [(tasks[ti], seed) for (ti, _), seed in zip(plan, seeds, strict=True)]
    episodes = run_episodes(items, functools.partial(_expert_slot, make, env_cfg),
                            EpisodeNoiseExpert(cfg.expert_noise, free_only=cfg.expert_noise_phases == "free"),
                            workers=workers, envs_per_worker=envs_per_worker, strings=False, transform=InitTracker,
                            num_threads=1, backend=backend)
    with contextlib.closing(episodes):
        for i, traj in episodes:
            ti, a = plan[i]
            kept = _write_episode(chunks, ti, a, seeds[i], traj, env_cfg.cameras, cfg.keep_failed)
            if kept and bar.n < bar.total:
                bar.update(1)


class EpisodeNoiseExpert(TensorDictModuleBase):
    """The scripted expert's ``"action"`` (a copy of ``"expert_action"``) plus, with ``noise_std`` > 0,
    Gaussian noise on its 6 pose dims, clipped to [-1, 1], drawn from one generator per episode seeded by
    the episode's initial state (``_noise_gen``; reseeded for each env where ``"is_init"`` is set): the
    noise of an attempt depends on its seed only, never on the workers or the envs beside it.
    ``free_only``: no noise on the steps whose ``"expert_contact"`` is set (the expert closing on, pushing,
    pulling or releasing an object); the noise is drawn all the same, so the free steps get the noise
    they would get without it."""

    def __init__(self, noise_std: float = 0.0, *, free_only: bool = False) -> None:
        super().__init__()
        if noise_std < 0 or not math.isfinite(noise_std):
            raise ValueError(f"noise_std must be a finite number >= 0, got {noise_std}")
        self.noise_std = float(noise_std)
        self.free_only = bool(free_only)
        self.in_keys = [keys.EXPERT_ACTION, keys.INIT_SEED, keys.IS_INIT]
        if self.free_only:
            self.in_keys.append(keys.EXPERT_CONTACT)
        self.out_keys = [keys.ACTION]
        self._gens: dict[int, torch.Generator] = {}  # per env of the batch

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        act = td.get(keys.EXPERT_ACTION).clone()
        if self.noise_std > 0:
            flat = act.view(-1, act.shape[-1])
            seeds = td.get(keys.INIT_SEED).reshape(-1)
            starts = td.get(keys.IS_INIT).reshape(-1)
            contact = td.get(keys.EXPERT_CONTACT).reshape(-1) if self.free_only else None
            for i in range(flat.shape[0]):
                if bool(starts[i]) or i not in self._gens:
                    self._gens[i] = _noise_gen(int(seeds[i]))
                noise = torch.randn(keys.POSE_DIM, generator=self._gens[i]) * self.noise_std
                if contact is not None and bool(contact[i]):
                    continue
                flat[i, : keys.POSE_DIM] = (flat[i, : keys.POSE_DIM] + noise).clamp(-1, 1)
        td.set(keys.ACTION, act)
        return td


def _expert_slot(make: Callable[..., Any], env_cfg: Any, slot: int) -> Callable[..., Any]:
    """The task-env factory of every queue env (the expert's envs do not depend on the slot)."""
    return functools.partial(_expert_env, make, env_cfg)


def _expert_env(make: Callable[..., Any], env_cfg: Any, task: str, init_seeds: Sequence[int]) -> Any:
    """An env of one task, expert on, without its string observations: the dataset stores none per
    step, and ParallelEnv would otherwise pickle them through a pipe every step (docs/BENCHMARKS.md)."""
    return make(task, env_cfg, init_seeds=list(init_seeds), expert=True, strings=False)


def _noise_gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed ^ 0x5EED)


def _write_episode(
    chunks: Path, task_index: int, attempt: int, seed: int, ro: TensorDictBase, cams: Sequence[str],
    keep_failed: bool,
) -> bool:
    """Write one attempt's chunk from its trajectory ``[L]`` (with its arrays only when it is kept, see
    :func:`_keeps`); returns whether it is kept."""
    got = int(ro.get(keys.INIT_SEED)[0])
    if got != seed:
        raise RuntimeError(f"attempt {attempt}: the env started from init seed {got}, expected {seed}")
    nxt = ro.get("next")
    diverged = bool(nxt.get(keys.DIVERGED).any().item())
    success = bool(nxt.get(keys.SUCCESS)[-1].item()) and not diverged
    info = {
        "task_index": task_index,
        "attempt": attempt,
        "init_seed": seed,
        "success": success,
        "diverged": diverged,
        "truncated": bool(nxt.get(keys.TRUNCATED)[-1].item()),
        "steps": ro.shape[0],
    }
    path = chunks / chunk_name(task_index, attempt)
    if path.exists():  # written by an earlier run: results are identical by construction
        return _keeps(read_chunk_info(path), keep_failed)
    if _keeps(info, keep_failed):
        s, f = episode_to_steps(ro, cams, task_index=task_index)
        write_chunk(path, info, s, f)
        return True
    write_chunk(path, info, None, None)
    return False
