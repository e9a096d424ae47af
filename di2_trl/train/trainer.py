"""The training loop every recipe shares: sampling, loss, optimisation, validation, logging,
atomic checkpoints and exact resumption."""

from __future__ import annotations

import contextlib
import math
import shutil
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from di2_trl.io import atomic_dir, atomic_write_json, read_json
from di2_trl.train.config import TrainConfig
from di2_trl.train.distributed import (
    DistInfo,
    all_reduce_mean,
    average_gradients,
    barrier,
    broadcast_parameters,
    gather_objects,
)
from di2_trl.train.logging import make_logger, truncate_csv_logs
from di2_trl.train.state import load_train_state, rng_state, save_train_state

CKPT_DIR = "checkpoints"
LATEST = "latest.json"

SaveModel = Callable[[Path], None]
LoadModel = Callable[[Path], None]
LossState = Callable[[], dict[str, torch.Tensor]]
LoadLossState = Callable[[Path, "dict[str, torch.Tensor] | None"], None]


def total_loss(out: TensorDictBase) -> torch.Tensor:
    keys = [k for k in out.keys() if isinstance(k, str) and k.startswith("loss_")]
    if not keys:
        raise KeyError(f"the loss module returned no 'loss_*' entry (keys: {sorted(map(str, out.keys()))})")
    return sum(out[k] for k in keys)


def scalars(out: TensorDictBase) -> dict[str, float]:
    return {
        k: float(v.detach().float().mean())
        for k, v in out.items()
        if isinstance(k, str) and isinstance(v, torch.Tensor) and v.numel() >= 1 and v.is_floating_point()
    }


def make_scheduler(opt: torch.optim.Optimizer, cfg: TrainConfig) -> torch.optim.lr_scheduler.LambdaLR:
    warm, total, kind = cfg.optim.warmup_steps, cfg.steps, cfg.optim.schedule

    def factor(step: int) -> float:
        if warm and step < warm:
            return (step + 1) / warm
        if kind == "cosine":
            progress = (step - warm) / max(1, total - warm)
            return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))
        return 1.0

    return torch.optim.lr_scheduler.LambdaLR(opt, factor)


def make_optimizer(params: list[torch.nn.Parameter], cfg: TrainConfig) -> torch.optim.Optimizer:
    if not params:
        raise ValueError("no trainable parameters: check the stage's trainable set")
    o = cfg.optim
    if o.name == "adamw":
        return torch.optim.AdamW(params, lr=o.lr, weight_decay=o.weight_decay, betas=o.betas)
    return torch.optim.Adam(params, lr=o.lr, weight_decay=0.0, betas=o.betas)


@contextlib.contextmanager
def deterministic_algorithms(on: bool) -> Iterator[None]:
    """``torch.use_deterministic_algorithms`` for the duration, then the caller's setting again.

    With more than one intra-op thread, CPU ``index_put_(accumulate=True)`` (the backward of
    advanced indexing) adds floats atomically in thread order, so two runs of the same training
    differed after the first step; the deterministic kernel is serial. ``warn_only``: an op with
    no deterministic kernel (or cuBLAS without ``CUBLAS_WORKSPACE_CONFIG``) warns, never fails."""
    prev = torch.are_deterministic_algorithms_enabled()
    prev_warn = torch.is_deterministic_algorithms_warn_only_enabled()
    if on:
        torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(prev, warn_only=prev_warn)


