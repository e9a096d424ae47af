"""``evaluate(checkpoint, tasks, out_dir, cfg)``: collector-based evaluation on the tasks' fixed
evaluation initial states, resumable, written as ``results.json`` + ``results.md`` (+ MP4 videos).

Run directory layout::

    out_dir/run.json               what is evaluated (checkpoint hash, modality, noise, env config)
    out_dir/episodes/<task>__NN.json   one finished episode each, written atomically as it completes
    out_dir/results.json|.md       the aggregate (rebuilt from episodes/ at the end of every run)
    out_dir/videos/<task>__NN_{success|fail}.mp4
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar, Literal

import torch
from tqdm import tqdm

from di2_trl.config import Config
from di2_trl.evaluation.loading import load_for_eval, make_env_config, resolve_checkpoint
from di2_trl.evaluation.ray_backend import ray_session
from di2_trl.evaluation.results import (
    DIVERGED,
    NONFINITE_ACTION,
    TIMEOUT,
    Episode,
    EvalRecordError,
    EvalResults,
    episode_from_record,
)
from di2_trl.evaluation.rollout import DeployedPolicy, collect_episodes, traj_task, video_token_keys
from di2_trl.evaluation.summary import results_markdown
from di2_trl.io import atomic_write_json, atomic_write_text, read_json
from di2_trl.resources import exclusive_dir, remove_stale_temporaries
from di2_trl.train.config import resolve_device
from di2_trl.views import recorded_front_view

RUN_FILE = "run.json"
RUN_FORMAT = "di2-eval-run/1"
EPISODES_DIR = "episodes"
VIDEOS_DIR = "videos"
MAX_TRIALS = 50


@dataclasses.dataclass
class EvalConfig(Config):
    BOUNDS: ClassVar[dict[str, str]] = {
        "depth_noise": "[0, 10]",
        "max_steps": "[1, 100000]",
        "workers": "[1, 512]",
        "envs_per_worker": "[1, 256]",
        "ray_workers": "[1, 100000]",
        "video": "[0, 100000]",
    }
    modality: Literal["rgb", "rgbd"] = "rgb"
    trials: int = MAX_TRIALS  # initial states per task: the first `trials` of the task's fixed 50
    workers: int = 1  # env processes; 1 = in-process
    # parallel_env: one collector over a (sleepy) ParallelEnv of `workers` envs, the policy batched in
    # this process; process: `workers` collector processes (TorchRL's process backend), each with its own
    # env and policy copy; ray: `ray_workers` Ray actors of the same kind (di2_trl.evaluation.ray_backend)
    backend: Literal["process", "parallel_env", "ray"] = "parallel_env"
    # parallel_env and process: envs per worker (a VectorEnv), so the policy runs on larger batches
    envs_per_worker: int = 1
    # ray only: the cluster ("host:port" of its head, "ray://host:port", "auto"); None: a local instance
    ray_address: str | None = None
    ray_workers: int | None = None  # ray only: actors (None: one per CPU of the cluster)
    depth_noise: float = 0.0  # severity of di2_trl.data.noise.DepthNoise on the env's depth (rgbd only)
    video: int = 0  # episodes written as MP4
    seed: int = 0  # seeds the depth noise only: the policy and the env are deterministic
    max_steps: int | None = None  # None: each task's own step limit
    label: str = ""  # the method's name in reports (default: the variant's paper name)
    device: str = "auto"  # where the policy runs ("auto": CUDA when available); the envs stay on the CPU
    progress: bool = True
    # import the components the checkpoint's config names by import path (pkg.mod:Obj); refused otherwise
    trust_code: bool = False
    # the front camera's framing (None: the one the checkpoint's training data was rendered with); another one is
    # refused unless allow_front_view_change (di2_trl.views.eval_front_view)
    front_view: str | None = None
    allow_front_view_change: bool = False
    # directories of earlier evaluations of the same thing (run.json equal but for the checkpoint's path): their
    # episodes of the wanted initial states are copied in instead of run again (the study's noise sweep at
    # severity 0 is its main evaluation's first states); one that holds another evaluation is refused
    reuse_from: list[str] = dataclasses.field(default_factory=list)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 1 <= self.trials <= MAX_TRIALS:
            raise ValueError(f"trials must be in [1, {MAX_TRIALS}] (the fixed evaluation initial states), "
                             f"got {self.trials}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.envs_per_worker < 1:
            raise ValueError(f"envs_per_worker must be >= 1, got {self.envs_per_worker}")
        if self.backend == "ray" and (self.workers > 1 or self.envs_per_worker > 1):
            raise ValueError("with backend 'ray' the workers are Ray actors: set ray_workers, not workers / "
                             "envs_per_worker")
        if self.backend != "ray" and (self.ray_address is not None or self.ray_workers is not None):
            raise ValueError(f"ray_address / ray_workers need backend 'ray', got backend {self.backend!r}")
        if self.depth_noise < 0:
            raise ValueError(f"depth_noise must be >= 0, got {self.depth_noise}")
        if self.depth_noise > 0 and self.modality == "rgb":
            raise ValueError("depth_noise has no effect with modality 'rgb' (the policy sees no depth); "
                             "evaluate once without noise — that result holds at every severity")
        if self.video < 0:
            raise ValueError(f"video must be >= 0, got {self.video}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1 or None, got {self.max_steps}")


def episode_name(task: str, index: int) -> str:
    return f"{task.replace('/', '__')}__{index:02d}"


def resolve_tasks(tasks: Sequence[str], suite: str | None = None) -> list[str]:
    """Full task names: ``tasks`` (``suite/task`` or bare names within ``suite``), else all of ``suite``.
    Raises listing the valid names before anything is written."""
    from di2_trl import envs
    if suite is not None:
        valid = envs.list_tasks(suite)  # ValueError listing the suites
    if not tasks:
        if suite is None:
            raise ValueError("give a suite or at least one task")
        return valid
    out = []
    for t in tasks:
        name = t if "/" in t or suite is None else f"{suite}/{t}"
        envs.get_task(name)  # ValueError listing the valid tasks
        if name not in out:
            out.append(name)
    return out


def _fingerprint(loaded_header: dict[str, Any], ckpt: Path, cfg: EvalConfig, env: dict[str, Any]) -> dict[str, Any]:
    return {
        "format": RUN_FORMAT,
        "checkpoint": str(ckpt.resolve()),
        "weights_sha256": loaded_header.get("weights_sha256", ""),
        "variant": loaded_header["variant"],
        "modality": cfg.modality,
        "depth_noise": cfg.depth_noise,
        "seed": cfg.seed,
        "max_steps": cfg.max_steps,
        "env": env,
    }


def _differs(old: dict[str, Any], fp: dict[str, Any]) -> str:
    """Where a recorded run.json and this evaluation's ``fp`` differ ("" where they are the same evaluation). The
    checkpoint may have been moved: its weights' hash decides."""
    return "; ".join(f"{k}: {old.get(k)!r} != {fp[k]!r}" for k in fp if k != "checkpoint" and old.get(k) != fp[k])


