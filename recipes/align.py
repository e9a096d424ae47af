"""Stage 2 — align: train the Depth Completion Module only.

Loss: (1/cams)·Σ MSE(DCM(P, sg(f_rgb)), sg(f_depth)); the depth tokens come from the warm-up's
frozen depth branch. Start from the warm-up run: ``init_from=runs/di2/warmup``.

    di2 train align datasets=[DIR] init_from=runs/di2/warmup out_dir=runs/di2/align
"""

from __future__ import annotations

from pathlib import Path

from di2_trl.objectives import AlignLoss
from di2_trl.recipes.common import (
    RunConfig,
    StageLoss,
    cli,
    decayed_parameters,
    run_name,
    save_final,
    set_trainable,
    stage_data,
    stage_logger,
    stage_model,
    stage_run_state,
    val_batches,
)
from di2_trl.train.distributed import init_distributed
from di2_trl.train.loop import (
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

STAGE = "align"


def main(cfg: RunConfig, resume: bool = False, overwrite: bool = False, *, trust_code: bool = False) -> Path:
    """Train stage 'align'; returns ``<out_dir>/model``. An ``out_dir`` holding a run needs ``resume`` (continue
    from its last step checkpoint) or ``overwrite``; ``trust_code``: import the components that the
    ``init_from`` checkpoint's config names by import path."""
    if cfg.stage != STAGE:
        raise ValueError(f"recipes/align.py runs stage 'align', got '{cfg.stage}'")
    dist = init_distributed()  # one process, or one rank of ``torchrun``
    with own_run_dir(cfg.out_dir, resume=resume, overwrite=overwrite, is_main=dist.is_main):
        # model and weights: the warm-up's di2 checkpoint, every module (the DCM as warm-up left it: fresh)
        model = stage_model(cfg, trust_code=trust_code)
        chains = model.chains
        # data: RGB-D windows (with use_cache: of the frozen ViT's RGB and depth features)
        data = stage_data(cfg, chains, dist)
        # trainable: the DCM only
        params = set_trainable(chains, STAGE)
        # loss: MSE between the DCM's predicted depth tokens and the frozen depth branch's, per camera
        loss = StageLoss(AlignLoss(list(chains.cfg.cameras), chains.train), chains, STAGE, cfg.train, dist)
        optimizer = make_optimizer(params, cfg.train, decay=decayed_parameters(chains))  # release: x-attn weights only
        scheduler = make_scheduler(optimizer, cfg.train)
        run = stage_run_state(cfg, model, data, loss, optimizer, scheduler, dist, resume)  # what checkpoints hold

        # --- the loop: sample, loss, backward, clip, step, log, validate, checkpoint -------------------------
        name, steps = run_name(cfg), cfg.train.steps
        with deterministic_algorithms(cfg.train.deterministic):  # same data, seed, threads -> same weights
            start = step = start_state(run, cfg.train.seed, resume)  # the resumed step, or 0 (seeded)
            logger, meter, losses = stage_logger(cfg, dist), StepMeter(name, steps, start, dist), []
            loss.train()
            for step in range(start + 1, steps + 1):
                batch = meter.sample(data.train.sample)
                out = loss(batch)
                total = finite_loss(out, name, step - 1)  # a non-finite loss stops the run
                optimizer.zero_grad(set_to_none=True)
                total.backward()  # several processes: DDP averages the gradients of all ranks here
                clip_gradients(params, cfg.train.optim.grad_clip)
                optimizer.step()
                scheduler.step()
                meter.step(float(total.detach()))
                losses.append(float(total.detach()))
                metrics = {"loss": losses[-1], **scalars(out), "lr": scheduler.get_last_lr()[0]}
                val = (validate(loss, val_batches(data, cfg.train.val_batches), dist)
                       if due(step, cfg.train.val_every, steps) else {})
                if step % cfg.train.log_every == 0 or val:
                    log_scalars(logger, {**metrics, **val, "data_wait_frac": meter.data_wait_frac}, step)
                if due(step, cfg.train.ckpt_every, steps):
                    save_step_checkpoint(run, step, history_len=len(losses))
            meter.close()
            summary = {"steps": step, "final_loss": losses[-1] if losses else None,
                       "data_wait_frac": meter.data_wait_frac,
                       **validate(loss, val_batches(data, cfg.train.val_batches), dist)}
        # --- save: summary.json and <out_dir>/model, the checkpoint the next stage starts from ---------------
        write_summary(cfg.out_dir, summary, dist)
        return save_final(cfg, model, data, summary, step, dist)


if __name__ == "__main__":
    print(cli(STAGE))
