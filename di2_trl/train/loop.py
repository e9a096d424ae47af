"""The plain pieces a training loop is written with (the recipes write their loop themselves, TorchRL
sota-implementations / CleanRL style): optimiser and schedule, the loss total with its non-finite check,
validation, logging, step checkpoints with exact resumption, the summary.

A step checkpoint ``<out>/checkpoints/step_NNNNNNN/`` holds the model (``RunState.save_model``) and the
verified training state (:mod:`di2_trl.train.state`): optimizer, scheduler, the RNG streams of every rank,
each rank's data-sampler state and the loss's own parameters (``loss/*``); ``latest.json`` points to the
newest; only the last ``keep`` are kept. Resuming restores all of it and truncates the CSV logs to the
step, so no step is logged twice.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
import shutil
import time
import warnings
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.record.loggers import Logger
from tqdm.auto import tqdm

from di2_trl.io import atomic_dir, atomic_write_json, full_disk_error, read_json
from di2_trl.tensors import CheckpointError
from di2_trl.train.average import WeightAverage, shipped_weights
from di2_trl.train.config import TrainConfig
from di2_trl.train.distributed import DistInfo, all_reduce_mean, barrier, gather_objects
from di2_trl.train.logging import truncate_csv_logs
from di2_trl.train.state import load_train_state, rng_state, save_train_state

CKPT_DIR = "checkpoints"
LATEST = "latest.json"
SUMMARY = "summary.json"


# --- optimisation ----------------------------------------------------------------------------------
def make_optimizer(params: list[torch.nn.Parameter], cfg: TrainConfig,
                   decay: Iterable[torch.nn.Parameter] | None = None) -> torch.optim.Optimizer:
    """Adam / AdamW over ``params``. AdamW with ``optim.decay = "release"`` and ``decay`` given: two parameter
    groups, the ``params`` among ``decay`` with ``optim.weight_decay`` and the others with none (the release's
    grouping); ``optim.decay = "all"`` or no ``decay``: one group, every parameter decayed."""
    if not params:
        raise ValueError("no trainable parameters: check the stage's trainable set")
    o = cfg.optim
    if o.name != "adamw":
        return torch.optim.Adam(params, lr=o.lr, weight_decay=0.0, betas=o.betas)
    if o.decay == "all" or decay is None:
        return torch.optim.AdamW(params, lr=o.lr, weight_decay=o.weight_decay, betas=o.betas)
    ids = {id(p) for p in decay}
    groups = [{"params": [p for p in params if id(p) in ids], "weight_decay": o.weight_decay},
              {"params": [p for p in params if id(p) not in ids], "weight_decay": 0.0}]
    return torch.optim.AdamW([g for g in groups if g["params"]], lr=o.lr, betas=o.betas)


class _Schedule(torch.optim.lr_scheduler.SequentialLR):
    """SequentialLR whose loaded state keeps the cosine's horizon and floor from this run's config: a resume may
    change ``train.steps``, and the saved ``T_max`` would run the cosine past its end (where it rises again)."""

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        state_dict = {**state_dict, "_schedulers": [dict(s) for s in state_dict["_schedulers"]]}
        steps = int(state_dict.get("last_epoch", 0))
        if self.last_epoch == 0 and steps > 0 and [s.get("last_epoch") for s in state_dict["_schedulers"]] == [
                s.last_epoch for s in self._schedulers]:
            # a state saved by the LambdaLR schedule of before (no per-scheduler state; train.state merges it over
            # this fresh one): replay the steps from this fresh schedule, which gives the same learning rates
            for group, lr in zip(self.optimizer.param_groups, self._last_lr, strict=True):
                group["lr"] = lr
            with warnings.catch_warnings():  # torch's "scheduler before optimizer" check: no optimiser step here
                warnings.filterwarnings("ignore", message=r"Detected call of `lr_scheduler.step\(\)`")
                for _ in range(steps):
                    self.step()
            return
        for saved, mine in zip(state_dict["_schedulers"], self._schedulers, strict=True):
            for key in ("T_max", "eta_min"):
                if key in saved and hasattr(mine, key):
                    saved[key] = getattr(mine, key)
        super().load_state_dict(state_dict)


def make_scheduler(opt: torch.optim.Optimizer, cfg: TrainConfig) -> torch.optim.lr_scheduler.LRScheduler:
    """torch's schedulers, one ``step()`` per optimiser step: a linear warm-up from ``lr / warmup_steps`` to ``lr`` over
    ``optim.warmup_steps`` steps (LinearLR), then ``optim.schedule``: ``constant`` (ConstantLR) or ``cosine``
    (CosineAnnealingLR from ``lr`` down to ``lr · optim.min_lr_ratio`` at ``optim.cosine_steps``, by default
    ``train.steps``), chained by SequentialLR.
    Their state is plain numbers, saved with the training state, so a resumed run follows the same schedule (a resume
    with more ``train.steps`` stretches the rest of the cosine to end at the floor at the new last step)."""
    sched = torch.optim.lr_scheduler
    warm, o = cfg.optim.warmup_steps, cfg.optim
    total = o.cosine_steps or cfg.steps
    after: sched.LRScheduler
    if o.schedule == "cosine":
        # every parameter group starts at optim.lr (make_optimizer): one absolute floor serves them all
        after = sched.CosineAnnealingLR(opt, T_max=max(1, total - warm), eta_min=o.lr * o.min_lr_ratio)
    else:
        after = sched.ConstantLR(opt, factor=1.0, total_iters=0)
    if warm == 0:
        return _Schedule(opt, [after], milestones=[])
    # step k of the warm-up: lr · (k + 1) / warm, as before (LinearLR's chained form agrees to ~1e-15); a one-step
    # warm-up is one step at lr, before the cosine starts
    ramp = (sched.LinearLR(opt, start_factor=1.0 / warm, end_factor=1.0, total_iters=warm - 1) if warm > 1
            else sched.ConstantLR(opt, factor=1.0, total_iters=0))
    return _Schedule(opt, [ramp, after], milestones=[warm])


@contextlib.contextmanager
def deterministic_algorithms(on: bool) -> Iterator[None]:
    """``torch.use_deterministic_algorithms`` for the duration, then the caller's setting again.

    With more than one intra-op thread, CPU ``index_put_(accumulate=True)`` (the backward of
    advanced indexing) adds floats atomically in thread order, so two runs of the same training
    differed after the first step; the deterministic kernel is serial. ``warn_only``: an op with
    no deterministic kernel (or cuBLAS without ``CUBLAS_WORKSPACE_CONFIG``) warns, never fails.

    Without torch's fill of every new uninitialised tensor with NaN, which deterministic mode turns on so that a
    kernel reading memory it never wrote gives NaN rather than garbage: the same weights (a kernel that did would
    have ended the run with a non-finite loss), and about a tenth less time a training step (docs/BENCHMARKS.md)."""
    from torch.utils import deterministic

    prev = torch.are_deterministic_algorithms_enabled()
    prev_warn = torch.is_deterministic_algorithms_warn_only_enabled()
    prev_fill = deterministic.fill_uninitialized_memory
    if on:
        torch.use_deterministic_algorithms(True, warn_only=True)
        deterministic.fill_uninitialized_memory = False  # type: ignore[attr-defined]
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(prev, warn_only=prev_warn)
        deterministic.fill_uninitialized_memory = prev_fill  # type: ignore[attr-defined]


def total_loss(out: TensorDictBase) -> torch.Tensor:
    """The sum of the ``loss_*`` entries of a loss module's output."""
    keys = [k for k in out.keys() if isinstance(k, str) and k.startswith("loss_")]
    if not keys:
        raise KeyError(f"the loss module returned no 'loss_*' entry (keys: {sorted(map(str, out.keys()))})")
    return sum(out[k] for k in keys)


