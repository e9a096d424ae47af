"""The study of ``recipes/reproduce.py`` as a graph of phases: what each one does, what it needs first and
how much work it is. ``di2 reproduce --plan`` prices the work with the measured rates
(``recipes/reproduce_plan.py``); ``--backend ray`` runs the phases as Ray tasks (``recipes/reproduce_ray.py``).

Phases (``name``: what it writes under ``out_dir``):
- ``data/<suite>/<task>``: the task's demonstrations (``data/tasks/<suite>/<task>``; the episodes are a pure
  function of seed, task and attempt, so they are those of the one-machine run);
- ``data/combine``: the study's training dataset (:func:`recipes.reproduce.data_dir`);
- ``data/cache``: its frozen-ViT feature cache, built once before the trainings that read it;
- ``train/<variant>/<stage>`` and ``train/di2/baselines/<variant>``: each training run of each pipeline,
  after the run whose checkpoint it starts from (and cmkd / crd after their teacher, DI²'s warm-up); a stage
  that another variant trains alike is not a phase of its own (DI²'s warm-up and align serve the DCM alone);
- ``eval/<modality>/<variant>``: each evaluation of the tables, after the training of its checkpoint;
- ``analysis/actions``, ``analysis/features``, ``analysis/noise``: the analyses, after their checkpoints;
- ``probe_budget<K>x`` (with a budget probe), then ``report``, after everything.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from di2_trl.recipes import reproduce as study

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


def _task_steps(cfg: study.ReproduceConfig, tasks: list[str], trials: int) -> int:
    """Env steps of ``trials`` episodes of each task, each to the step limit it is evaluated with."""
    from di2_trl import envs

    return sum(trials * (cfg.max_steps or envs.get_task(t).max_steps) for t in tasks)


def _eval_work(cfg: study.ReproduceConfig, tasks: list[str], trials: int, runs: int = 1) -> Work:
    return Work(EVAL, runs * _task_steps(cfg, tasks, trials), "eval", runs=runs, episodes=runs * len(tasks) * trials)


def _train_work(run: Any) -> Work:
    t = run.config.train
    key = "baseline/" + run.config.variant if run.config.stage == "baseline" else run.config.stage
    return Work(TRAIN, t.steps * t.batch_size, key, steps=t.steps)


def study_phases(cfg: study.ReproduceConfig, probe_budget: int = 0) -> list[Phase]:
    """Every phase of the study ``cfg`` (with a budget probe of ``probe_budget``× the steps), each after the
    phases it needs; reads only the initial checkpoint's header, runs nothing. With several seeds, each seed's
    phases are named ``seed<k>/…`` (and carry ``args["seed"]``), after the one dataset, and the pooled
    ``report`` comes after every seed's."""
    from di2_trl.recipes.common import resolve_checkpoint

    init = resolve_checkpoint(cfg.init_from)
    data = study.data_dir(cfg)
    phases = [Phase(f"data/{t}", COLLECT, (), (Work(COLLECT, cfg.demos, "collect", episodes=cfg.demos),),
                    {"task": t}) for t in cfg.tasks]
    phases.append(Phase("data/combine", COMBINE, tuple(p.name for p in phases)))
    frames = Work(CACHE, cfg.demos * len(cfg.tasks), "feature_cache")  # demonstrations; priced per frame
    phases.append(Phase("data/cache", CACHE, ("data/combine",), (frames,)))
    if cfg.seeds == 1:
        return phases + _seed_phases(cfg, data, init, probe_budget, "")
    reports = []
    for k, sub in enumerate(study.seed_configs(cfg)):
        prefix = f"seed{sub.seed}/"
        phases += [dataclasses.replace(p, args={**p.args, "seed": sub.seed})
                   for p in _seed_phases(sub, data, init, probe_budget if k == 0 else 0, prefix)]
        reports.append(prefix + REPORT)
    phases.append(Phase(REPORT, REPORT, tuple(reports), args={"probe_budget": probe_budget}))
    return phases


