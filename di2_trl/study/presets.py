"""The training config a preset runs for one stage: ``di2 train STAGE --preset small|paper|quickstart``.

A preset is a study (``small``, ``paper``: :func:`di2_trl.study.config.preset`) or the quickstart
(:func:`di2_trl.recipes.quickstart.pipeline_config`); each stage trains as its YAML
(``recipes/configs/<stage>.yaml``) says but for what the preset states. The config returned here is the one
the study's plan (or the quickstart) builds for that stage, so ``--print-config`` shows exactly what it runs.
"""

from __future__ import annotations

import difflib
from pathlib import Path
from typing import Any

from di2_trl.config import ConfigError
from di2_trl.study.config import SCALES, data_dir, load_config

PRESETS = ("quickstart", *SCALES)
QUICKSTART_OUT = "runs/quickstart"  # `di2 quickstart --out DIR` has no default; this stands in for DIR


def check_preset(name: str) -> str:
    if name not in PRESETS:
        close = difflib.get_close_matches(name, PRESETS, n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise ConfigError(f"--preset: unknown preset '{name}'{hint}; presets: {', '.join(PRESETS)}")
    return name


def preset_trainings(name: str) -> list[Any]:
    """Every training run (:class:`~di2_trl.recipes.pipeline.StageRun`) that preset ``name`` trains, in its
    order: a study's, those of its plan's training phases (a stage one variant takes from another is not
    trained again); nothing is run."""
    from di2_trl.checkpoint import resolve_checkpoint
    from di2_trl.recipes import pipeline

    if check_preset(name) == "quickstart":
        from di2_trl.recipes.quickstart import pipeline_config

        out = Path(QUICKSTART_OUT)
        return pipeline.stage_runs(pipeline_config(out / "data", resolve_checkpoint("shipped"), out))
    from di2_trl.study.phases import TRAIN, study_phases
    from di2_trl.study.runs import trainings

    cfg = load_config(name, [])
    # the runs :func:`di2_trl.study.phases.phase_training` finds for the plan's phases, looked up at once
    planned = {(p.args["variant"], p.args["run"]) for p in study_phases(cfg) if p.kind == TRAIN and "run" in p.args}
    return [r for p, r in trainings(cfg, data_dir(cfg), resolve_checkpoint(cfg.init_from))
            if (p.variant, r.name) in planned]


def stage_config(name: str, stage: str, variant: str) -> Any:
    """The :class:`~di2_trl.recipes.common.RunConfig` that preset ``name`` trains ``variant`` with at
    ``stage`` (``baseline`` for a baseline)."""
    runs = preset_trainings(name)
    for run in runs:
        if run.config.stage == stage and run.config.variant == variant:
            return run.config
    trained = sorted({f"{r.config.stage} {r.config.variant}" for r in runs})
    raise ConfigError(f"--preset {name}: it does not train stage '{stage}' of variant '{variant}' (a stage that "
                      f"a variant takes from another one's run is not trained again); it trains {', '.join(trained)}")
