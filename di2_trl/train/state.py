"""Training state (optimizer, scheduler, RNG streams, step) as safetensors + JSON: no pickle on load.

One format (:data:`STATE_FORMAT`). The JSON records the checksums of the safetensors file; resuming verifies them
(:func:`di2_trl.tensors.read_tensor_file`), so a corrupted state is refused rather than resumed from. The step is
stored with the tensors it belongs to (the safetensors metadata, under the checksum) and the loop checks it against
the JSON, the directory's name, ``latest.json``, the optimiser's own step count and the scheduler's: a state that
disagrees with itself is refused. States of the older formats are a clear error (start the run again)."""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from di2_trl.io import atomic_write_json, read_json
from di2_trl.tensors import CheckpointError, read_metadata, read_tensor_file, write_tensor_file

STATE_TENSORS = "train_state.safetensors"
STATE_JSON = "train_state.json"
STATE_FORMAT = "di2-train-state/3"  # checksums of STATE_TENSORS ("tensors"); the step inside the tensors' metadata
# /1: no checksums; /2: the step in the JSON only (an edited step resumed the wrong weights)
OLD_STATE_FORMATS = ("di2-train-state/1", "di2-train-state/2")
MODULE_PREFIX = "loss/"  # tensors of the loss's own parameters (not in the model checkpoint)
# with a weight average (train.ema_decay, di2_trl.train.average): the live parameters, which the checkpoint's
# (averaged) weights are not, and the average's update count
LIVE_PREFIX, EMA_PREFIX = "live/", "ema/"


def rng_state() -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    np_state = np.random.get_state()
    py_state = random.getstate()
    tensors = {"torch": torch.get_rng_state(), "numpy": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64))}
    meta = {
        "numpy": [np_state[0], int(np_state[2]), int(np_state[3]), float(np_state[4])],
        "python": _jsonable(py_state),
    }
    return tensors, meta


def set_rng_state(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    torch.set_rng_state(tensors["torch"])
    name, pos, has_gauss, cached = meta["numpy"]
    np.random.set_state((name, tensors["numpy"].numpy().astype(np.uint32), pos, has_gauss, cached))
    version, internal, gauss = meta["python"]
    random.setstate((version, tuple(internal), gauss))


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, tuple | list):
        return [_jsonable(o) for o in obj]
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, torch.Tensor):
        return obj.tolist()
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    return None  # callables (e.g. a scheduler's lr_lambdas) are rebuilt from the config


def save_train_state(
    directory: Path,
    *,
    step: int,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    rng_per_rank: list[tuple[dict[str, torch.Tensor], dict[str, Any]]],
    extra: dict[str, Any] | None = None,
    module_state: dict[str, torch.Tensor] | None = None,
    average_state: dict[str, torch.Tensor] | None = None,
) -> None:
    """``module_state``: tensors of modules outside the model checkpoint (a loss's own parameters), stored
    as ``loss/<name>`` and returned by :func:`load_train_state` as ``meta["module_state"]``. ``average_state``:
    the weight average's tensors, already named ``live/...`` and ``ema/...``
    (:meth:`di2_trl.train.average.WeightAverage.state`), returned as ``meta["average_state"]`` ({} without)."""
    opt = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for idx, per_param in opt["state"].items():
        for name, value in per_param.items():
            if isinstance(value, torch.Tensor):
                tensors[f"optim/{idx}/{name}"] = value.detach().contiguous().clone()
            else:
                scalars.setdefault(str(idx), {})[name] = value
    for rank, (rt, _) in enumerate(rng_per_rank):
        for name, t in rt.items():
            tensors[f"rng/{rank}/{name}"] = t.contiguous()
    for name, t in (module_state or {}).items():
        tensors[f"{MODULE_PREFIX}{name}"] = t.detach().contiguous().clone()
    for name, t in (average_state or {}).items():
        if not name.startswith((LIVE_PREFIX, EMA_PREFIX)):
            raise ValueError(f"weight-average tensor {name!r} is not named {LIVE_PREFIX}... or {EMA_PREFIX}...")
        tensors[name] = t.detach().contiguous().clone()
    sched = {k: v for k, v in scheduler.state_dict().items() if k != "lr_lambdas"}
    # written inside a checkpoint directory that is itself renamed into place atomically
    sums = write_tensor_file(directory / STATE_TENSORS, tensors, metadata={"step": step, "format": STATE_FORMAT})
    meta = {
        "format": STATE_FORMAT,
        "tensors": {"file": STATE_TENSORS, **sums},
        "step": step,
        "optim_param_groups": _jsonable(opt["param_groups"]),
        "optim_scalars": scalars,
        "scheduler": _jsonable(sched),
        "rng_meta": [m for _, m in rng_per_rank],
        "extra": extra or {},
    }
    atomic_write_json(directory / STATE_JSON, meta)


