"""The paper's study on the project's suites, in one resumable command.

    python recipes/reproduce.py --scale small            # or: di2 reproduce --scale small
    python recipes/reproduce.py --scale paper            # the full protocol (distributed evaluation)
    python recipes/reproduce.py --scale small trials=30  # any field below as key=value

Phases, each skipped when its files are complete (rerun the same command to continue):
1. data — RGB-D demonstrations of the chosen target-suite tasks, one dataset per suite, combined;
2. train — from the shipped pre-trained RGB policy, on that data: the DI² pipeline (warm-up → align →
   codebook → fine-tune), its two ablations, and every baseline with DI²'s action-loss step budget;
3. eval — every method with RGB-only input (Table II, ablation) and every depth-reading method with
   RGB-D input (Table I; Ours* = the DI² checkpoint with real depth through its codebook);
4. analyses — action error from predicted vs real depth (Fig. 4) on held-out demonstrations and along the
   policies' own RGB-only rollouts (closed loop), depth-token fidelity and codebook usage, the depth-noise
   robustness sweep;
5. report — ``report.md`` (tables + McNemar tests), ``claims.json``, ``RESULTS.md`` with the paper's
   numbers beside ours, ``timing.json`` (wall time per phase, summed over resumed runs).

``seeds=N`` (``di2 reproduce --seeds N``) runs phases 2–5 at the fine-tuning seeds ``seed … seed+N-1``, each in
``seed<k>/`` over the one dataset, from the same pre-trained policy; then ``RESULTS.md`` / ``claims.json`` at the
top pool them (:mod:`di2_trl.evaluation.seeds_report`). ``methods=[rgb, di2, ...]`` restricts the study to
some methods (DI² always among them); a claim whose methods were not run says "not measured".
"""

from __future__ import annotations

import dataclasses
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

from di2_trl.config import Config
from di2_trl.io import atomic_write_json, atomic_write_text, read_json
from di2_trl.policies import BASELINE_VARIANTS

# one task per suite for `small`: chosen so that every skill family appears (pick-place into a
# container, relational pick-place, the drawer, a two-stage task)
SMALL_TASKS = (
    "object/red_can_in_basket",
    "spatial/bowl_behind_plate",
    "goal/open_drawer",
    "goal/red_cube_in_bowl",
    "long/open_drawer_push_can",
)
BASELINES = BASELINE_VARIANTS  # the one list: di2_trl.policies
# Table III's rows besides DI² (no DCM & no DAC, DCM only), then MLP + DAC (an extra row, not in the paper)
ABLATIONS = ("di2_mlp_no_dac", "di2_no_dac", "di2_mlp")
DEPTH_INPUT = ("rgbd", "data_aug", "mm_prompt")  # + DI² with real depth (Ours*)
OURS_STAR = "Ours* (DI² with real depth)"