def finite_loss(out: TensorDictBase, name: str, step: int) -> torch.Tensor:
    """:func:`total_loss`, refusing a non-finite value (``FloatingPointError`` naming the run and step)."""
    loss = total_loss(out)
    if not torch.isfinite(loss):
        raise FloatingPointError(f"{name}: non-finite loss {float(loss)} at step {step}")
    return loss


def scalars(out: TensorDictBase) -> dict[str, float]:
    return {
        k: float(v.detach().float().mean())
        for k, v in out.items()
        if isinstance(k, str) and isinstance(v, torch.Tensor) and v.numel() >= 1 and v.is_floating_point()
    }


def clip_gradients(params: list[torch.nn.Parameter], max_norm: float) -> None:
    """``clip_grad_norm_`` when ``max_norm > 0`` (0 turns clipping off)."""
    if max_norm > 0:
        torch.nn.utils.clip_grad_norm_(params, max_norm)


def due(step: int, every: int, last: int) -> bool:
    """Whether step ``step`` (1-based) is one of every ``every`` steps, or the last."""
    return step % every == 0 or step == last


# --- validation and logging ------------------------------------------------------------------------
def validate(loss_module: torch.nn.Module, batches: Iterable[TensorDictBase], dist: DistInfo) -> dict[str, float]:
    """The mean of each scalar of ``loss_module`` over ``batches`` (no gradients, eval mode), averaged over
    ranks, as ``val/<name>`` (``val/loss``: the total)."""
    loss_module.eval()
    sums: dict[str, float] = {}
    n = 0
    with torch.no_grad():
        for batch in batches:
            out = loss_module(batch)
            for k, v in scalars(out).items():
                sums[k] = sums.get(k, 0.0) + v
            sums["loss"] = sums.get("loss", 0.0) + float(total_loss(out))
            n += 1
    loss_module.train()
    out = {f"val/{k}": all_reduce_mean(v / max(1, n), dist) for k, v in sums.items()}
    bad = {k: v for k, v in out.items() if not math.isfinite(v)}
    if bad:  # refused here, before a step checkpoint or the summary records it
        raise FloatingPointError(f"non-finite validation loss {bad} (a NaN/inf in the held-out windows or the "
                                 "model; `di2 info DATASET --verify full` checks every value of a dataset)")
    return out


