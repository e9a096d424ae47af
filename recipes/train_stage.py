"""The one training loop of every stage (pretrain, warmup, align, codebook, finetune, baseline), in the style of
TorchRL's sota-implementations: the loop in view, the stage's trainable set, depth source and loss chosen from the
stage table (:data:`di2_trl.stages.STAGES`), its hyperparameters from ``recipes/configs/<stage>.yaml``.

    di2 train STAGE datasets=[DIR] [init_from=CKPT] out_dir=runs/...
    python -m di2_trl.recipes.STAGE datasets=[DIR] ...          # the same, one file per stage
    torchrun --nproc-per-node 2 -m di2_trl.recipes.STAGE ...    # data-parallel
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from tensordict import TensorDictBase
from torch import nn

from di2_trl.objectives import make_loss
from di2_trl.recipes.common import (
    DistInfo,
    RunConfig,
    RunData,
    StageLoss,
    StageModel,
    check_front_views,
    check_weight_decay,
    decayed_parameters,
    load_run_config,
    run_name,
    save_final,
    set_trainable,
    stage_average,
    stage_data,
    stage_logger,
    stage_model,
    stage_run_state,
    val_batches,
)
from di2_trl.resources import local_peers, set_torch_threads
from di2_trl.stages import get_stage
from di2_trl.train import TrainConfig
from di2_trl.train.average import shipped_weights
from di2_trl.train.distributed import init_distributed
from di2_trl.train.loop import (
    RunState,
    StepMeter,
    clip_gradients,
    deterministic_algorithms,
    due,
    finite_loss,
    log_scalars,
    make_optimizer,
    make_scheduler,
    save_step_checkpoint,
    scalars,
    start_state,
    validate,
    write_summary,
)
from di2_trl.train.rundir import own_run_dir


@dataclasses.dataclass
class StageParts:
    """What a stage trains: the model with its weights, the data, the trainable parameters and the loss."""

    model: StageModel
    data: RunData
    params: list[nn.Parameter]
    loss: StageLoss


def stage_parts(cfg: RunConfig, dist: DistInfo, *, trust_code: bool = False) -> StageParts:
    """Model, data, trainable set and loss of ``cfg.stage``, each as the stage table says."""
    stage = get_stage(cfg.stage)  # the run config has checked that it trains this variant
    # model and weights: the variant's chains (frozen ViT included), from init_from (pre-training: fresh or
    # init_from); the modules the checkpoint lacks (a new depth perceiver, DCM, codebook) start fresh
    model = stage_model(cfg, trust_code=trust_code)
    check_front_views(cfg, model.init_from)  # one camera framing for the data and the init weights
    chains = model.chains
    # data: windows of the run's datasets, with depth where the stage reads it (use_cache: frozen-ViT features)
    data = stage_data(cfg, chains, dist)
    # trainable: the stage table's modules for this variant, less the LM parts frozen inside the fusion
    params = set_trainable(chains, stage.name)
    # loss: the table's (action: Huber pose + 0.01·BCE gripper, + CMKD/CRD's term; align; codebook VQ); it owns and
    # runs the training chain; CRD's embedding heads are its own parameters, trained too
    core = make_loss(cfg.variant, stage.name, chains, cfg.loss, episodes=data.train_episode_lengths())
    loss = StageLoss(core, chains, stage.name, cfg.train, dist)
    check_weight_decay(cfg, params, chains)
    return StageParts(model, data, params + loss.own_parameters(), loss)


def main(cfg: RunConfig, resume: bool = False, overwrite: bool = False, *, trust_code: bool = False) -> Path:
    """Train stage ``cfg.stage`` of ``cfg.variant``; returns ``<out_dir>/model``. An ``out_dir`` holding a run
    needs ``resume`` (continue from its last step checkpoint) or ``overwrite``; ``trust_code``: import the
    components that the ``init_from`` checkpoint's config names by import path."""
    dist = init_distributed()  # one process, or one rank of ``torchrun``
    with own_run_dir(cfg.out_dir, resume=resume, overwrite=overwrite, is_main=dist.is_main):
        # model, data, trainable set, loss: chosen from the stage table (above)
        parts = stage_parts(cfg, dist, trust_code=trust_code)
        model, data, params, loss = parts.model, parts.data, parts.params, parts.loss
        optimizer = make_optimizer(params, cfg.train, decay=decayed_parameters(model.chains))  # release: x-attn weights
        scheduler = make_scheduler(optimizer, cfg.train)
        # train.ema_decay: the average of the trained modules' weights, which the checkpoints ship
        average = stage_average(model.chains, cfg.stage, cfg.train.ema_decay)
        run = stage_run_state(cfg, model, data, loss, optimizer, scheduler, dist, resume,  # what checkpoints hold
                              average=average)

        # the loop (below), then <out_dir>/summary.json and <out_dir>/model, the checkpoint the next stage starts from
        summary, _ = train_loop(run, loss, params, data.train.sample, lambda: val_batches(data, cfg.train.val_batches),
                                cfg.train, run_name(cfg), dist, stage_logger(cfg, dist), resume=resume)
        with shipped_weights(average):
            return save_final(cfg, model, data, summary, summary["steps"], dist)