@dataclasses.dataclass
class ReproduceConfig(Config):
    scale: Literal["small", "paper"] = "small"
    out_dir: str = "runs/reproduce"
    tasks: list[str] = dataclasses.field(default_factory=lambda: list(SMALL_TASKS))
    demos: int = 20  # per task
    trials: int = 20  # evaluation initial states per task (the first N of the fixed 50)
    size: int = 0  # image size; 0 = the pre-trained policy's
    init_from: str = "shipped"
    workers: int = 2
    envs_per_worker: int = 4  # evaluation: environments stepped together in each worker (a batched policy call)
    # evaluation backend (di2_trl.evaluation.runner.EvalConfig.backend): parallel_env batches the policy over
    # every worker's envs in this process; process gives each worker its own policy over its envs (the small
    # preset's choice; see preset())
    eval_backend: Literal["parallel_env", "process"] = "parallel_env"
    batch_size: int = 16
    warmup_steps: int = 600
    align_steps: int = 600
    codebook_steps: int = 300
    finetune_steps: int = 600
    lr: float = 3e-4
    align_lr: float = 1e-3
    codebook_codes: int = 512  # the DAC's N (paper and release); the pre-trained RGB policy has no codebook
    # the release's joint RGB + depth random shift for every method ({front: 3, wrist: 1} is its 10 / 4 px at
    # 224² scaled to 64 px); the ViT then runs on images every step (use_cache=false: ~4x slower). {}: none
    random_shift: dict[str, int] = dataclasses.field(default_factory=dict)
    seed: int = 0
    max_steps: int | None = None  # evaluation step limit; None: each task's own
    videos: int = 2  # rollouts written as MP4 for DI² and RGB-RF (RGB only)
    analysis_episodes: int = 10  # held-out demonstrations replayed by the analyses
    closed_loop_trials: int = 2  # per task: RGB-only rollouts of the closed-loop action error (first N states)
    noise_tasks: int = 2  # the first N tasks go into the depth-noise sweep
    noise_trials: int = 10
    noise_severities: list[float] = dataclasses.field(default_factory=lambda: [0.0, 1.0, 3.0])
    seeds: int = 1  # fine-tuning seeds: seed, seed+1, ... (> 1: one seed<k>/ study each, pooled at the top)
    methods: list[str] = dataclasses.field(default_factory=list)  # the methods trained and evaluated; [] = all

    def __post_init__(self) -> None:
        super().__post_init__()
        from di2_trl import envs
        if not self.tasks:
            raise ValueError("reproduce: tasks is empty")
        for t in self.tasks:
            envs.get_task(t)  # an unknown name lists the valid ones
            if t.split("/", 1)[0] == "base":
                raise ValueError(f"reproduce: {t} is a pre-training (base) task; choose target-suite tasks")
        for name in ("demos", "trials", "workers", "envs_per_worker", "batch_size", "warmup_steps", "align_steps",
                     "codebook_steps", "finetune_steps", "noise_trials", "closed_loop_trials"):
            if getattr(self, name) < 1:
                raise ValueError(f"reproduce: {name} must be >= 1, got {getattr(self, name)}")
        if self.trials > 50 or self.noise_trials > 50 or self.closed_loop_trials > 50:
            raise ValueError("reproduce: trials must be <= 50 (the fixed evaluation initial states)")
        if self.seeds < 1:
            raise ValueError(f"reproduce: seeds must be >= 1, got {self.seeds}")
        if self.noise_tasks < 0:
            raise ValueError(f"reproduce: noise_tasks must be >= 0 (0: no depth-noise sweep), got {self.noise_tasks}")
        known = ("di2", *ABLATIONS, *BASELINES)
        bad = [m for m in self.methods if m not in known]
        if bad or len(set(self.methods)) != len(self.methods):
            raise ValueError(f"reproduce: methods {self.methods} (unknown or repeated: {bad or 'repeated'}); "
                             f"choose among {list(known)}")
        if self.methods and "di2" not in self.methods:
            raise ValueError(f"reproduce: methods {self.methods} lacks di2, the method under study "
                             "(its pipeline also trains the baselines' teacher)")


def preset(scale: str) -> dict[str, Any]:
    """The fields a scale sets; the command line can still override each of them."""
    if scale == "small":
        # on CPU each worker's own policy beats one batched policy (1.2-1.3x, the same episodes; BENCHMARKS.md);
        # "paper" keeps parallel_env: one batched policy on one GPU
        return {"scale": "small", "eval_backend": "process"}
    if scale == "paper":
        from di2_trl import envs
        tasks = [t for s in ("spatial", "object", "goal", "long") for t in envs.list_tasks(s)]
        return {"scale": "paper", "tasks": tasks, "demos": 50, "trials": 50, "out_dir": "runs/reproduce_paper",
                "warmup_steps": 20000, "align_steps": 20000, "codebook_steps": 5000, "finetune_steps": 20000,
                "batch_size": 32, "lr": 1e-4, "align_lr": 1e-4, "noise_tasks": 40, "noise_trials": 20,
                "noise_severities": [0.0, 0.5, 1.0, 2.0, 4.0], "videos": 8, "analysis_episodes": 50}
    raise ValueError(f"scale must be 'small' or 'paper', got {scale!r}")


class _Clock:
    """Wall time per phase, accumulated across resumed runs in ``timing.json``."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.data: dict[str, Any] = read_json(path, "timing") if path.is_file() else {"phases": {}, "runs": 0}
        self.data["runs"] += 1

    def run(self, name: str, fn: Callable[[], Any]) -> Any:
        t0 = time.perf_counter()
        out = fn()
        self.data["phases"][name] = self.data["phases"].get(name, 0.0) + time.perf_counter() - t0
        self.data["total_s"] = sum(self.data["phases"].values())
        atomic_write_json(self.path, self.data)
        return out


def study_methods(cfg: ReproduceConfig) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(DI² and the ablations, the baselines) that the study trains: all of them, or ``cfg.methods``'."""
    chosen = set(cfg.methods or ("di2", *ABLATIONS, *BASELINES))
    return (tuple(v for v in ("di2", *ABLATIONS) if v in chosen), tuple(b for b in BASELINES if b in chosen))