def log_scalars(logger: Logger | None, metrics: dict[str, float], step: int) -> None:
    """Every entry of ``metrics`` at ``step`` (rank 0 holds the logger; ``None``: nothing is logged)."""
    if logger is None:
        return
    for k, v in metrics.items():
        try:
            logger.log_scalar(k, v, step=step)
        except OSError as err:  # a full disk: name the log directory (the logger's write names no file)
            where = getattr(getattr(logger, "experiment", None), "log_dir", None) or getattr(logger, "log_dir", "logs")
            raise full_disk_error(err, Path(where) / "scalars" / f"{k}.csv") from err


_BARS = contextvars.ContextVar("di2_training_bars", default=True)


@contextlib.contextmanager
def progress_bars(enabled: bool) -> Iterator[None]:
    """Show or hide the training loops' progress bars (and the feature cache's) inside the block. A caller
    that runs many stages (``di2 reproduce --no-progress``) turns them off here rather than through the run
    config, whose every field is part of what makes two runs the same training."""
    token = _BARS.set(enabled)
    try:
        yield
    finally:
        _BARS.reset(token)


def bars_enabled() -> bool:
    """Whether :func:`progress_bars` leaves the bars on (the default)."""
    return _BARS.get()


class StepMeter:
    """The progress bar and the fraction of the loop's time spent waiting for data (``data_wait_frac``)."""

    def __init__(self, name: str, steps: int, start: int, dist: DistInfo) -> None:
        self.bar = tqdm(total=steps, initial=start, desc=name, disable=not (dist.is_main and bars_enabled()),
                        dynamic_ncols=True, leave=False)
        self.wait = self.busy = 0.0
        self._t = time.perf_counter()

    def sample(self, draw: Callable[[], TensorDictBase]) -> TensorDictBase:
        t0 = time.perf_counter()
        batch = draw()
        self._t = time.perf_counter()
        self.wait += self._t - t0
        return batch

    def step(self, loss: float) -> None:
        self.busy += time.perf_counter() - self._t
        self.bar.set_postfix(loss=f"{loss:.4f}", refresh=False)
        self.bar.update(1)

    @property
    def data_wait_frac(self) -> float:
        return self.wait / max(1e-9, self.wait + self.busy)

    def close(self) -> None:
        self.bar.close()


# --- step checkpoints and resumption ---------------------------------------------------------------
@dataclass
class RunState:
    """What a step checkpoint saves beside the model, and how a resume gives it back.

    ``save_model(dir)`` / ``load_model(dir)``: the model part (weights + config); ``sampler_state()`` /
    ``load_sampler_state(state)``: this rank's data-sampler RNG and cursor (JSON-able); ``loss_state()`` /
    ``load_loss_state(dir, tensors)``: the loss's own parameters (CRD's projections, not the model's),
    ``None`` given back when the checkpoint has none; ``average``: the weight average (``train.ema_decay``), whose
    averaged weights ``save_model`` saves and whose live ones the training state keeps."""

    out_dir: Path
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    save_model: Callable[[Path], None]
    load_model: Callable[[Path], None]
    dist: DistInfo = DistInfo()
    keep: int = 2
    sampler_state: Callable[[], dict[str, Any]] | None = None
    load_sampler_state: Callable[[dict[str, Any]], None] | None = None
    loss_state: Callable[[], dict[str, torch.Tensor]] | None = None
    load_loss_state: Callable[[Path, dict[str, torch.Tensor] | None], None] | None = None
    average: WeightAverage | None = None

    @property
    def ckpt_root(self) -> Path:
        return Path(self.out_dir) / CKPT_DIR


