"""The study as its one sequence of phases: what each one does, what it needs first and how much work it is.
The local run does them in this order (:mod:`di2_trl.study.reproduce`), ``--backend ray`` runs the same phases
as Ray tasks (:mod:`di2_trl.study.ray_backend`) and ``di2 reproduce --plan`` prices them with the measured rates
(:mod:`di2_trl.study.plan`).

Phases (``name``: what it writes under ``out_dir``):
- ``data/<suite>/<task>``: the task's demonstrations (``data/tasks/<suite>/<task>``; the episodes are a pure
  function of seed, task and attempt);
- ``data/combine``: the study's training dataset (:func:`di2_trl.study.config.data_dir`);
- ``data/cache``: its frozen-ViT feature cache, built once before the trainings that read it;
- ``train/<variant>/<stage>`` and ``train/di2/baselines/<variant>``: each training run of each pipeline,
  after the run whose checkpoint it starts from (and a distillation baseline after its teacher, DI²'s
  warm-up); a stage that another variant trains alike is not a phase of its own (DI²'s warm-up and align
  serve the DCM alone);
- ``eval/<modality>/<variant>``: each evaluation of the tables, after the training of its checkpoint;
- ``analysis/actions``, ``analysis/features``, ``analysis/noise``: the analyses, after their checkpoints;
- ``probe_budget<K>x`` (with a budget probe), then ``report``, after everything.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from di2_trl.study import runs as jobs
from di2_trl.study.config import (
    ABLATIONS,
    DEPTH_INPUT,
    ReproduceConfig,
    all_seeds,
    data_dir,
    seed_config,
    seed_configs,
    trials_of,
)

COLLECT, COMBINE, CACHE, TRAIN, EVAL = "collect", "combine", "cache", "train", "eval"
OFFLINE, REPORT = "offline", "report"


@dataclasses.dataclass(frozen=True)
class Work:
    """Work of one kind, in the unit its rate takes: ``collect``: demonstrations; ``cache``: frames (one per
    env step of the demonstrations); ``train``: windows (steps × batch), priced by ``rate`` (``train`` rate's
    key: the stage, or ``baseline/<variant>``); ``eval``: env steps at most (every episode to its task's step
    limit) over ``runs`` evaluations; ``offline``: demonstrations replayed by an analysis (no measured rate)."""

    kind: str
    amount: float
    rate: str = ""
    runs: int = 0
    episodes: int = 0
    steps: int = 0  # training steps


@dataclasses.dataclass(frozen=True)
class Phase:
    name: str
    kind: str
    after: tuple[str, ...]
    work: tuple[Work, ...] = ()
    args: dict[str, Any] = dataclasses.field(default_factory=dict)  # what run_phase needs (JSON-able)


def _task_steps(cfg: ReproduceConfig, tasks: list[str], trials: int) -> int:
    """Env steps of ``trials`` episodes of each task, each to the step limit it is evaluated with."""
    from di2_trl import envs

    return sum(trials * (cfg.max_steps or envs.get_task(t).max_steps) for t in tasks)


def _eval_work(cfg: ReproduceConfig, tasks: list[str], trials: int, runs: int = 1) -> Work:
    return Work(EVAL, runs * _task_steps(cfg, tasks, trials), "eval", runs=runs, episodes=runs * len(tasks) * trials)


def _train_work(run: Any) -> Work:
    t = run.config.train
    key = "baseline/" + run.config.variant if run.config.stage == "baseline" else run.config.stage
    return Work(TRAIN, t.steps * t.batch_size, key, steps=t.steps)


def study_phases(cfg: ReproduceConfig, probe_budget: int = 0) -> list[Phase]:
    """Every phase of the study ``cfg`` (with a budget probe of ``probe_budget``× the steps), each after the
    phases it needs; reads only the initial checkpoint's header, runs nothing. With several seeds, each seed's
    phases are named ``seed<k>/…`` (and carry ``args["seed"]``), after the one dataset, and the pooled
    ``report`` comes after every seed's."""
    from di2_trl.checkpoint import resolve_checkpoint

    init = resolve_checkpoint(cfg.init_from)
    data = data_dir(cfg)
    phases = [Phase(f"data/{t}", COLLECT, (), (Work(COLLECT, cfg.demos, "collect", episodes=cfg.demos),),
                    {"task": t}) for t in cfg.tasks]
    phases.append(Phase("data/combine", COMBINE, tuple(p.name for p in phases)))
    frames = Work(CACHE, cfg.demos * len(cfg.tasks), "feature_cache")  # demonstrations; priced per frame
    phases.append(Phase("data/cache", CACHE, ("data/combine",), (frames,)))
    if all_seeds(cfg) == 1:
        return phases + _seed_phases(cfg, data, init, probe_budget, "")
    reports = []
    for k, sub in enumerate(seed_configs(cfg)):
        prefix = f"seed{sub.seed}/"
        phases += [dataclasses.replace(p, args={**p.args, "seed": sub.seed})
                   for p in _seed_phases(sub, data, init, probe_budget if k == 0 else 0, prefix)]
        reports.append(prefix + REPORT)
    phases.append(Phase(REPORT, REPORT, tuple(reports), args={"probe_budget": probe_budget}))
    return phases


