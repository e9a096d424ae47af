"""The study's work, one function per piece (:mod:`di2_trl.study.phases` orders them): a task's
demonstrations, the combined dataset, the training pipelines, each evaluation of the tables, the analyses, the
budget probe and the reports. Each resumes what an interrupted attempt left, or is found complete."""

from __future__ import annotations

import platform
import time
from pathlib import Path
from typing import Any

from di2_trl.io import atomic_write_json, atomic_write_text, read_json
from di2_trl.policies import VARIANTS
from di2_trl.study.config import (
    ABLATIONS,
    BASELINES,
    CONTROLS,
    DEPTH_INPUT,
    OURS_STAR,
    ReproduceConfig,
    by_suite,
    confirmatory_states,
    data_dir,
    seed_configs,
    study_methods,
    study_size,
    task_data_dir,
    trials_of,
)

ANALYSIS_ROOT = "analysis"


# ------------------------------------------------------------------------------------------------- data
def collect_task(cfg: ReproduceConfig, task: str, progress: bool) -> Path | None:
    """``task``'s demonstrations (the episodes are a pure function of seed, task and attempt); nothing once the
    study's dataset is combined (a study whose data were collected another way resumes without collecting)."""
    from di2_trl.data.collect import CollectConfig, collect
    from di2_trl.data.manifest import MANIFEST

    if (data_dir(cfg) / MANIFEST).is_file():
        return None
    ccfg = CollectConfig(suite=task.split("/", 1)[0], tasks=[task], demos=cfg.demos, size=study_size(cfg),
                         seed=cfg.seed)
    return collect(ccfg, task_data_dir(cfg, task), workers=cfg.workers, progress=progress)


def combine_tasks(cfg: ReproduceConfig) -> Path:
    """The study's dataset (:func:`data_dir`) from the tasks' collections, suite by suite, each suite's tasks
    in their order (written once)."""
    from di2_trl.data.combine import combine_datasets
    from di2_trl.data.manifest import MANIFEST

    data = data_dir(cfg)
    if not (data / MANIFEST).is_file():
        combine_datasets([task_data_dir(cfg, t) for ts in by_suite(cfg.tasks).values() for t in ts], data)
    return data