def _seed_phases(cfg: study.ReproduceConfig, data: Path, init: Path, probe_budget: int, prefix: str) -> list[Phase]:
    """One seed's trainings, evaluations, analyses, budget probe and report, named ``prefix + …``."""
    from di2_trl.recipes import pipeline

    phases: list[Phase] = []
    ckpts: dict[str, Path] = {}
    made_by: dict[str, str] = {}
    trained_by: dict[Path, str] = {}  # run directory → the phase that trains it
    for pcfg in study.pipeline_configs(cfg, data, init):
        runs = pipeline.stage_runs(pcfg)
        out_of = {r.name: r.out for r in runs}
        for run in (r for r in runs if not r.reused):  # a reused run is the phase of the pipeline that trains it
            name = f"{prefix}train/{pcfg.variant}/{run.name}"
            after = tuple(trained_by[out_of[a]] for a in run.after) or ("data/cache",)
            trained_by[run.out] = name
            phases.append(Phase(name, TRAIN, after, (_train_work(run),), {"variant": pcfg.variant, "run": run.name}))
            variant = _produces(pcfg, run)
            if variant:
                ckpts[variant], made_by[variant] = run.model, name
    for name, modality, ck, label in study.eval_plan(ckpts):
        variant = next(v for v, p in ckpts.items() if p == ck)
        phases.append(Phase(f"{prefix}eval/{name}", EVAL, (made_by[variant],),
                            (_eval_work(cfg, cfg.tasks, cfg.trials),),
                            {"name": name, "modality": modality, "variant": variant, "label": label}))
    compared = [v for v in ("di2", *study.ABLATIONS) if v in ckpts]
    if len(compared) > 1:  # the action errors compare DI² with its ablations
        replay = Work(OFFLINE, cfg.analysis_episodes * len(compared), episodes=cfg.analysis_episodes)
        phases.append(Phase(f"{prefix}analysis/actions", OFFLINE, tuple(made_by[v] for v in compared), (replay,)))
        phases.append(Phase(f"{prefix}analysis/closed_loop", EVAL, tuple(made_by[v] for v in compared),
                            (_eval_work(cfg, cfg.tasks, cfg.closed_loop_trials, len(compared)),)))
    phases.append(Phase(f"{prefix}analysis/features", OFFLINE, (made_by["di2"],),
                        (Work(OFFLINE, cfg.analysis_episodes, episodes=cfg.analysis_episodes),)))
    if cfg.noise_tasks:
        depth = [v for v in study.DEPTH_INPUT if v in ckpts]
        noise_tasks = cfg.tasks[: cfg.noise_tasks]
        noise_runs = len(cfg.noise_severities) * (len(depth) + 1) + 1  # + DI² on RGB, once
        phases.append(Phase(f"{prefix}analysis/noise", EVAL, tuple(made_by[v] for v in (*depth, "di2")),
                            (_eval_work(cfg, noise_tasks, cfg.noise_trials, noise_runs),)))
    if probe_budget:
        probe = cfg.replace(out_dir=str(Path(cfg.out_dir) / f"probe_budget{probe_budget}x"),
                            warmup_steps=cfg.warmup_steps * probe_budget, align_steps=cfg.align_steps * probe_budget,
                            codebook_steps=cfg.codebook_steps * probe_budget,
                            finetune_steps=cfg.finetune_steps * probe_budget)
        runs = pipeline.stage_runs(study.pipeline_configs(probe, data, init, ("di2",), ("rgb",))[0])
        work = (*(_train_work(r) for r in runs), _eval_work(cfg, cfg.tasks, cfg.trials, 2))
        phases.append(Phase(f"{prefix}probe_budget{probe_budget}x", TRAIN, ("data/cache",), work,
                            {"factor": probe_budget}))
    phases.append(Phase(prefix + REPORT, REPORT, ("data/cache", *(p.name for p in phases)),
                        args={"probe_budget": probe_budget}))
    return phases


def _trainings(cfg: study.ReproduceConfig, data: Path, init: Path) -> list[tuple[Any, Any]]:
    """(pipeline config, training run) of every training of the study, in the order the local run trains."""
    from di2_trl.recipes import pipeline

    return [(p, run) for p in study.pipeline_configs(cfg, data, init) for run in pipeline.stage_runs(p)]


def _produces(pcfg: Any, run: Any) -> str:
    """The method whose final checkpoint ``run`` writes ("" for an intermediate stage)."""
    if run.name == "finetune":
        return str(pcfg.variant)
    return run.name.removeprefix("baselines/") if run.name.startswith("baselines/") else ""


