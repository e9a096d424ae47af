"""The paper's baselines, fine-tuned from the same pre-trained RGB policy on the same data and
step budget as DI²: ``variant`` = rgb (RGB-RF), rgbd (RGB-D-RF), data_aug (modality dropout),
mm_prompt (missing-modality prompts), cmkd and crd (distillation from a warm-up run's frozen depth
branch: set ``teacher_from``).

    di2 train baseline variant=rgb datasets=[DIR] out_dir=runs/baselines/rgb
    di2 train cmkd teacher_from=runs/di2/warmup datasets=[DIR] out_dir=runs/baselines/cmkd
"""

from __future__ import annotations

from pathlib import Path

from di2_trl.objectives import ActionLoss, CMKDLoss, CRDLoss
from di2_trl.recipes.common import (
    BASELINE_VARIANTS,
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

STAGE = "baseline"


def main(cfg: RunConfig, resume: bool = False, overwrite: bool = False, *, trust_code: bool = False) -> Path:
    """Train stage 'baseline'; returns ``<out_dir>/model``. An ``out_dir`` holding a run needs ``resume`` (continue
    from its last step checkpoint) or ``overwrite``; ``trust_code``: import the components that the
    ``init_from`` checkpoint's config names by import path."""
    if cfg.stage != STAGE or cfg.variant not in BASELINE_VARIANTS:
        raise ValueError(f"recipes/baseline.py trains one of {list(BASELINE_VARIANTS)} at stage 'baseline', "
                         f"got {cfg.variant}/{cfg.stage}")
    dist = init_distributed()  # one process, or one rank of ``torchrun``
    with own_run_dir(cfg.out_dir, resume=resume, overwrite=overwrite, is_main=dist.is_main):
        # model and weights: the variant's chains from the pre-trained RGB policy (init_from); cmkd / crd take
        # their frozen depth teacher (proj_depth) from a warm-up run (teacher_from)
        model = stage_model(cfg, trust_code=trust_code)
        chains = model.chains
        # data: windows with depth when the variant has a depth branch (with use_cache: frozen-ViT features)
        data = stage_data(cfg, chains, dist)
        # trainable: RGB perceiver, text side, fusion, head (+ the depth perceiver unless it is a teacher)
        params = set_trainable(chains, STAGE)
        # loss: the action loss; + MSE to the teacher's tokens summed over cameras (cmkd) or CRD against them
        # (crd: its embedding heads are the loss's own parameters, trained too; they and its memory bank of the
        # training frames are kept in the step checkpoints)
        kw, cams, lc = action_loss_kw(cfg), list(chains.cfg.cameras), cfg.loss
        if cfg.variant == "cmkd":
            core = CMKDLoss(cams, chains.train, weight=lc.kd_weight, camera_reduction=lc.kd_camera_reduction, **kw)
        elif cfg.variant == "crd":
            core = CRDLoss(chains.cfg.width, cams, chains.train, episodes=data.train_episode_lengths(),
                           dim=lc.crd_dim, temperature=lc.crd_temperature, negatives=lc.crd_negatives,
                           momentum=lc.crd_momentum, objective=lc.crd_objective, weight=lc.crd_weight, **kw)
        else:
            core = ActionLoss(chains.train, **kw)
        loss = StageLoss(core, chains, STAGE, cfg.train, dist)
        params += loss.own_parameters()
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