# --------------------------------------------------------------------------------------------- training
def pipeline_configs(cfg: ReproduceConfig, data: Path, init: Path, variants: tuple[str, ...] | None = None,
                     baselines: tuple[str, ...] | None = None) -> list[Any]:
    """The training pipeline of each variant (DI²'s carries the baselines), as the study trains them
    (default: the study's methods, :func:`study_methods`). Each stage trains as its YAML says
    (``recipes/configs/<stage>.yaml``), but for what the study states: steps, batch, learning rate, warm-up."""
    from di2_trl.recipes import pipeline

    chosen = study_methods(cfg)
    variants = chosen[0] if variants is None else variants
    baselines = chosen[1] if baselines is None else baselines

    _, window = pipeline.init_policy_shape(init)

    def stage(steps: int, lr: float | None, warm: int | None = 20) -> dict[str, Any]:
        every = max(1, steps // 3)
        optim = {**({"lr": lr} if lr is not None else {}), **({"warmup_steps": warm} if warm is not None else {})}
        return {"batch_size": cfg.batch_size, "steps": steps, "ckpt_every": every, "val_every": every,
                "seed": cfg.seed, **({"optim": optim} if optim else {})}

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
            "codebook": stage(cfg.codebook_steps, cfg.lr, None),  # codebook.yaml's Adam without warm-up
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


def trainings(cfg: ReproduceConfig, data: Path, init: Path, variants: tuple[str, ...] | None = None,
              baselines: tuple[str, ...] | None = None) -> list[tuple[Any, Any]]:
    """(pipeline config, training run) of every training of the study, in the order the study trains them."""
    from di2_trl.recipes import pipeline

    return [(p, run) for p in pipeline_configs(cfg, data, init, variants, baselines) for run in pipeline.stage_runs(p)]


def produces(pcfg: Any, run: Any) -> str:
    """The method whose final checkpoint ``run`` writes ("" for an intermediate stage)."""
    if run.name == "finetune":
        return str(pcfg.variant)
    return run.name.removeprefix("baselines/") if run.name.startswith("baselines/") else ""


def checkpoints(cfg: ReproduceConfig, data: Path | None = None, variants: tuple[str, ...] | None = None,
                baselines: tuple[str, ...] | None = None) -> dict[str, Path]:
    """{method: final checkpoint} of the study's trainings (where they are or will be) on ``data`` (default:
    the study's dataset)."""
    from di2_trl.checkpoint import resolve_checkpoint

    runs = trainings(cfg, data or data_dir(cfg), resolve_checkpoint(cfg.init_from), variants, baselines)
    return {produces(p, r): r.model for p, r in runs if produces(p, r)}


def train_all(cfg: ReproduceConfig, data: Path, init: Path, variants: tuple[str, ...] | None = None,
              baselines: tuple[str, ...] | None = None) -> dict[str, Path]:
    """{method: final checkpoint}, every training run in order (each resumable; a reused run checked, not
    trained; default: the study's methods)."""
    from di2_trl.recipes import pipeline

    ckpts: dict[str, Path] = {}
    for pcfg, run in trainings(cfg, data, init, variants, baselines):
        model = pipeline.run_one(run, resume=True)
        if produces(pcfg, run):
            ckpts[produces(pcfg, run)] = model
    return ckpts


# ------------------------------------------------------------------------------------------- evaluation
def eval_plan(ckpts: dict[str, Path]) -> list[tuple[str, str, Path, str]]:
    """(run name, modality, checkpoint, label) of every evaluation of the tables (of the methods in ``ckpts``)."""
    plan = [(f"rgb/{v}", "rgb", ckpts[v], "") for v in (*BASELINES, *ABLATIONS, "di2", *CONTROLS) if v in ckpts]
    plan += [(f"rgbd/{v}", "rgbd", ckpts[v], "") for v in DEPTH_INPUT if v in ckpts]
    plan.append(("rgbd/di2", "rgbd", ckpts["di2"], OURS_STAR))
    # the depth controls with real depth, where they have an RGB-D chain (the RGB-D rows of their shares)
    plan += [(f"rgbd/{v}", "rgbd", ckpts[v], VARIANTS[v].rgbd_label) for v in CONTROLS
             if v in ckpts and VARIANTS[v].rgbd_deploy_depth is not None]
    return plan


def eval_config(cfg: ReproduceConfig, progress: bool, method: str = "") -> Any:
    """The evaluation of ``method`` (its trials: :func:`~di2_trl.study.config.trials_of`)."""
    from di2_trl.evaluation.runner import EvalConfig

    return EvalConfig(trials=trials_of(cfg, method) if method else cfg.trials, workers=cfg.workers,
                      envs_per_worker=cfg.envs_per_worker, seed=cfg.seed, backend=cfg.eval_backend,
                      max_steps=cfg.max_steps, progress=progress)


def evaluate_one(cfg: ReproduceConfig, name: str, modality: str, ck: Path, label: str, progress: bool) -> Any:
    """One evaluation of :func:`eval_plan` into ``<out_dir>/eval/<name>`` (resumable)."""
    from di2_trl.evaluation.runner import evaluate

    video = cfg.videos if name in ("rgb/di2", "rgb/rgb") else 0
    ecfg = eval_config(cfg, progress, name.split("/", 1)[1])  # rgb/di2, rgbd/di2: DI²'s trials
    return evaluate(ck, cfg.tasks, Path(cfg.out_dir) / "eval" / name,
                    ecfg.replace(modality=modality, label=label, video=video))


def evaluate_all(cfg: ReproduceConfig, ckpts: dict[str, Path], progress: bool) -> list[Any]:
    return [evaluate_one(cfg, name, modality, ck, label, progress) for name, modality, ck, label in eval_plan(ckpts)]


# --------------------------------------------------------------------------------------------- analyses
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


def noise_specs(ckpts: dict[str, Path]) -> dict[str, str]:
    """The checkpoints of the depth-noise sweep (the depth-input methods and DI² on RGB-D and on RGB), each with
    the table's evaluation of it (:func:`eval_plan`), whose first states are its run without noise."""
    specs = {str(ckpts[v]): f"rgbd/{v}" for v in DEPTH_INPUT if v in ckpts}
    return {**specs, f"{ckpts['di2']}@rgbd": "rgbd/di2", f"{ckpts['di2']}@rgb": "rgb/di2"}


def analysis_noise(cfg: ReproduceConfig, ckpts: dict[str, Path], progress: bool) -> Any:
    """The depth-noise robustness sweep (each of its evaluations resumable; None with ``noise_tasks=0``)."""
    from di2_trl.evaluation.analysis_noise import noise_sweep

    if not cfg.noise_tasks:
        return None
    ecfg = eval_config(cfg, progress).replace(trials=cfg.noise_trials)
    specs = noise_specs(ckpts)
    # the table's evaluations ran first in every order the study runs in; one not there yet is simply not reused
    reuse = {spec: Path(cfg.out_dir) / "eval" / name for spec, name in specs.items()
             if (Path(cfg.out_dir) / "eval" / name / "run.json").is_file()}
    return noise_sweep(list(specs), cfg.tasks[: cfg.noise_tasks], cfg.noise_severities,
                       Path(cfg.out_dir) / ANALYSIS_ROOT / "noise", ecfg, reuse)


def analyses(cfg: ReproduceConfig, ckpts: dict[str, Path], data: Path, progress: bool) -> dict[str, Any]:
    return {"actions": analysis_actions(cfg, ckpts, data, progress),
            "closed_loop": analysis_closed_loop(cfg, ckpts, progress),
            "features": analysis_features(cfg, ckpts, data, progress),
            "noise": analysis_noise(cfg, ckpts, progress)}


# ------------------------------------------------------------------------------------------ budget probe
PROBE_METHODS = ("di2", "rgb")  # the variant and the baseline the probe trains again


def probe_config(cfg: ReproduceConfig, factor: int) -> ReproduceConfig:
    """The budget probe's study: ``factor`` times every step budget, in ``<out_dir>/probe_budget<factor>x``."""
    if factor < 1:
        raise ValueError(f"the budget factor must be >= 1, got {factor}")
    return cfg.replace(out_dir=str(Path(cfg.out_dir) / f"probe_budget{factor}x"),
                       warmup_steps=cfg.warmup_steps * factor, align_steps=cfg.align_steps * factor,
                       codebook_steps=cfg.codebook_steps * factor, finetune_steps=cfg.finetune_steps * factor)


def budget_probe(cfg: ReproduceConfig, factor: int, *, progress: bool = True,
                 data: Path | None = None) -> dict[str, Any]:
    """DI² and RGB-RF again with ``factor`` times every step budget, on the study's data and from its
    initial policy, evaluated with RGB-only input: does the gap between them depend on the budget?
    Writes ``<out_dir>/probe_budget<factor>x/probe.json`` (resumable)."""
    from di2_trl.checkpoint import resolve_checkpoint
    from di2_trl.evaluation.runner import evaluate
    from di2_trl.study.report import compare

    probe = probe_config(cfg, factor)
    root = Path(probe.out_dir)
    data = data or data_dir(cfg)
    if not (data / "manifest.json").is_file():
        raise FileNotFoundError(f"{data}: the study's dataset is missing; run the study first")
    ckpts = train_all(probe, data, resolve_checkpoint(cfg.init_from), variants=PROBE_METHODS[:1],
                      baselines=PROBE_METHODS[1:])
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


# ---------------------------------------------------------------------------------------------- reports
def machine() -> dict[str, Any]:
    import os

    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return {"python": platform.python_version(), "platform": platform.platform(), "cpus": cpus,
            "date": time.strftime("%Y-%m-%d")}


def write_report(cfg: ReproduceConfig, results: list[Any], ana: dict[str, Any],
                 probes: dict[int, Any] | None = None) -> Path:
    """``report.md``, ``claims.json``, ``machine.json`` and ``RESULTS.md`` from the evaluations, the analyses
    and the budget probes (those given and those found in ``out_dir``); returns the path of ``RESULTS.md``."""
    from di2_trl.evaluation.report import build_report, first_states
    from di2_trl.study.report import results_markdown, study_claims

    out = Path(cfg.out_dir)
    probes = dict(probes or {})
    for p in sorted(out.glob("probe_budget*x/probe.json")):
        r = read_json(p, "budget probe")
        probes.setdefault(int(r["factor"]), r)
    ana["budget_probes"] = [probes[k] for k in sorted(probes)]
    # the per-run tables and charts compare every method on the states all ran; the claims pair as cross_group says
    shown, n = first_states(results) if cfg.cross_group == "shared" else (results, None)
    build_report(shown, out / "report.md",
                 note="" if n is None else f"Every run cut to the initial states all ran: the first {n} per task "
                                           "(the headline methods ran more; RESULTS.md and claims.json use them).")
    cl = study_claims(results, ana, cfg.equivalence_margin, confirmatory_states(cfg),
                      cfg.cross_group == "shared")
    atomic_write_json(out / "claims.json", cl)
    mach = machine()
    atomic_write_json(out / "machine.json", mach)
    text = results_markdown(cfg, results, ana, cl, read_json(out / "timing.json", "timing"), mach, out)
    atomic_write_text(out / "RESULTS.md", text)
    return out / "RESULTS.md"


def report(cfg: ReproduceConfig, data: Path, progress: bool) -> Path:
    """One seed's report from its finished evaluations and analyses (read back: nothing runs)."""
    ckpts = checkpoints(cfg, data)
    return write_report(cfg, evaluate_all(cfg, ckpts, progress), analyses(cfg, ckpts, data, progress))


def seed_outcomes(sub: ReproduceConfig, data: Path) -> tuple[list[Any], dict[str, Any]]:
    """A finished seed's evaluations and analyses, read back from its files (nothing runs)."""
    ckpts = checkpoints(sub, data)
    missing = [str(p) for p in ckpts.values() if not (p / "checkpoint.json").is_file()]
    if missing:
        raise FileNotFoundError(f"{sub.out_dir}: the seed's study is unfinished (no checkpoint at {missing[0]})")
    return evaluate_all(sub, ckpts, progress=False), analyses(sub, ckpts, data, progress=False)


def write_seeds_report(cfg: ReproduceConfig, data: Path) -> Path:
    """``RESULTS.md``, ``claims.json`` (pooled) and ``machine.json`` at the top of a several-seed study, from
    its seeds' finished studies; returns the path of ``RESULTS.md``."""
    from di2_trl.study.seeds_report import pooled_claims, seeds_markdown

    out = Path(cfg.out_dir)
    subs = seed_configs(cfg)
    outcomes = [seed_outcomes(sub, data) for sub in subs]
    cl = pooled_claims([r for r, _ in outcomes], [a for _, a in outcomes], cfg.equivalence_margin,
                       confirmatory_states(cfg), cfg.cross_group == "shared")
    atomic_write_json(out / "claims.json", cl)
    mach = machine()
    atomic_write_json(out / "machine.json", mach)
    timings = [read_json(Path(sub.out_dir) / "timing.json", "timing") for sub in subs]
    text = seeds_markdown(cfg, [sub.seed for sub in subs], [r for r, _ in outcomes], cl, timings,
                          read_json(out / "timing.json", "timing"), mach)
    atomic_write_text(out / "RESULTS.md", text)
    return out / "RESULTS.md"

