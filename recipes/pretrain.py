"""Stage 0 — pre-train the RGB policy (the "pre-trained RGB-based policy" that DI² improves).

Trains the RGB perceiver, the gated cross-attention fusion and the LSTM head (and the ViT with
``model.vit.freeze=false use_cache=false``) with the action loss on RGB (+ proprio, instruction),
multi-task over the ``base`` suite. Windows come from a TorchRL replay buffer over the dataset on
disk; with the ViT frozen they read the frozen-feature cache, built on first use.

    di2 collect --suite base --demos 3 --size 64 --out runs/data/base_64
    di2 train pretrain datasets=[runs/data/base_64] out_dir=runs/pretrain
"""

from __future__ import annotations

from pathlib import Path

from di2_trl.objectives import ActionLoss
from di2_trl.recipes.common import (
    RunConfig,
    StageLoss,
    action_loss_kw,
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

STAGE = "pretrain"


def main(cfg: RunConfig, resume: bool = False, overwrite: bool = False, *, trust_code: bool = False) -> Path:
    """Train stage 'pretrain'; returns ``<out_dir>/model``. An ``out_dir`` holding a run needs ``resume`` (continue
    from its last step checkpoint) or ``overwrite``; ``trust_code``: import the components that the
    ``init_from`` checkpoint's config names by import path."""
    if cfg.stage != STAGE or cfg.variant != "rgb":
        raise ValueError(f"recipes/pretrain.py trains stage 'pretrain' of variant 'rgb', got {cfg.stage}/{cfg.variant}")
    dist = init_distributed()  # one process, or one rank of ``torchrun``
    with own_run_dir(cfg.out_dir, resume=resume, overwrite=overwrite, is_main=dist.is_main):
        # model and weights: a fresh RGB policy from cfg.model (init_from="") or the checkpoint init_from names
        model = stage_model(cfg, trust_code=trust_code)
        chains = model.chains
        # data: windows of the run's datasets (with use_cache: of the frozen ViT's RGB features)
        data = stage_data(cfg, chains, dist)
        # trainable: RGB perceiver, text side, fusion, head (+ the ViT when model.vit.freeze=false)
        params = set_trainable(chains, STAGE)
        # loss: Huber on the pose + 0.01·BCE on the gripper (release); it owns and runs the training chain
        loss = StageLoss(ActionLoss(chains.train, **action_loss_kw(cfg)), chains, STAGE, cfg.train, dist)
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
