"""A generic loop over the helpers of :mod:`di2_trl.train.loop`, for any loss module and sampler (the
stage recipes in ``recipes/`` write their own loop with the same helpers)."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from di2_trl.train.config import TrainConfig
from di2_trl.train.distributed import DistInfo, data_parallel
from di2_trl.train.logging import make_logger
from di2_trl.train.loop import (  # noqa: F401 - re-exported
    CKPT_DIR,
    LATEST,
    RunState,
    StepMeter,
    clip_gradients,
    deterministic_algorithms,
    due,
    finite_loss,
    latest_checkpoint,
    log_scalars,
    make_optimizer,
    make_scheduler,
    resume_state,
    save_step_checkpoint,
    scalars,
    start_state,
    total_loss,
    validate,
    write_summary,
)

SaveModel = Callable[[Path], None]
LoadModel = Callable[[Path], None]
LossState = Callable[[], dict[str, torch.Tensor]]
LoadLossState = Callable[[Path, "dict[str, torch.Tensor] | None"], None]


class Trainer:
    """Minimises ``sum(loss_*)`` of ``loss_module(batch)`` over ``cfg.steps`` steps.

    ``sample()`` returns one training batch; ``val_batches()`` yields the held-out batches.
    ``save_model(dir)`` / ``load_model(dir)`` persist the model part of a checkpoint (weights +
    config); the trainer adds optimizer, scheduler and RNG state beside it, and — with ``loss_state()``
    (tensors of the loss's own parameters, e.g. CRD's projections, which are not the model's) — those as
    the ``loss/*`` tensors of its verified resume state, given back to ``load_loss_state(dir, tensors)``
    (``None`` when the state has none: a checkpoint written before).

    Under ``torchrun`` (``dist_info`` with several ranks) the training forward runs ``loss_module`` inside
    ``DistributedDataParallel`` (:func:`di2_trl.train.distributed.data_parallel`): freeze what is not
    trained before building the trainer.
    """

    def __init__(
        self,
        loss_module: torch.nn.Module,
        params: list[torch.nn.Parameter],
        sample: Callable[[], TensorDictBase],
        cfg: TrainConfig,
        out_dir: str | Path,
        *,
        save_model: SaveModel,
        load_model: LoadModel,
        val_batches: Callable[[], Iterable[TensorDictBase]] | None = None,
        dist_info: DistInfo | None = None,
        name: str = "train",
        on_step: Callable[[int, dict[str, float]], None] | None = None,
        sampler_state: Callable[[], dict[str, Any]] | None = None,
        load_sampler_state: Callable[[dict[str, Any]], None] | None = None,
        loss_state: LossState | None = None,
        load_loss_state: LoadLossState | None = None,
        decay: list[torch.nn.Parameter] | None = None,
    ) -> None:
        self.loss_module = loss_module
        self.params = params
        self.sample = sample
        self.cfg = cfg
        self.out_dir = Path(out_dir)
        self.save_model = save_model
        self.load_model = load_model
        self.val_batches = val_batches
        self.dist = dist_info or DistInfo()
        self.name = name
        self.on_step = on_step
        # the data sampler's own RNG/cursor (JSON-able, one per rank): saved so a resume draws the same batches
        self.sampler_state = sampler_state
        self.load_sampler_state = load_sampler_state
        self.loss_state = loss_state
        self.load_loss_state = load_loss_state
        self.parallel = data_parallel(loss_module, self.dist)  # the module itself on one process
        # decay: the parameters AdamW decays under optim.decay="release" (None: all of them)
        self.optimizer = make_optimizer(params, cfg, decay)
        self.scheduler = make_scheduler(self.optimizer, cfg)
        self.step = 0
        self.history: list[dict[str, float]] = []

    # --- checkpoints ---------------------------------------------------------------------------
    @property
    def run_state(self) -> RunState:
        return RunState(self.out_dir, self.optimizer, self.scheduler, self.save_model, self.load_model, self.dist,
                        self.cfg.keep_checkpoints, self.sampler_state, self.load_sampler_state, self.loss_state,
                        self.load_loss_state)

    @property
    def ckpt_root(self) -> Path:
        return self.out_dir / CKPT_DIR

    def latest_checkpoint(self) -> Path | None:
        return latest_checkpoint(self.out_dir)

    def save_checkpoint(self) -> Path:
        return save_step_checkpoint(self.run_state, self.step, history_len=len(self.history))

    def resume(self) -> bool:
        step = resume_state(self.run_state)
        if step is None:
            return False
        self.step = step
        return True

    # --- loop ------------------------------------------------------------------------------------
    def validate(self) -> dict[str, float]:
        if self.val_batches is None:
            return {}
        return validate(self.loss_module, self.val_batches(), self.dist)

    def fit(self, resume: bool = False) -> dict[str, Any]:
        with deterministic_algorithms(self.cfg.deterministic):
            return self._fit(resume)

    def _fit(self, resume: bool) -> dict[str, Any]:
        cfg = self.cfg
        if cfg.num_threads:
            torch.set_num_threads(cfg.num_threads)
        self.step = start_state(self.run_state, cfg.seed, resume)
        logger = make_logger(cfg.logger, self.out_dir / "logs", self.name) if self.dist.is_main else None
        self.loss_module.train()
        meter = StepMeter(self.name, cfg.steps, self.step, self.dist)
        while self.step < cfg.steps:
            batch = meter.sample(self.sample)
            out = self.parallel(batch)
            loss = finite_loss(out, self.name, self.step)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()  # several ranks: DDP averages the gradients here
            clip_gradients(self.params, cfg.optim.grad_clip)
            self.optimizer.step()
            self.scheduler.step()
            self.step += 1
            meter.step(float(loss.detach()))
            metrics = {"loss": float(loss.detach()), **scalars(out), "lr": self.scheduler.get_last_lr()[0]}
            self.history.append(dict(metrics))
            val = self.validate() if due(self.step, cfg.val_every, cfg.steps) else {}
            metrics.update(val)
            if self.step % cfg.log_every == 0 or val:
                log_scalars(logger, {**metrics, "data_wait_frac": meter.data_wait_frac}, self.step)
            if self.on_step is not None:
                self.on_step(self.step, metrics)
            if due(self.step, cfg.ckpt_every, cfg.steps):
                self.save_checkpoint()
        meter.close()
        summary = {"steps": self.step, "final_loss": self.history[-1]["loss"] if self.history else None,
                   "data_wait_frac": meter.data_wait_frac, **self.validate()}
        write_summary(self.out_dir, summary, self.dist)
        return summary