def latest_checkpoint(out_dir: str | Path) -> Path | None:
    """The step checkpoint ``<out_dir>/checkpoints/latest.json`` points to (None: no checkpoint yet)."""
    pointer = Path(out_dir) / CKPT_DIR / LATEST
    if not pointer.is_file():
        return None
    path = pointer.parent / read_json(pointer, "checkpoint pointer")["path"]
    if not path.is_dir():
        raise FileNotFoundError(f"{pointer} points to a missing checkpoint: {path}")
    return path


def save_step_checkpoint(run: RunState, step: int, history_len: int | None = None) -> Path:
    """Write ``step_NNNNNNN`` atomically (all ranks call it: RNG and sampler states are gathered), point
    ``latest.json`` to it and prune all but the newest ``run.keep``."""
    rngs = gather_objects(rng_state(), run.dist)
    samplers = gather_objects(run.sampler_state(), run.dist) if run.sampler_state is not None else None
    final = run.ckpt_root / f"step_{step:07d}"
    if run.dist.is_main:
        if final.exists():  # re-saving the same step after a resume
            shutil.rmtree(final)
        with atomic_dir(final) as tmp:
            with shipped_weights(run.average):  # a checkpoint evaluates and ships the averaged weights
                run.save_model(tmp)
            save_train_state(
                tmp, step=step, optimizer=run.optimizer, scheduler=run.scheduler,
                rng_per_rank=rngs,  # type: ignore[arg-type]
                module_state=run.loss_state() if run.loss_state is not None else None,
                average_state=run.average.state() if run.average is not None else None,
                extra={"world_size": run.dist.world_size, "history_len": step if history_len is None else history_len,
                       **({"sampler": samplers} if samplers is not None else {})},
            )
        atomic_write_json(run.ckpt_root / LATEST, {"path": final.name, "step": step})
        for old in sorted(run.ckpt_root.glob("step_*"))[: -run.keep]:
            shutil.rmtree(old, ignore_errors=True)
    barrier(run.dist)
    return final


def resume_state(run: RunState) -> int | None:
    """Restore the latest step checkpoint (model, optimizer, scheduler, this rank's RNG and sampler, the
    loss's own state) and truncate the CSV logs to its step; returns the step (None: no checkpoint)."""
    path = latest_checkpoint(run.out_dir)
    if path is None:
        return None
    run.load_model(path)
    meta = load_train_state(path, optimizer=run.optimizer, scheduler=run.scheduler, rank=run.dist.rank)
    saved_world = meta.get("extra", {}).get("world_size", 1)
    if saved_world != run.dist.world_size:
        raise ValueError(f"{path}: saved with {saved_world} processes, resumed with {run.dist.world_size}")
    step = int(meta["step"])
    pointed = read_json(run.ckpt_root / LATEST, "checkpoint pointer").get("step")
    if path.name != f"step_{step:07d}" or pointed not in (None, step):
        raise CheckpointError(f"{path}: its training state is at step {step}, its name and {run.ckpt_root / LATEST} "
                              f"(step {pointed}) say otherwise; refusing to resume from a state that disagrees "
                              "with itself")
    if run.average is not None:  # the checkpoint's weights are the average; the state's live/ the ones to train
        run.average.restore(meta.get("average_state") or {}, step, path)
    elif meta.get("average_state"):
        raise CheckpointError(f"{path}: saved with a weight average (train.ema_decay > 0): its weights are the "
                              "averaged ones, resume it with the same train.ema_decay")
    if run.load_loss_state is not None:
        run.load_loss_state(path, meta.get("module_state") or None)
    if run.load_sampler_state is not None:
        saved = meta.get("extra", {}).get("sampler")
        if saved is None:
            raise ValueError(f"{path}: no sampler state in the checkpoint; cannot resume the data stream exactly")
        run.load_sampler_state(saved[run.dist.rank])
    if run.dist.is_main:
        truncate_csv_logs(Path(run.out_dir) / "logs", step)
    return step


def start_state(run: RunState, seed: int, resume: bool) -> int:
    """The step a loop starts after: the resumed one (``resume`` and a checkpoint), else 0 — a fresh start
    clears old log rows and seeds each rank's RNG (every rank already holds rank 0's weights: wrapping the
    loss in :func:`di2_trl.train.distributed.data_parallel` broadcast them)."""
    step = resume_state(run) if resume else None
    if step is not None:
        return step
    if run.dist.is_main:
        truncate_csv_logs(Path(run.out_dir) / "logs", -1)
    torch.manual_seed(seed + 1000 * run.dist.rank)
    return 0


def write_summary(out_dir: str | Path, summary: dict[str, Any], dist: DistInfo) -> None:
    if dist.is_main:
        atomic_write_json(Path(out_dir) / SUMMARY, summary)