def seed_configs(cfg: ReproduceConfig) -> list[ReproduceConfig]:
    """The study of each fine-tuning seed: ``cfg`` itself for one seed, else one per seed under
    ``<out_dir>/seed<k>`` (its training, evaluations, analyses and report; the data stays at the top)."""
    if cfg.seeds == 1:
        return [cfg]
    return [cfg.replace(seed=k, seeds=1, out_dir=str(Path(cfg.out_dir) / f"seed{k}"))
            for k in range(cfg.seed, cfg.seed + cfg.seeds)]


def _by_suite(tasks: list[str]) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for t in tasks:
        out.setdefault(t.split("/", 1)[0], []).append(t)
    return out


def data_dir(cfg: ReproduceConfig) -> Path:
    """The study's training dataset: the one suite's, or all suites' combined."""
    suites = list(_by_suite(cfg.tasks))
    return Path(cfg.out_dir) / "data" / (suites[0] if len(suites) == 1 else "all")


def collect_data(cfg: ReproduceConfig, size: int, progress: bool) -> Path:
    from di2_trl.data.collect import CollectConfig, collect
    from di2_trl.data.combine import combine_datasets
    from di2_trl.data.manifest import MANIFEST

    root = Path(cfg.out_dir) / "data"
    parts = []
    for suite, tasks in _by_suite(cfg.tasks).items():
        ccfg = CollectConfig(suite=suite, tasks=tasks, demos=cfg.demos, size=size, seed=cfg.seed)
        parts.append(collect(ccfg, root / suite, workers=cfg.workers, progress=progress))
    combined = data_dir(cfg)
    if len(parts) > 1 and not (combined / MANIFEST).is_file():
        combine_datasets(parts, combined)
    return combined