class Trainer:
    """Minimises ``sum(loss_*)`` of ``loss_module(batch)`` over ``cfg.steps`` steps.

    ``sample()`` returns one training batch; ``val_batches()`` yields the held-out batches.
    ``save_model(dir)`` / ``load_model(dir)`` persist the model part of a checkpoint (weights +
    config); the trainer adds optimizer, scheduler and RNG state beside it, and — with ``loss_state()``
    (tensors of the loss's own parameters, e.g. CRD's projections, which are not the model's) — those as
    the ``loss/*`` tensors of its verified resume state, given back to ``load_loss_state(dir, tensors)``
    (``None`` when the state has none: a checkpoint written before).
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
        self.optimizer = make_optimizer(params, cfg)
        self.scheduler = make_scheduler(self.optimizer, cfg)
        self.step = 0
        self.history: list[dict[str, float]] = []

    # --- checkpoints ---------------------------------------------------------------------------
    @property
    def ckpt_root(self) -> Path:
        return self.out_dir / CKPT_DIR

    def latest_checkpoint(self) -> Path | None:
        pointer = self.ckpt_root / LATEST
        if not pointer.is_file():
            return None
        path = self.ckpt_root / read_json(pointer, "checkpoint pointer")["path"]
        if not path.is_dir():
            raise FileNotFoundError(f"{pointer} points to a missing checkpoint: {path}")
        return path

    def save_checkpoint(self) -> Path:
        rngs = gather_objects(rng_state(), self.dist)
        samplers = gather_objects(self.sampler_state(), self.dist) if self.sampler_state is not None else None
        final = self.ckpt_root / f"step_{self.step:07d}"
        if self.dist.is_main:
            if final.exists():  # re-saving the same step after a resume
                shutil.rmtree(final)
            with atomic_dir(final) as tmp:
                self.save_model(tmp)
                save_train_state(
                    tmp,
                    step=self.step,
                    optimizer=self.optimizer,
                    scheduler=self.scheduler,
                    rng_per_rank=rngs,  # type: ignore[arg-type]
                    module_state=self.loss_state() if self.loss_state is not None else None,
                    extra={"world_size": self.dist.world_size, "history_len": len(self.history),
                           **({"sampler": samplers} if samplers is not None else {})},
                )
            atomic_write_json(self.ckpt_root / LATEST, {"path": final.name, "step": self.step})
            kept = sorted(self.ckpt_root.glob("step_*"))
            for old in kept[: -self.cfg.keep_checkpoints]:
                shutil.rmtree(old, ignore_errors=True)
        barrier(self.dist)
        return final

    def resume(self) -> bool:
        path = self.latest_checkpoint()
        if path is None:
            return False
        self.load_model(path)
        meta = load_train_state(path, optimizer=self.optimizer, scheduler=self.scheduler, rank=self.dist.rank)
        saved_world = meta.get("extra", {}).get("world_size", 1)
        if saved_world != self.dist.world_size:
            raise ValueError(f"{path}: saved with {saved_world} processes, resumed with {self.dist.world_size}")
        self.step = int(meta["step"])
        if self.load_loss_state is not None:
            self.load_loss_state(path, meta.get("module_state") or None)
        if self.load_sampler_state is not None:
            saved = meta.get("extra", {}).get("sampler")
            if saved is None:
                raise ValueError(f"{path}: no sampler state in the checkpoint; cannot resume the data stream exactly")
            self.load_sampler_state(saved[self.dist.rank])
        if self.dist.is_main:
            truncate_csv_logs(self.out_dir / "logs", self.step)
        return True

    # --- loop ------------------------------------------------------------------------------------
    def validate(self) -> dict[str, float]:
        if self.val_batches is None:
            return {}
        self.loss_module.eval()
        sums: dict[str, float] = {}
        n = 0
        with torch.no_grad():
            for batch in self.val_batches():
                out = self.loss_module(batch)
                for k, v in scalars(out).items():
                    sums[k] = sums.get(k, 0.0) + v
                sums["loss"] = sums.get("loss", 0.0) + float(total_loss(out))
                n += 1
        self.loss_module.train()
        return {f"val/{k}": all_reduce_mean(v / max(1, n), self.dist) for k, v in sums.items()}

    def fit(self, resume: bool = False) -> dict[str, Any]:
        with deterministic_algorithms(self.cfg.deterministic):
            return self._fit(resume)

    def _fit(self, resume: bool) -> dict[str, Any]:
        if self.cfg.num_threads:
            torch.set_num_threads(self.cfg.num_threads)
        resumed = self.resume() if resume else False
        if not resumed:
            if self.dist.is_main:  # a fresh start (or a resume before any checkpoint): no old rows
                truncate_csv_logs(self.out_dir / "logs", -1)
            torch.manual_seed(self.cfg.seed)
            broadcast_parameters(self.params, self.dist)
            torch.manual_seed(self.cfg.seed + 1000 * self.dist.rank)
        logger = make_logger(self.cfg.logger, self.out_dir / "logs", self.name) if self.dist.is_main else None
        self.loss_module.train()
        bar = tqdm(
            total=self.cfg.steps,
            initial=self.step,
            desc=self.name,
            disable=not self.dist.is_main,
            dynamic_ncols=True,
            leave=False,
        )
        wait = busy = 0.0
        last_val: dict[str, float] = {}
        while self.step < self.cfg.steps:
            t0 = time.perf_counter()
            batch = self.sample()
            t1 = time.perf_counter()
            out = self.loss_module(batch)
            loss = total_loss(out)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"{self.name}: non-finite loss {float(loss)} at step {self.step}")
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            average_gradients(self.params, self.dist)
            if self.cfg.optim.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(self.params, self.cfg.optim.grad_clip)
            self.optimizer.step()
            self.scheduler.step()
            self.step += 1
            t2 = time.perf_counter()
            wait, busy = wait + (t1 - t0), busy + (t2 - t1)
            metrics = {"loss": float(loss.detach()), **scalars(out), "lr": self.scheduler.get_last_lr()[0]}
            self.history.append(dict(metrics))
            if self.step % self.cfg.val_every == 0 or self.step == self.cfg.steps:
                last_val = self.validate()
                metrics.update(last_val)
            if logger is not None and (self.step % self.cfg.log_every == 0 or last_val):
                metrics["data_wait_frac"] = wait / max(1e-9, wait + busy)
                for k, v in metrics.items():
                    logger.log_scalar(k, v, step=self.step)
            if self.on_step is not None:
                self.on_step(self.step, metrics)
            bar.set_postfix(loss=f"{metrics['loss']:.4f}", refresh=False)
            bar.update(1)
            if self.step % self.cfg.ckpt_every == 0 or self.step == self.cfg.steps:
                self.save_checkpoint()
            last_val = {}
        bar.close()
        summary = {
            "steps": self.step,
            "final_loss": self.history[-1]["loss"] if self.history else None,
            "data_wait_frac": wait / max(1e-9, wait + busy),
            **self.validate(),
        }
        if self.dist.is_main:
            atomic_write_json(self.out_dir / "summary.json", summary)
        return summary