def _prepare_run_dir(out: Path, fp: dict[str, Any]) -> None:
    """Create the run directory, or accept it when it holds this same evaluation (resume)."""
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a directory")
    run_file = out / RUN_FILE
    if out.is_dir() and any(not p.name.startswith(".") for p in out.iterdir()):
        if not run_file.is_file():
            raise FileExistsError(f"{out}: directory is not empty and holds no {RUN_FILE}; refusing to write there")
        details = _differs(read_json(run_file, "eval run description"), fp)
        if details:
            raise FileExistsError(f"{out}: holds another evaluation (differs in {details}); choose another --out")
        return
    (out / EPISODES_DIR).mkdir(parents=True, exist_ok=True)
    atomic_write_json(run_file, fp)


def _episode_from_traj(traj: Any, task: str, eval_seeds: Sequence[int]) -> Episode:
    from di2_trl import keys

    seed = int(traj.get(keys.INIT_SEED)[0])
    nxt = traj.get("next")
    nonfinite = nxt.get(keys.NONFINITE_ACTION, None)
    nonfinite = bool(nonfinite[-1].item()) if nonfinite is not None else False
    diverged = bool(nxt.get(keys.DIVERGED)[-1].item())
    # the env never sets success in an episode that diverged or got a non-finite action
    success = bool(nxt.get(keys.SUCCESS)[-1].item()) and not (diverged or nonfinite)
    failure = NONFINITE_ACTION if nonfinite else DIVERGED if diverged else "" if success else TIMEOUT
    return Episode(
        task=task,
        init_index=list(eval_seeds).index(seed),
        init_seed=seed,
        success=success,
        steps=int(traj.shape[0]),
        ret=float(nxt.get(keys.REWARD).sum().item()),
        diverged=diverged,
        failure=failure,
    )