def pipeline_configs(cfg: ReproduceConfig, data: Path, init: Path, variants: tuple[str, ...] | None = None,
                     baselines: tuple[str, ...] | None = None) -> list[Any]:
    """The training pipeline of each variant (DI²'s carries the baselines), as :func:`train_all` runs them
    (default: the study's methods, :func:`study_methods`)."""
    from di2_trl.recipes import pipeline

    chosen = study_methods(cfg)
    variants = chosen[0] if variants is None else variants
    baselines = chosen[1] if baselines is None else baselines

    _, window = pipeline.init_policy_shape(init)
    common = {"batch_size": cfg.batch_size, "log_every": 10, "val_batches": 4}

    def stage(steps: int, lr: float, name: str = "adamw", warm: int = 20) -> dict[str, Any]:
        every = max(1, steps // 3)
        return {**common, "steps": steps, "ckpt_every": every, "val_every": every, "seed": cfg.seed,
                "optim": {"name": name, "lr": lr, "warmup_steps": warm}}

    runs: dict[tuple[str, str], str] = {}  # (variant, stage) → the run directory that trains it
    configs = []
    for i, variant in enumerate(variants):
        reuse = shared_stages(cfg, variant, variants[:i], runs)
        for st in pipeline.stages_of(variant):
            runs[(variant, st)] = reuse.get(st, str(Path(cfg.out_dir) / "train" / variant / st))
        configs.append(pipeline.PipelineConfig.from_dict({
            "variant": variant,
            "datasets": [str(data)],
            "init_from": str(init),
            "out_dir": str(Path(cfg.out_dir) / "train" / variant),
            "reuse": reuse,
            "window": {**pipeline.release_windows(window), "random_shift": dict(cfg.random_shift)},
            "use_cache": not cfg.random_shift,  # the shift moves pixels: the ViT must see the shifted images
            "warmup": stage(cfg.warmup_steps, cfg.lr),
            "align": stage(cfg.align_steps, cfg.align_lr),
            "codebook": stage(cfg.codebook_steps, cfg.lr, "adam", 0),
            "finetune": stage(cfg.finetune_steps, cfg.lr),
            "baselines": list(baselines) if variant == "di2" else [],
            "codebook_codes": cfg.codebook_codes,
        }, source="reproduce"))
    return configs


def shared_stages(cfg: ReproduceConfig, variant: str, before: tuple[str, ...], runs: dict[tuple[str, str], str]
                  ) -> dict[str, str]:
    """The leading stages ``variant`` takes from a variant configured ``before`` it that trains them alike
    (:func:`pipeline.same_stage_training`: the DCM alone takes DI²'s warm-up and align, MLP + DAC the MLP
    row's), as ``{stage: run directory}``. A stage the variant has trained itself (a study begun before its
    variants shared stages) is kept, and so is every stage after it."""
    from di2_trl.recipes import pipeline

    reuse: dict[str, str] = {}
    for stage in pipeline.stages_of(variant):
        twin = next((v for v in before if pipeline.same_stage_training(v, variant, stage)), None)
        if twin is None or (Path(cfg.out_dir) / "train" / variant / stage).exists():
            break
        reuse[stage] = runs[(twin, stage)]
    return reuse


def train_all(cfg: ReproduceConfig, data: Path, init: Path, variants: tuple[str, ...] | None = None,
              baselines: tuple[str, ...] | None = None) -> dict[str, Path]:
    """{variant: final checkpoint} for DI², its ablations and the baselines (each resumable; default: the
    study's methods)."""
    from di2_trl.recipes import pipeline

    ckpts: dict[str, Path] = {}
    for pcfg in pipeline_configs(cfg, data, init, variants, baselines):
        got = pipeline.main(pcfg, resume=True)
        ckpts[pcfg.variant] = got["finetune"]
        for b in pcfg.baselines:
            if b in got:
                ckpts[b] = got[b]
    return ckpts


def eval_plan(ckpts: dict[str, Path]) -> list[tuple[str, str, Path, str]]:
    """(run name, modality, checkpoint, label) of every evaluation of the tables (of the methods in ``ckpts``)."""
    plan = [(f"rgb/{v}", "rgb", ckpts[v], "") for v in (*BASELINES, *ABLATIONS, "di2") if v in ckpts]
    plan += [(f"rgbd/{v}", "rgbd", ckpts[v], "") for v in DEPTH_INPUT if v in ckpts]
    plan.append(("rgbd/di2", "rgbd", ckpts["di2"], OURS_STAR))
    return plan


def eval_config(cfg: ReproduceConfig, progress: bool) -> Any:
    from di2_trl.evaluation.runner import EvalConfig

    return EvalConfig(trials=cfg.trials, workers=cfg.workers, envs_per_worker=cfg.envs_per_worker, seed=cfg.seed,
                      backend=cfg.eval_backend, max_steps=cfg.max_steps, progress=progress)


def evaluate_one(cfg: ReproduceConfig, name: str, modality: str, ck: Path, label: str, progress: bool) -> Any:
    """One evaluation of :func:`eval_plan` into ``<out_dir>/eval/<name>`` (resumable)."""
    from di2_trl.evaluation.runner import evaluate

    video = cfg.videos if name in ("rgb/di2", "rgb/rgb") else 0
    return evaluate(ck, cfg.tasks, Path(cfg.out_dir) / "eval" / name,
                    eval_config(cfg, progress).replace(modality=modality, label=label, video=video))


def evaluate_all(cfg: ReproduceConfig, ckpts: dict[str, Path], progress: bool) -> list[Any]:
    return [evaluate_one(cfg, name, modality, ck, label, progress) for name, modality, ck, label in eval_plan(ckpts)]


ANALYSIS_ROOT = "analysis"


def completion_methods(ckpts: dict[str, Path]) -> list[Path]:
    """DI² and those of its ablations in ``ckpts``: the action-error analyses compare them (none: DI² alone)."""
    ablations = [ckpts[a] for a in ABLATIONS if a in ckpts]
    return [ckpts["di2"], *ablations] if ablations else []


def _done(path: Path, what: str, methods: list[Path]) -> dict[str, Any] | None:
    """An analysis already written for exactly these checkpoints (a study grown by methods redoes it)."""
    if not path.is_file():
        return None
    got = read_json(path, what)
    return got if got.get("checkpoints") == [str(m) for m in methods] else None


def analysis_actions(cfg: ReproduceConfig, ckpts: dict[str, Path], data: Path, progress: bool) -> Any:
    """Action error from predicted vs real depth (Fig. 4) of DI² and its ablations (done once; {} without
    an ablation to compare with)."""
    from di2_trl.evaluation.analysis_actions import action_error

    root = Path(cfg.out_dir) / ANALYSIS_ROOT / "actions"
    done = root / "action_error.json"
    methods = completion_methods(ckpts)
    if not methods:
        return {}
    return _done(done, "action error", methods) or action_error(
        methods, data, root, max_episodes=cfg.analysis_episodes, progress=progress)


def analysis_closed_loop(cfg: ReproduceConfig, ckpts: dict[str, Path], progress: bool) -> Any:
    """Closed-loop action error of DI² and its ablations along their own RGB-only rollouts (done once)."""
    from di2_trl.evaluation.analysis_closed_loop import closed_loop_action_error

    root = Path(cfg.out_dir) / ANALYSIS_ROOT / "closed_loop"
    done = root / "closed_loop.json"
    methods = completion_methods(ckpts)
    if not methods:
        return {}
    return _done(done, "closed-loop action error", methods) or closed_loop_action_error(
        methods, cfg.tasks, root, trials=cfg.closed_loop_trials,
        workers=cfg.workers, max_steps=cfg.max_steps, progress=progress)


def analysis_features(cfg: ReproduceConfig, ckpts: dict[str, Path], data: Path, progress: bool) -> Any:
    """Depth-token fidelity and codebook usage of DI² (done once)."""
    from di2_trl.evaluation.analysis_features import feature_fidelity

    root = Path(cfg.out_dir) / ANALYSIS_ROOT / "features"
    done = root / "features.json"
    return read_json(done, "features") if done.is_file() else feature_fidelity(
        ckpts["di2"], data, root, max_episodes=cfg.analysis_episodes, progress=progress)


def noise_specs(ckpts: dict[str, Path]) -> list[str]:
    """The checkpoints of the depth-noise sweep: the depth-input methods and DI² on RGB-D and on RGB."""
    return [str(ckpts[v]) for v in DEPTH_INPUT if v in ckpts] + [f"{ckpts['di2']}@rgbd", f"{ckpts['di2']}@rgb"]


def analysis_noise(cfg: ReproduceConfig, ckpts: dict[str, Path], progress: bool) -> Any:
    """The depth-noise robustness sweep (each of its evaluations resumable; None with ``noise_tasks=0``)."""
    from di2_trl.evaluation.analysis_noise import noise_sweep

    if not cfg.noise_tasks:
        return None
    ecfg = eval_config(cfg, progress).replace(trials=cfg.noise_trials)
    return noise_sweep(noise_specs(ckpts), cfg.tasks[: cfg.noise_tasks], cfg.noise_severities,
                       Path(cfg.out_dir) / ANALYSIS_ROOT / "noise", ecfg)


def analyses(cfg: ReproduceConfig, ckpts: dict[str, Path], data: Path, progress: bool) -> dict[str, Any]:
    return {"actions": analysis_actions(cfg, ckpts, data, progress),
            "closed_loop": analysis_closed_loop(cfg, ckpts, progress),
            "features": analysis_features(cfg, ckpts, data, progress),
            "noise": analysis_noise(cfg, ckpts, progress)}


def check_study_dir(cfg: ReproduceConfig) -> Path:
    """``out_dir``, with the study's ``reproduce.yaml`` (written on the first run; another config is refused,
    except more ``methods``: a study may grow, what it ran stays valid)."""
    from di2_trl.config import load_yaml, save_yaml

    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "reproduce.yaml"
    if cfg_path.is_file():
        prev = load_yaml(ReproduceConfig, cfg_path)
        if prev == cfg:
            return out
        if not _grows(prev, cfg):
            raise ValueError(f"{out}: holds a study with another config (differs in: {'; '.join(prev.diff(cfg))}); "
                             "rerun with the same settings to resume (or with more methods), or choose another "
                             "out_dir")
    save_yaml(cfg, cfg_path)
    return out


def _grows(prev: ReproduceConfig, cfg: ReproduceConfig) -> bool:
    """``cfg`` is ``prev`` with methods added."""
    every = {"di2", *ABLATIONS, *BASELINES}
    return prev.replace(methods=cfg.methods) == cfg and set(prev.methods or every) < set(cfg.methods or every)


def study_size(cfg: ReproduceConfig) -> int:
    """The study's image size: ``cfg.size``, else the pre-trained policy's."""
    from di2_trl.recipes import pipeline
    from di2_trl.recipes.common import resolve_checkpoint

    return cfg.size or pipeline.init_policy_shape(resolve_checkpoint(cfg.init_from))[0]


def run(cfg: ReproduceConfig, *, progress: bool = True, log: Callable[[str], None] = lambda s: None,
        probe_budget: int = 0) -> Path:
    """Run (or continue) the whole study; returns the path of ``RESULTS.md``. With ``probe_budget``
    K > 1, DI² and RGB-RF are trained and evaluated again with K times the budget (:func:`budget_probe`;
    with several seeds, at the first) and the report shows both."""
    from di2_trl.train.loop import progress_bars

    out = check_study_dir(cfg)
    with progress_bars(progress):
        return _run(cfg, out, progress, log, probe_budget)


def _run(cfg: ReproduceConfig, out: Path, progress: bool, log: Callable[[str], None], probe_budget: int) -> Path:
    from di2_trl.recipes.common import resolve_checkpoint

    clock = _Clock(out / "timing.json")
    init = resolve_checkpoint(cfg.init_from)
    size = study_size(cfg)

    log(f"[1/5] data: {cfg.demos} demos x {len(cfg.tasks)} tasks at {size}px")
    data = clock.run("data", lambda: collect_data(cfg, size, progress))
    subs = seed_configs(cfg)
    for k, sub in enumerate(subs):
        tag = f" (seed {sub.seed}, {k + 1}/{len(subs)})" if cfg.seeds > 1 else ""
        sub_clock = clock if cfg.seeds == 1 else _Clock(check_study_dir(sub) / "timing.json")
        path = run_seed(sub, data, init, sub_clock, progress=progress, log=lambda m, t=tag: log(m + t),
                        probe_budget=probe_budget if k == 0 else 0)
    return path if cfg.seeds == 1 else write_seeds_report(cfg, data)


def run_seed(cfg: ReproduceConfig, data: Path, init: Path, clock: _Clock, *, progress: bool,
             log: Callable[[str], None], probe_budget: int = 0) -> Path:
    """Phases 2–5 of one seed's study (``cfg.out_dir``) on the study's data; returns its ``RESULTS.md``."""
    variants, baselines = study_methods(cfg)
    log(f"[2/5] training {', '.join(variants)} and {len(baselines)} baselines from {init}")
    ckpts = clock.run("train", lambda: train_all(cfg, data, init))
    log(f"[3/5] evaluating: {len(eval_plan(ckpts))} runs x {len(cfg.tasks)} tasks x {cfg.trials} trials")
    results = clock.run("eval", lambda: evaluate_all(cfg, ckpts, progress))
    log("[4/5] analyses: action error (open and closed loop), depth-token fidelity, depth-noise sweep")
    ana = clock.run("analyses", lambda: analyses(cfg, ckpts, data, progress))
    probes = {}
    if probe_budget:
        log(f"[4b] budget probe: DI² and RGB-RF with {probe_budget}x the steps")
        probes[probe_budget] = clock.run(f"probe_budget{probe_budget}x",
                                         lambda: budget_probe(cfg, probe_budget, progress=progress, data=data))
    log("[5/5] report")
    return write_report(cfg, results, ana, probes)


def seed_outcomes(sub: ReproduceConfig, data: Path) -> tuple[list[Any], dict[str, Any]]:
    """A finished seed's evaluations and analyses, read back from its files (nothing runs)."""
    from di2_trl.recipes.reproduce_phases import checkpoints

    ckpts = checkpoints(sub, data)
    missing = [str(p) for p in ckpts.values() if not (p / "checkpoint.json").is_file()]
    if missing:
        raise FileNotFoundError(f"{sub.out_dir}: the seed's study is unfinished (no checkpoint at {missing[0]})")
    return evaluate_all(sub, ckpts, progress=False), analyses(sub, ckpts, data, progress=False)


def write_seeds_report(cfg: ReproduceConfig, data: Path) -> Path:
    """``RESULTS.md``, ``claims.json`` (pooled) and ``machine.json`` at the top of a several-seed study, from
    its seeds' finished studies; returns the path of ``RESULTS.md``."""
    from di2_trl.evaluation.seeds_report import pooled_claims, seeds_markdown

    out = Path(cfg.out_dir)
    subs = seed_configs(cfg)
    outcomes = [seed_outcomes(sub, data) for sub in subs]
    cl = pooled_claims([r for r, _ in outcomes], [a for _, a in outcomes])
    atomic_write_json(out / "claims.json", cl)
    machine = _machine()
    atomic_write_json(out / "machine.json", machine)
    timings = [read_json(Path(sub.out_dir) / "timing.json", "timing") for sub in subs]
    text = seeds_markdown(cfg, [sub.seed for sub in subs], [r for r, _ in outcomes], cl, timings,
                          read_json(out / "timing.json", "timing"), machine)
    atomic_write_text(out / "RESULTS.md", text)
    return out / "RESULTS.md"


def _machine() -> dict[str, Any]:
    return {"python": platform.python_version(), "platform": platform.platform(), "cpus": _cpus(),
            "date": time.strftime("%Y-%m-%d")}


def write_report(cfg: ReproduceConfig, results: list[Any], ana: dict[str, Any],
                 probes: dict[int, Any] | None = None) -> Path:
    """``report.md``, ``claims.json``, ``machine.json`` and ``RESULTS.md`` from the evaluations, the analyses
    and the budget probes (those given and those found in ``out_dir``); returns the path of ``RESULTS.md``."""
    from di2_trl.evaluation.report import build_report
    from di2_trl.evaluation.study_report import claims, results_markdown

    out = Path(cfg.out_dir)
    probes = dict(probes or {})
    for p in sorted(out.glob("probe_budget*x/probe.json")):
        r = read_json(p, "budget probe")
        probes.setdefault(int(r["factor"]), r)
    ana["budget_probes"] = [probes[k] for k in sorted(probes)]
    build_report(results, out / "report.md")
    cl = claims(results, ana)
    atomic_write_json(out / "claims.json", cl)
    machine = _machine()
    atomic_write_json(out / "machine.json", machine)
    text = results_markdown(cfg, results, ana, cl, read_json(out / "timing.json", "timing"), machine, out)
    atomic_write_text(out / "RESULTS.md", text)
    return out / "RESULTS.md"


def budget_probe(cfg: ReproduceConfig, factor: int, *, progress: bool = True,
                 data: Path | None = None) -> dict[str, Any]:
    """DI² and RGB-RF again with ``factor`` times every step budget, on the study's data and from its
    initial policy, evaluated with RGB-only input: does the gap between them depend on the budget?
    Writes ``<out_dir>/probe_budget<factor>x/probe.json`` (resumable)."""
    from di2_trl.evaluation.runner import evaluate
    from di2_trl.evaluation.study_report import compare
    from di2_trl.recipes.common import resolve_checkpoint

    if factor < 1:
        raise ValueError(f"the budget factor must be >= 1, got {factor}")
    root = Path(cfg.out_dir) / f"probe_budget{factor}x"
    data = data or data_dir(cfg)
    if not (data / "manifest.json").is_file():
        raise FileNotFoundError(f"{data}: the study's dataset is missing; run the study first")
    probe = cfg.replace(out_dir=str(root), warmup_steps=cfg.warmup_steps * factor, align_steps=cfg.align_steps * factor,
                        codebook_steps=cfg.codebook_steps * factor, finetune_steps=cfg.finetune_steps * factor)
    ckpts = train_all(probe, data, resolve_checkpoint(cfg.init_from), variants=("di2",), baselines=("rgb",))
    res = {v: evaluate(ckpts[v], cfg.tasks, root / "eval" / "rgb" / v, eval_config(cfg, progress))
           for v in ("rgb", "di2")}

    out = {"factor": factor, "steps": {"warmup": probe.warmup_steps, "align": probe.align_steps,
                                       "codebook": probe.codebook_steps, "finetune": probe.finetune_steps,
                                       "baseline": probe.warmup_steps + probe.finetune_steps},
           "rates": {v: r.overall().to_dict() for v, r in res.items()},
           "per_task": {v: {t: rt.to_dict() for t, rt in r.per_task().items()} for v, r in res.items()},
           "di2_vs_rgb": compare(res["di2"], res["rgb"])}
    atomic_write_json(root / "probe.json", out)
    return out


def _cpus() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def load_config(scale: str, overrides: list[str]) -> ReproduceConfig:
    return ReproduceConfig.from_dict(preset(scale), source=f"--scale {scale}").with_overrides(overrides)


def cli(argv: list[str] | None = None) -> int:
    import argparse

    from di2_trl.commands import reproduce as command

    ap = argparse.ArgumentParser(prog="recipes/reproduce.py", description=__doc__.split("\n", 1)[0])
    command.add_arguments(ap)
    return command.run(ap.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(cli())
