"""TorchRL's loggers (``train.logger``: csv by default, tensorboard, wandb, mlflow; none) with resume-safe CSV
files. The optional ones need their package: a missing one is a clear error naming it, before any training."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

from torchrl.record.loggers import Logger

from di2_trl.io import atomic_write_text

LOGGERS = ("csv", "tensorboard", "wandb", "mlflow", "none")
# logger -> (the package it imports, the pip install that brings it)
_NEEDS = {"tensorboard": ("tensorboard", "pip install 'di2-trl[tensorboard]'"),
          "wandb": ("wandb", "pip install 'di2-trl[wandb]' (or: pip install wandb)"),
          "mlflow": ("mlflow", "pip install 'di2-trl[mlflow]' (or: pip install mlflow)")}


def check_logger(kind: str) -> None:
    """Refuse an unknown logger, or one whose package is not installed (naming it and its install command)."""
    if kind not in LOGGERS:
        raise ValueError(f"unknown logger {kind!r}; choose one of {', '.join(LOGGERS)}")
    if kind in _NEEDS:
        package, install = _NEEDS[kind]
        if importlib.util.find_spec(package) is None:
            raise ValueError(f"train.logger={kind} needs the {package!r} package, which is not installed: {install}")


def make_logger(kind: str, log_dir: Path, name: str) -> Logger | None:
    """The TorchRL logger ``kind`` writing under ``log_dir`` (csv, tensorboard: files; wandb: its run directory, and
    the project or mode its own settings give, e.g. ``WANDB_PROJECT``, ``WANDB_MODE=offline``; mlflow: a file store
    there unless ``MLFLOW_TRACKING_URI`` names another), or None for ``none``."""
    check_logger(kind)
    if kind == "none":
        return None
    if kind == "csv":
        from torchrl.record.loggers.csv import CSVLogger

        return CSVLogger(exp_name=name, log_dir=str(log_dir))
    if kind == "tensorboard":
        from torchrl.record.loggers.tensorboard import TensorboardLogger

        return TensorboardLogger(exp_name=name, log_dir=str(log_dir))
    if kind == "wandb":
        from torchrl.record.loggers.wandb import WandbLogger

        log_dir.mkdir(parents=True, exist_ok=True)
        return WandbLogger(exp_name=name, log_dir=str(log_dir))
    from torchrl.record.loggers.mlflow import MLFlowLogger

    uri = os.environ.get("MLFLOW_TRACKING_URI") or (log_dir.resolve() / "mlruns").as_uri()
    return MLFlowLogger(exp_name=name, tracking_uri=uri)


def truncate_csv_logs(log_dir: Path, step: int) -> None:
    """Drop rows logged after ``step`` so that a resumed run does not log those steps twice."""
    for csv in log_dir.glob("*/scalars/**/*.csv"):
        rows = [r for r in csv.read_text().splitlines() if r and int(float(r.split(",", 1)[0])) <= step]
        atomic_write_text(csv, "".join(r + "\n" for r in rows))