def _seed_phases(cfg: ReproduceConfig, data: Path, init: Path, probe_budget: int, prefix: str) -> list[Phase]:
    """One seed's trainings, evaluations, analyses, budget probe and report, named ``prefix + …``."""
    from di2_trl.recipes import pipeline

    phases: list[Phase] = []
    ckpts: dict[str, Path] = {}
    made_by: dict[str, str] = {}
    trained_by: dict[Path, str] = {}  # run directory → the phase that trains it
    for pcfg in jobs.pipeline_configs(cfg, data, init):
        runs = pipeline.stage_runs(pcfg)
        out_of = {r.name: r.out for r in runs}
        for run in (r for r in runs if not r.reused):  # a reused run is the phase of the pipeline that trains it
            name = f"{prefix}train/{pcfg.variant}/{run.name}"
            after = tuple(trained_by[out_of[a]] for a in run.after) or ("data/cache",)
            trained_by[run.out] = name
            phases.append(Phase(name, TRAIN, after, (_train_work(run),), {"variant": pcfg.variant, "run": run.name}))
            variant = jobs.produces(pcfg, run)
            if variant:
                ckpts[variant], made_by[variant] = run.model, name
    for name, modality, ck, label in jobs.eval_plan(ckpts):
        variant = next(v for v, p in ckpts.items() if p == ck)
        phases.append(Phase(f"{prefix}eval/{name}", EVAL, (made_by[variant],),
                            (_eval_work(cfg, cfg.tasks, trials_of(cfg, variant)),),
                            {"name": name, "modality": modality, "variant": variant, "label": label}))
    compared = [v for v in ("di2", *ABLATIONS) if v in ckpts]
    if len(compared) > 1:  # the action errors compare DI² with its ablations
        replay = Work(OFFLINE, cfg.analysis_episodes * len(compared), episodes=cfg.analysis_episodes)
        phases.append(Phase(f"{prefix}analysis/actions", OFFLINE, tuple(made_by[v] for v in compared), (replay,)))
        phases.append(Phase(f"{prefix}analysis/closed_loop", EVAL, tuple(made_by[v] for v in compared),
                            (_eval_work(cfg, cfg.tasks, cfg.closed_loop_trials, len(compared)),)))
    phases.append(Phase(f"{prefix}analysis/features", OFFLINE, (made_by["di2"],),
                        (Work(OFFLINE, cfg.analysis_episodes, episodes=cfg.analysis_episodes),)))
    if cfg.noise_tasks:
        depth = [v for v in DEPTH_INPUT if v in ckpts]
        noise_tasks = cfg.tasks[: cfg.noise_tasks]
        noise_runs = len(cfg.noise_severities) * (len(depth) + 1) + 1  # + DI² on RGB, once
        # without noise (and on RGB) the sweep's runs are the tables' evaluations' first states: copied, not run
        tables = [f"rgbd/{v}" for v in (*depth, "di2")] + ["rgb/di2"]
        fits = [cfg.noise_trials <= trials_of(cfg, name.split("/")[1]) for name in tables]
        reused = (sum(fits[:-1]) if 0.0 in cfg.noise_severities else 0) + fits[-1]
        phases.append(Phase(f"{prefix}analysis/noise", EVAL,
                            (*(made_by[v] for v in (*depth, "di2")), *(f"{prefix}eval/{name}" for name in tables)),
                            (_eval_work(cfg, noise_tasks, cfg.noise_trials, noise_runs - reused),)))
    if probe_budget:
        probe = jobs.trainings(jobs.probe_config(cfg, probe_budget), data, init, jobs.PROBE_METHODS[:1],
                               jobs.PROBE_METHODS[1:])
        priced = (*(_train_work(r) for _, r in probe), _eval_work(cfg, cfg.tasks, cfg.trials, len(jobs.PROBE_METHODS)))
        phases.append(Phase(f"{prefix}probe_budget{probe_budget}x", TRAIN, ("data/cache",), priced,
                            {"factor": probe_budget}))
    phases.append(Phase(prefix + REPORT, REPORT, ("data/cache", *(p.name for p in phases)),
                        args={"probe_budget": probe_budget}))
    return phases


