"""The paper's study on the project's suites, in one resumable command, here: every phase of
:func:`di2_trl.study.phases.study_phases` in its order (``--backend ray`` runs the same phases as Ray tasks).

    di2 reproduce --scale small            # or: python recipes/reproduce.py --scale small
    di2 reproduce --scale paper            # the full protocol (distributed evaluation)
    di2 reproduce --scale small trials=30  # any field of ReproduceConfig as key=value

Phases, each skipped when its files are complete (rerun the same command to continue):
1. data — RGB-D demonstrations of the chosen target-suite tasks, one collection per task, combined;
2. train — from the shipped pre-trained RGB policy, on that data: the DI² pipeline (warm-up → align →
   codebook → fine-tune), its ablations, and every baseline with DI²'s action-loss step budget;
3. eval — every method with RGB-only input (Table II, ablation) and every depth-reading method with
   RGB-D input (Table I; Ours* = the DI² checkpoint with real depth through its codebook);
4. analyses — action error from predicted vs real depth (Fig. 4) on held-out demonstrations and along the
   policies' own RGB-only rollouts (closed loop), depth-token fidelity and codebook usage, the depth-noise
   robustness sweep;
5. report — ``report.md`` (tables + McNemar tests), ``claims.json``, ``RESULTS.md`` with the paper's
   numbers beside ours, ``timing.json`` (wall time per phase group, summed over resumed runs).

``seeds=N`` (``di2 reproduce --seeds N``) runs phases 2–5 at the fine-tuning seeds ``seed … seed+N-1``, each in
``seed<k>/`` over the one dataset, from the same pre-trained policy; then ``RESULTS.md`` / ``claims.json`` at the
top pool them (:mod:`di2_trl.study.seeds_report`). ``methods=[rgb, di2, ...]`` restricts the study to
some methods (DI² always among them); a claim whose methods were not run says "not measured".
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from di2_trl.io import atomic_write_json, read_json
from di2_trl.study.config import ReproduceConfig, check_study_dir, seed_config, study_methods, study_size
from di2_trl.study.phases import REPORT, Phase, do_phase, study_phases


class _Clock:
    """Wall time per phase group, accumulated across resumed runs in ``timing.json``."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.data: dict[str, Any] = read_json(path, "timing") if path.is_file() else {"phases": {}, "runs": 0}
        self.data["runs"] += 1

    def add(self, name: str, seconds: float) -> None:
        self.data["phases"][name] = self.data["phases"].get(name, 0.0) + seconds
        self.data["total_s"] = sum(self.data["phases"].values())
        atomic_write_json(self.path, self.data)


def group(phase: Phase) -> str:
    """The ``timing.json`` group of a phase (a seed's phases without their ``seed<k>/``): data, train, eval,
    analyses, probe_budget<K>x, report."""
    name = phase.name.split("/", 1)[1] if "seed" in phase.args else phase.name
    return name.split("/", 1)[0].replace("analysis", "analyses")


def _announce(cfg: ReproduceConfig, name: str, phases: list[Phase]) -> str:
    """The log line of a phase group as the run reaches it."""
    if name == "data":
        return f"[1/5] data: {cfg.demos} demos x {len(cfg.tasks)} tasks at {study_size(cfg)}px"
    if name == "train":
        from di2_trl.checkpoint import resolve_checkpoint

        variants, baselines = study_methods(cfg)
        return (f"[2/5] training {', '.join(variants)} and {len(baselines)} baselines from "
                f"{resolve_checkpoint(cfg.init_from)}")
    if name == "eval":
        runs = sum(group(p) == "eval" for p in phases)
        return f"[3/5] evaluating: {runs} runs x {len(cfg.tasks)} tasks x {cfg.trials} trials"
    if name == "analyses":
        return "[4/5] analyses: action error (open and closed loop), depth-token fidelity, depth-noise sweep"
    if name.startswith("probe_budget"):
        return f"[4b] budget probe: DI² and RGB-RF with {name.removeprefix('probe_budget')} the steps"
    return "[5/5] report"


def run(cfg: ReproduceConfig, *, progress: bool = True, log: Callable[[str], None] = lambda s: None,
        probe_budget: int = 0) -> Path:
    """Run (or continue) the whole study, its phases in order; returns the path of ``RESULTS.md``. With
    ``probe_budget`` K > 1, DI² and RGB-RF are trained and evaluated again with K times the budget
    (:func:`di2_trl.study.runs.budget_probe`; with several seeds, at the first) and the report shows both."""
    from di2_trl.train.loop import progress_bars

    out = check_study_dir(cfg)
    phases = study_phases(cfg, probe_budget)
    clocks = {None: _Clock(out / "timing.json")}  # seed → its clock (None: the top; the data's)
    for sub_seed in {p.args["seed"] for p in phases if "seed" in p.args}:
        clocks[sub_seed] = _Clock(check_study_dir(seed_config(cfg, sub_seed)) / "timing.json")
    last, path = None, out / "RESULTS.md"
    with progress_bars(progress):
        for phase in phases:
            seed = phase.args.get("seed")
            sub = cfg if seed is None else seed_config(cfg, seed)
            if (seed, group(phase)) != last:
                tag = f" (seed {seed})" if seed is not None else ""
                log(_announce(sub, group(phase), [p for p in phases if p.args.get("seed") == seed]) + tag)
                last = (seed, group(phase))
            t0 = time.perf_counter()
            got = do_phase(cfg, phase, progress)
            if phase.kind == REPORT:
                path = got or path
            else:
                clocks[seed].add(group(phase), time.perf_counter() - t0)
    return path