def checkpoints(cfg: study.ReproduceConfig, data: Path | None = None) -> dict[str, Path]:
    """{method: final checkpoint} of the study's trainings (where they are or will be) on ``data`` (default:
    the study's dataset)."""
    from di2_trl.recipes.common import resolve_checkpoint

    runs = _trainings(cfg, data or study.data_dir(cfg), resolve_checkpoint(cfg.init_from))
    return {_produces(p, r): r.model for p, r in runs if _produces(p, r)}


def task_data_dir(cfg: study.ReproduceConfig, task: str) -> Path:
    return Path(cfg.out_dir) / "data" / "tasks" / task


def run_phase(cfg: study.ReproduceConfig, phase: Phase, *, progress: bool = False) -> None:
    """Do ``phase`` (each kind resumes what an interrupted attempt left: collection, training and evaluation
    continue, the analyses and the combined dataset are written once)."""
    from di2_trl.train.loop import progress_bars

    with progress_bars(progress):
        _run_phase(cfg, phase, progress)


def _run_phase(cfg: study.ReproduceConfig, phase: Phase, progress: bool) -> None:
    from di2_trl.recipes import pipeline
    from di2_trl.recipes.common import resolve_checkpoint

    data, kind, name = study.data_dir(cfg), phase.kind, phase.name
    if "seed" in phase.args:  # a seed's phase: that seed's study, on the one dataset
        cfg = next(s for s in study.seed_configs(cfg) if s.seed == phase.args["seed"])
        name = name.split("/", 1)[1]
    elif kind == REPORT and cfg.seeds > 1:
        study.write_seeds_report(cfg, data)
        return
    if kind == COLLECT:
        from di2_trl.data.collect import CollectConfig, collect

        task = phase.args["task"]
        ccfg = CollectConfig(suite=task.split("/", 1)[0], tasks=[task], demos=cfg.demos, size=study.study_size(cfg),
                             seed=cfg.seed)
        collect(ccfg, task_data_dir(cfg, task), workers=cfg.workers, progress=progress)
    elif kind == COMBINE:
        from di2_trl.data.combine import combine_datasets
        from di2_trl.data.manifest import MANIFEST

        if not (data / MANIFEST).is_file():
            combine_datasets([task_data_dir(cfg, t) for t in cfg.tasks], data)
    elif kind == CACHE:
        from di2_trl.recipes.common import DistInfo, stage_data, stage_model

        first = pipeline.stage_runs(study.pipeline_configs(cfg, data, resolve_checkpoint(cfg.init_from))[0])[0]
        stage_data(first.config, stage_model(first.config).chains, DistInfo())  # builds the cache on first use
    elif kind == TRAIN and "factor" in phase.args:
        study.budget_probe(cfg, int(phase.args["factor"]), progress=progress, data=data)
    elif kind == TRAIN:
        a = phase.args
        run = next(r for p, r in _trainings(cfg, data, resolve_checkpoint(cfg.init_from))
                   if p.variant == a["variant"] and r.name == a["run"])
        pipeline.run_one(run, resume=True)
    elif kind == EVAL and name == "analysis/noise":
        study.analysis_noise(cfg, checkpoints(cfg, data), progress)
    elif kind == EVAL and name == "analysis/closed_loop":
        study.analysis_closed_loop(cfg, checkpoints(cfg, data), progress)
    elif kind == EVAL:
        a = phase.args
        study.evaluate_one(cfg, a["name"], a["modality"], checkpoints(cfg, data)[a["variant"]], a["label"], progress)
    elif name == "analysis/actions":
        study.analysis_actions(cfg, checkpoints(cfg, data), data, progress)
    elif name == "analysis/features":
        study.analysis_features(cfg, checkpoints(cfg, data), data, progress)
    elif kind == REPORT:
        ckpts = checkpoints(cfg, data)
        results = study.evaluate_all(cfg, ckpts, progress)  # complete: read back, nothing runs
        study.write_report(cfg, results, study.analyses(cfg, ckpts, data, progress))
    else:
        raise ValueError(f"phase {phase.name!r}: unknown kind {kind!r}")