def train_loop(run: RunState, loss: nn.Module, params: list[nn.Parameter], sample: Callable[[], TensorDictBase],
               val: Callable[[], Iterable[TensorDictBase]], cfg: TrainConfig, name: str, dist: DistInfo,
               logger: Any = None, *, resume: bool = False,
               on_step: Callable[[int, dict[str, float]], None] | None = None,
               evaluate: Callable[[], dict[str, float]] | None = None) -> tuple[dict[str, Any], list[dict]]:
    """The loop: sample, loss, backward, clip, step, log, validate, checkpoint — for ``cfg.steps`` steps from
    the resumed step (or 0). ``loss(batch)`` returns the ``loss_*`` terms (several ranks: its training forward
    runs under DDP, as :class:`~di2_trl.recipes.common.StageLoss` does); ``run`` holds the optimiser, scheduler
    and what the step checkpoints save, and the weight average (``run.average``), updated after every optimiser
    step: validation then measures the averaged weights, the ones the checkpoints ship. ``evaluate()``: the held-out
    metrics, when not the mean of ``loss`` over ``val()`` (the encoder draws its masks from a fixed seed). Returns
    the summary (``summary.json``) and each step's metrics."""
    optimizer, scheduler, steps, average = run.optimizer, run.scheduler, cfg.steps, run.average
    evaluate = evaluate or (lambda: validate(loss, val(), dist))
    # 0: one per free core, the other ranks on this machine counted busy (di2_trl.resources.torch_threads)
    set_torch_threads(cfg.num_threads, busy_processes=local_peers())
    with deterministic_algorithms(cfg.deterministic):  # same data, seed, threads -> same weights
        start = step = start_state(run, cfg.seed, resume)  # the resumed step, or 0 (seeded)
        meter, history = StepMeter(name, steps, start, dist), []
        loss.train()
        for step in range(start + 1, steps + 1):
            batch = meter.sample(sample)
            out = loss(batch)
            total = finite_loss(out, name, step - 1)  # a non-finite loss stops the run
            optimizer.zero_grad(set_to_none=True)
            total.backward()  # several processes: DDP averages the gradients of all ranks here
            clip_gradients(params, cfg.optim.grad_clip)
            optimizer.step()
            scheduler.step()
            if average is not None:
                average.update()
            meter.step(float(total.detach()))
            metrics = {"loss": float(total.detach()), **scalars(out), "lr": scheduler.get_last_lr()[0]}
            history.append(dict(metrics))
            held_out = {}
            if due(step, cfg.val_every, steps):
                with shipped_weights(average):
                    held_out = evaluate()
            metrics.update(held_out)
            if step % cfg.log_every == 0 or held_out:
                log_scalars(logger, {**metrics, "data_wait_frac": meter.data_wait_frac}, step)
            if on_step is not None:
                on_step(step, metrics)
            if due(step, cfg.ckpt_every, steps):
                save_step_checkpoint(run, step, history_len=len(history))
        meter.close()
        with shipped_weights(average):
            held_out = evaluate()
        summary = {"steps": step, "final_loss": history[-1]["loss"] if history else None,
                   "data_wait_frac": meter.data_wait_frac, **held_out}
    write_summary(run.out_dir, summary, dist)
    return summary, history


def stage_main(name: str) -> Callable[..., Path]:
    """``main`` of ``recipes/<name>.py``: :func:`main` for runs of stage ``name`` only."""
    get_stage(name)

    def run(cfg: RunConfig, resume: bool = False, overwrite: bool = False, *, trust_code: bool = False) -> Path:
        if cfg.stage != name:
            raise ValueError(f"recipes/{name}.py runs stage '{name}', got '{cfg.stage}'")
        return main(cfg, resume, overwrite, trust_code=trust_code)

    run.__doc__ = f"Train stage '{name}' (:func:`di2_trl.recipes.train_stage.main`); returns ``<out_dir>/model``."
    return run


def run_stage(cfg: RunConfig, resume: bool = False, overwrite: bool = False, *, trust_code: bool = False) -> Path:
    """Run stage ``cfg.stage`` (:func:`main`); returns ``<out_dir>/model``."""
    return main(cfg, resume=resume, overwrite=overwrite, trust_code=trust_code)


def cli(stage: str, argv: list[str] | None = None) -> Path:
    """The ``python recipes/<stage>.py [--config FILE] [--resume] [key=value ...]`` entry point."""
    import argparse

    p = argparse.ArgumentParser(prog=f"recipes/{stage}.py", description=f"train the '{stage}' stage")
    p.add_argument("--config", default=None, help=f"YAML run config (default: recipes/configs/{stage}.yaml)")
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint in out_dir")
    p.add_argument("--overwrite", action="store_true", help="replace the run in out_dir")
    p.add_argument("--trust-code", action="store_true",
                   help="import the components that the init_from checkpoint's config names by import path")
    p.add_argument("overrides", nargs="*", help="key=value overrides, e.g. train.steps=100")
    args = p.parse_args(argv)
    cfg = load_run_config(args.config, args.overrides, stage=stage)
    return run_stage(cfg, resume=args.resume, overwrite=args.overwrite, trust_code=args.trust_code)