def _load_episodes(out: Path, wanted: dict[str, tuple[str, int]]) -> dict[str, Episode]:
    """The finished episodes of ``wanted`` in ``out/episodes/``, each checked strictly (types, the task's
    evaluation seed, the task and initial state its file name says: see ``episode_from_record``). An
    invalid record is refused, never counted: the user deletes it and reruns to evaluate that episode again."""
    done = {}
    for name, (task, index) in wanted.items():
        p = out / EPISODES_DIR / f"{name}.json"
        if p.is_file():
            try:
                done[name] = episode_from_record(read_json(p, "episode record"), str(p), task=task, init_index=index)
            except ValueError as err:  # EvalRecordError, or a file that is not JSON
                raise EvalRecordError(f"{err} — this is not a record that `di2 eval` wrote; delete {p} and rerun "
                                      "to evaluate that episode again") from None
    return done


def _reuse_episodes(src: Path, out: Path, fp: dict[str, Any], wanted: dict[str, tuple[str, int]]) -> dict[str, Episode]:
    """Copy ``src``'s finished episodes of ``wanted`` into ``out`` (``reuse_from``), once ``src``'s run.json is this
    evaluation's ``fp``: the same weights, variant, modality, depth noise, seed, step limit and env."""
    run_file = src / RUN_FILE
    if not run_file.is_file():
        raise FileNotFoundError(f"reuse_from: {src} holds no {RUN_FILE} (not a `di2 eval` directory)")
    details = _differs(read_json(run_file, "eval run description"), fp)
    if details:
        raise ValueError(f"reuse_from: {src} holds another evaluation (differs in {details})")
    found = _load_episodes(src, wanted)
    for name, ep in found.items():
        atomic_write_json(out / EPISODES_DIR / f"{name}.json", dataclasses.asdict(ep))
    return found


def _video_set(tasks: list[str], trials: int, k: int) -> set[tuple[str, int]]:
    # spread over tasks: initial state 0 of every task first, then 1, ...
    order = [(t, i) for i in range(trials) for t in tasks]
    return set(order[:k])


def check_chunk_fits(chains: Any, limits: dict[str, int], source: str | Path) -> None:
    """A chunk head predicts ``head.chunk`` actions per step: a task whose step limit is shorter could never use
    the chunk's tail, which says the head was configured for another task family — refused, naming both."""
    k = int(getattr(chains.modules["head"], "chunk", 1))
    short = {t: n for t, n in limits.items() if n < k}
    if short:
        raise ValueError(f"{source}: head.chunk = {k} is longer than the step limit of {short}; evaluate with "
                         "max_steps >= the chunk, or train a head with a shorter chunk")