def load_train_state(
    directory: Path,
    *,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    rank: int,
) -> dict[str, Any]:
    meta = read_json(directory / STATE_JSON, "training state")
    fmt = meta.get("format") if isinstance(meta, dict) else None
    if fmt in OLD_STATE_FORMATS:
        raise CheckpointError(f"{directory / STATE_JSON}: training state of an older format ({fmt}); this version "
                              f"resumes {STATE_FORMAT} only: start the run again (--overwrite), or finish it with "
                              "the version that wrote it")
    if fmt != STATE_FORMAT:
        raise ValueError(
            f"{directory / STATE_JSON}: training state of format {fmt!r}, expected {STATE_FORMAT!r}"
        )
    tensors, saved_step = _read_state_tensors(directory, meta)
    if saved_step != meta.get("step"):
        raise CheckpointError(f"{directory / STATE_JSON}: step {meta.get('step')!r} disagrees with the step "
                              f"{saved_step} stored with its tensors ({directory / STATE_TENSORS}); refusing to "
                              "resume from a state that disagrees with itself")
    _check_optimizer_step(directory, tensors, saved_step)
    state: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        if key.startswith("optim/"):
            _, idx, name = key.split("/", 2)
            state.setdefault(int(idx), {})[name] = value
    for idx, values in meta["optim_scalars"].items():
        state.setdefault(int(idx), {}).update(values)
    groups = meta["optim_param_groups"]
    if len(groups) != len(optimizer.param_groups) or any(
        len(g["params"]) != len(cur["params"]) for g, cur in zip(groups, optimizer.param_groups, strict=True)
    ):
        raise ValueError(f"{directory}: the optimizer state does not match the trainable parameters of this run")
    for g in groups:
        if "betas" in g:
            g["betas"] = tuple(g["betas"])
    optimizer.load_state_dict({"state": state, "param_groups": groups})
    scheduler.load_state_dict({**scheduler.state_dict(), **meta["scheduler"], "lr_lambdas": [None]})
    if "last_epoch" in meta["scheduler"] and meta["scheduler"]["last_epoch"] != saved_step:
        raise CheckpointError(f"{directory / STATE_JSON}: the scheduler is at step {meta['scheduler']['last_epoch']}, "
                              f"the state at step {saved_step}; refusing to resume from a state that disagrees with "
                              "itself")
    ranks = len(meta["rng_meta"])
    if rank >= ranks:
        raise ValueError(f"{directory}: saved by {ranks} ranks, cannot resume rank {rank}")
    rng = {k.split("/", 2)[2]: v for k, v in tensors.items() if k.startswith(f"rng/{rank}/")}
    set_rng_state(rng, meta["rng_meta"][rank])
    meta["module_state"] = {k[len(MODULE_PREFIX):]: v for k, v in tensors.items() if k.startswith(MODULE_PREFIX)}
    meta["average_state"] = {k: v for k, v in tensors.items() if k.startswith((LIVE_PREFIX, EMA_PREFIX))}
    return meta


def _read_state_tensors(directory: Path, meta: dict[str, Any]) -> tuple[dict[str, torch.Tensor], int | None]:
    """The state's tensors, verified against the checksums its JSON records, and the step stored with them."""
    path = directory / STATE_TENSORS
    record = meta.get("tensors")
    if not isinstance(record, dict) or record.get("file") != STATE_TENSORS:
        raise CheckpointError(f"{directory / STATE_JSON}: no checksum record 'tensors' for {STATE_TENSORS}")
    tensors = read_tensor_file(path, record, recorded_in=directory / STATE_JSON, what="training state")
    try:
        step = read_metadata(path.read_bytes()).get("step")
    except CheckpointError as err:
        raise CheckpointError(f"{path}: {err}") from err
    return tensors, step


def _check_optimizer_step(directory: Path, tensors: dict[str, torch.Tensor], step: int | None) -> None:
    """Adam-like optimisers count their own steps: the parameters updated most recently were updated ``step``
    times."""
    counts = [float(v) for k, v in tensors.items() if k.startswith("optim/") and k.endswith("/step")]
    if counts and (step is None or max(counts) != step):
        raise CheckpointError(f"{directory}: the optimiser has taken {max(counts):g} steps, the state says {step}; "
                              "refusing to resume from a state that disagrees with itself")