def phase_training(cfg: ReproduceConfig, phase: Phase) -> Any:
    """The training run (:class:`~di2_trl.recipes.pipeline.StageRun`) that ``phase``, a training of study
    ``cfg``, does: its config is exactly what the study trains."""
    if phase.kind != TRAIN or "run" not in phase.args:
        raise ValueError(f"phase {phase.name!r} is not a training run of a pipeline")
    data = data_dir(cfg)  # a seed's study trains on the study's one dataset
    return _training(seed_config(cfg, phase.args["seed"]) if "seed" in phase.args else cfg, phase, data)


def _training(cfg: ReproduceConfig, phase: Phase, data: Path) -> Any:
    from di2_trl.checkpoint import resolve_checkpoint

    a = phase.args
    return next(r for p, r in jobs.trainings(cfg, data, resolve_checkpoint(cfg.init_from))
                if p.variant == a["variant"] and r.name == a["run"])


def run_phase(cfg: ReproduceConfig, phase: Phase, *, progress: bool = False) -> None:
    """Do ``phase`` (each kind resumes what an interrupted attempt left: collection, training and evaluation
    continue, the analyses and the combined dataset are written once)."""
    from di2_trl.train.loop import progress_bars

    with progress_bars(progress):
        do_phase(cfg, phase, progress)


def do_phase(cfg: ReproduceConfig, phase: Phase, progress: bool) -> Path | None:
    """:func:`run_phase` inside the caller's progress bars; a report phase returns its ``RESULTS.md``."""
    from di2_trl.checkpoint import resolve_checkpoint
    from di2_trl.recipes import pipeline

    data, kind, name = data_dir(cfg), phase.kind, phase.name
    if "seed" in phase.args:  # a seed's phase: that seed's study, on the one dataset
        cfg = seed_config(cfg, phase.args["seed"])
        name = name.split("/", 1)[1]
    elif kind == REPORT and all_seeds(cfg) > 1:
        return jobs.write_seeds_report(cfg, data)
    if kind == COLLECT:
        jobs.collect_task(cfg, phase.args["task"], progress)
    elif kind == COMBINE:
        jobs.combine_tasks(cfg)
    elif kind == CACHE:
        from di2_trl.recipes.common import DistInfo, stage_data, stage_model

        first = pipeline.stage_runs(jobs.pipeline_configs(cfg, data, resolve_checkpoint(cfg.init_from))[0])[0]
        stage_data(first.config, stage_model(first.config).chains, DistInfo())  # builds the cache on first use
    elif kind == TRAIN and "factor" in phase.args:
        jobs.budget_probe(cfg, int(phase.args["factor"]), progress=progress, data=data)
    elif kind == TRAIN:
        pipeline.run_one(_training(cfg, phase, data), resume=True)
    elif kind == EVAL and name == "analysis/noise":
        jobs.analysis_noise(cfg, jobs.checkpoints(cfg, data), progress)
    elif kind == EVAL and name == "analysis/closed_loop":
        jobs.analysis_closed_loop(cfg, jobs.checkpoints(cfg, data), progress)
    elif kind == EVAL:
        a = phase.args
        jobs.evaluate_one(cfg, a["name"], a["modality"], jobs.checkpoints(cfg, data)[a["variant"]], a["label"],
                          progress)
    elif name == "analysis/actions":
        jobs.analysis_actions(cfg, jobs.checkpoints(cfg, data), data, progress)
    elif name == "analysis/features":
        jobs.analysis_features(cfg, jobs.checkpoints(cfg, data), data, progress)
    elif kind == REPORT:
        return jobs.report(cfg, data, progress)
    else:
        raise ValueError(f"phase {phase.name!r}: unknown kind {kind!r}")
    return None
