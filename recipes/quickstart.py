"""The quickstart: the whole method on a fresh machine in minutes (``di2 quickstart --out DIR``).

Collects a small RGB-D dataset on a few target-suite tasks, runs warm-up → align → codebook →
fine-tune from the shipped pre-trained RGB policy, fine-tunes the RGB baseline on the same data with
the same action-loss budget, evaluates both with RGB-only input and writes a small table
(``quickstart.md``, ``quickstart.json``). Every step is resumable: rerun the same command after an
interruption.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

# a drawer and a pick-and-place: the second is harder than a drawer (the backbone issue's target), and the
# session-6 policy fine-tuned on it reached 12/20 (RGB-RF) in the small study
DEFAULT_TASKS = ("goal/open_drawer", "goal/red_cube_in_bowl")
METHODS = {"RGB-RF (rgb fine-tune)": ("rgb", "rgb"), "DI² (ours)": ("finetune", "di2")}  # name: (ckpt, eval dir)


def pipeline_config(data: str | Path, init: str | Path, out: str | Path, *, steps: int = 300,
                    batch_size: int = 16) -> Any:
    """The quickstart's training: DI²'s pipeline and the RGB baseline, each stage as its YAML
    (``recipes/configs/<stage>.yaml``) says but for the budgets, batch and warm-up stated here (and the
    warm-up's and fine-tuning's learning rate, the small study's)."""
    from di2_trl.recipes import pipeline

    _, window = pipeline.init_policy_shape(init)
    train = {"batch_size": batch_size, "ckpt_every": max(1, steps // 2), "val_every": max(1, steps // 2),
             "val_batches": 2}
    return pipeline.PipelineConfig.from_dict({
        "variant": "di2",
        "datasets": [str(data)],
        "init_from": str(init),
        "out_dir": str(Path(out) / "train"),
        "window": pipeline.release_windows(window),
        "warmup": {**train, "steps": steps, "optim": {"lr": 3e-4, "warmup_steps": 10}},
        "align": {**train, "steps": steps, "optim": {"warmup_steps": 10}},
        "codebook": {**train, "steps": max(1, steps // 2)},
        "finetune": {**train, "steps": steps, "optim": {"lr": 3e-4, "warmup_steps": 10}},
        "baselines": ["rgb"],
    }, source="quickstart")


def run(out: str | Path, *, tasks: Sequence[str] = (), demos: int = 10, size: int | None = None, steps: int = 300,
        batch_size: int = 16, trials: int = 10, max_steps: int | None = None, workers: int = 2,
        init_from: str = "shipped", progress: bool = True,
        log: Callable[[str], None] = lambda s: None) -> dict[str, Any]:
    """Run (or continue) the quickstart in ``out``; returns what ``quickstart.json`` holds plus the
    Markdown table as ``"text"``. ``log`` receives one line per phase."""
    from di2_trl.checkpoint import read_header
    from di2_trl.data.collect import CollectConfig, collect
    from di2_trl.evaluation.report import success_table
    from di2_trl.evaluation.runner import EvalConfig, evaluate
    from di2_trl.evaluation.stats import paired
    from di2_trl.io import atomic_write_json, atomic_write_text
    from di2_trl.recipes import pipeline
    from di2_trl.recipes.common import resolve_checkpoint
    from di2_trl.study.headline import read_headline, what_trials_show

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    init = resolve_checkpoint(init_from)
    init_size, _ = pipeline.init_policy_shape(init)
    size = size or init_size
    tasks = list(tasks) or list(DEFAULT_TASKS)

    log(f"[1/4] collecting {demos} demos x {len(tasks)} tasks at {size}px -> {out / 'data'}")
    suite = tasks[0].split("/", 1)[0]
    ccfg = CollectConfig(suite=suite, tasks=tasks, demos=demos, size=size)
    data = collect(ccfg, out / "data", workers=workers, progress=progress)

    log(f"[2/4] DI² (warmup -> align -> codebook -> finetune) and the RGB baseline from {init}")
    pcfg = pipeline_config(data, init, out, steps=steps, batch_size=batch_size)
    ckpts = pipeline.main(pcfg, resume=True)

    log(f"[3/4] evaluating with RGB-only input: {trials} trials x {len(tasks)} tasks")
    ecfg = EvalConfig(modality="rgb", trials=trials, workers=workers, max_steps=max_steps, progress=progress)
    results = {name: evaluate(ckpts[ck], tasks, out / "eval" / tag, ecfg.replace(label=name))
               for name, (ck, tag) in METHODS.items()}

    log("[4/4] results")
    elapsed = time.perf_counter() - t0
    rgb, di2 = (results[name] for name in METHODS)  # METHODS' order: the baseline, then DI²
    caveat = what_trials_show(paired(di2.trials(), rgb.trials()), "DI²", "RGB-RF", read_headline(),
                              policy_sha256=read_header(init).get("weights_sha256"))
    text = (f"# di2 quickstart\n\nRGB-only evaluation, {trials} initial states per task; "
            f"{demos} demos per task; {steps} warm-up/fine-tune steps (the study's stage ratios and learning rates "
            f"at a smaller budget). Wall time {elapsed / 60:.1f} min.\n\n"
            + success_table(results, tasks) + "\n\n" + caveat + "\n")
    atomic_write_text(out / "quickstart.md", text)
    summary = {"tasks": tasks, "trials": trials, "elapsed_s": elapsed,
               "checkpoints": {k: str(v) for k, v in ckpts.items()},
               "results": {k: r.overall().to_dict() for k, r in results.items()}}
    atomic_write_json(out / "quickstart.json", summary)
    return {**summary, "text": text}