def evaluate(checkpoint: str | Path, tasks: Sequence[str], out_dir: str | Path,
             cfg: EvalConfig | None = None) -> EvalResults:
    """Evaluate ``checkpoint`` (``"shipped"``, a checkpoint directory or a run directory: its final ``model/``)
    on ``tasks`` (full ``suite/task`` names); see the module docstring."""
    from di2_trl import envs
    cfg = cfg or EvalConfig()
    out = Path(out_dir)
    ckpt = resolve_checkpoint(checkpoint)  # "shipped", a checkpoint or a run directory
    tasks = resolve_tasks(tasks)
    specs = {t: envs.get_task(t) for t in tasks}
    device = resolve_device(cfg.device)  # CUDA that is not there: refused before anything is written
    loaded = load_for_eval(ckpt, cfg.modality, trust_code=cfg.trust_code)
    env_cfg = make_env_config(loaded.env, max_steps=cfg.max_steps, cameras=tuple(loaded.chains.cfg.cameras),
                              source=str(ckpt), front_view=cfg.front_view,
                              allow_front_view_change=cfg.allow_front_view_change)
    env_dict = env_cfg.to_dict()
    check_chunk_fits(loaded.chains, {t: env_cfg.max_steps or specs[t].max_steps for t in tasks}, ckpt)
    # a run in another framing than the checkpoint's (allow_front_view_change) is another evaluation
    changed = env_cfg.front_view != recorded_front_view(loaded.env)
    fp = _fingerprint(loaded.header, ckpt, cfg, {**loaded.env, "front_view": env_cfg.front_view} if changed
                      else loaded.env)
    # Ray missing or its cluster unreachable: refused before anything is written
    session = ray_session(cfg.ray_address) if cfg.backend == "ray" else contextlib.nullcontext(cfg.workers)
    # only now is anything written; one evaluation per directory at a time (the OS drops the lock on kill -9)
    with session as cpus, exclusive_dir(out, "`di2 eval`"):
        workers = (cfg.ray_workers or cpus) if cfg.backend == "ray" else cfg.workers
        _prepare_run_dir(out, fp)
        remove_stale_temporaries(out / EPISODES_DIR)

        wanted = {episode_name(t, i): (t, i) for t in tasks for i in range(cfg.trials)}
        done = _load_episodes(out, wanted)
        for src in cfg.reuse_from:
            done.update(_reuse_episodes(Path(src), out, fp, {n: w for n, w in wanted.items() if n not in done}))
        videos = _video_set(tasks, cfg.trials, cfg.video)
        token_keys = video_token_keys(loaded.chain, loaded.chains.cfg.cameras) if videos else []
        policy = DeployedPolicy(loaded.chain, keep=token_keys, device=device)
        primer = loaded.chains.make_tensordict_primer()
        items = [(t, specs[t].eval_seeds[i]) for t in tasks for i in range(cfg.trials)
                 if episode_name(t, i) not in done]
        max_steps = env_cfg.max_steps or max(specs[t].max_steps for t in tasks)
        bar = tqdm(total=len(wanted), initial=len(done), desc="eval", unit="ep", disable=not cfg.progress)
        episodes = collect_episodes(items, primer, policy, env_cfg=env_dict, max_steps=max_steps,
                                    modality=cfg.modality, depth_noise=cfg.depth_noise, noise_seed=cfg.seed * 1_000_003,
                                    workers=workers, backend=cfg.backend, envs_per_worker=cfg.envs_per_worker,
                                    policy_factory=functools.partial(make_policy, str(ckpt), cfg.modality,
                                                                     tuple(token_keys), trust_code=cfg.trust_code))
        # closing() shuts the collector and its workers down at once on an interruption, not at GC
        try:
            with contextlib.closing(episodes):
                for traj in episodes:
                    task = traj_task(traj)
                    ep = _episode_from_traj(traj, task, specs[task].eval_seeds)
                    name = episode_name(task, ep.init_index)
                    if (task, ep.init_index) in videos:
                        from di2_trl.evaluation.video import write_rollout_video

                        tag = "success" if ep.success else "fail"
                        write_rollout_video(traj, out / VIDEOS_DIR / f"{name}_{tag}.mp4", ep, token_keys=token_keys,
                                            cams=list(env_cfg.cameras),
                                            depth_range=(env_cfg.depth_near, env_cfg.depth_far))
                    atomic_write_json(out / EPISODES_DIR / f"{name}.json", dataclasses.asdict(ep))
                    done[name] = ep
                    bar.update(1)
                    bar.set_postfix(task=task.split("/")[-1][:20], ok=sum(e.success for e in done.values()))
        finally:
            bar.close()
            # also on an interruption: the finished episodes, marked incomplete
            results = _write_results(out, loaded, cfg, tasks, done, wanted, env_dict)
        return results


def make_policy(checkpoint: str, modality: str, keep: tuple, *, trust_code: bool = False) -> DeployedPolicy:
    """Builds the policy inside a collector worker process (backends 'process', 'ray'); ``trust_code`` is the
    parent's opt-in (the worker rebuilds the policy from the checkpoint file)."""
    import warnings

    torch.set_num_threads(1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the parent already warned about anything in the checkpoint
        loaded = load_for_eval(checkpoint, modality, trust_code=trust_code)
    return DeployedPolicy(loaded.chain, keep=list(keep))


def _write_results(out: Path, loaded: Any, cfg: EvalConfig, tasks: list[str], done: dict[str, Episode],
                   wanted: dict[str, tuple[str, int]], env: dict[str, Any]) -> EvalResults:
    eps = [done[n] for n in wanted if n in done]
    eps.sort(key=lambda e: (tasks.index(e.task), e.init_index))
    res = EvalResults(
        variant=loaded.variant,
        modality=cfg.modality,
        checkpoint=str(loaded.path),
        depth_noise=cfg.depth_noise,
        label=cfg.label,
        episodes=eps,
        meta={
            "tasks": tasks,
            "trials": cfg.trials,
            "complete": len(eps) == len(wanted),
            "env": env,
            "env_recorded_in_checkpoint": loaded.env_recorded,
            "max_steps": cfg.max_steps,
            "seed": cfg.seed,
            "weights_sha256": loaded.header.get("weights_sha256", ""),
            # the training stage that wrote the checkpoint: a "pretrain" one is the pre-trained policy in reports
            "stage": (loaded.header.get("extra") or {}).get("stage", ""),
            "exploration": "deterministic",
            "mean_steps": (sum(e.steps for e in eps) / len(eps)) if eps else None,
        },
    )
    res.save(out)
    atomic_write_text(out / "results.md", results_markdown(res))
    return res
