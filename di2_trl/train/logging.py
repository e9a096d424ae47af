"""TorchRL loggers (CSV by default, TensorBoard as an option) with resume-safe CSV files."""

from __future__ import annotations

from pathlib import Path

from torchrl.record.loggers import Logger

from di2_trl.io import atomic_write_text


def make_logger(kind: str, log_dir: Path, name: str) -> Logger | None:
    if kind == "none":
        return None
    if kind == "csv":
        from torchrl.record.loggers.csv import CSVLogger

        return CSVLogger(exp_name=name, log_dir=str(log_dir))
    if kind == "tensorboard":
        try:
            from torchrl.record.loggers.tensorboard import TensorboardLogger
        except ImportError as err:  # pragma: no cover - optional extra
            raise ValueError("logger 'tensorboard' needs the extra: pip install 'di2-trl[tensorboard]'") from err
        return TensorboardLogger(exp_name=name, log_dir=str(log_dir))
    raise ValueError(f"unknown logger {kind!r}; choose csv, tensorboard or none")


def truncate_csv_logs(log_dir: Path, step: int) -> None:
    """Drop rows logged after ``step`` so that a resumed run does not log those steps twice."""
    for csv in log_dir.glob("*/scalars/**/*.csv"):
        rows = [r for r in csv.read_text().splitlines() if r and int(float(r.split(",", 1)[0])) <= step]
        atomic_write_text(csv, "".join(r + "\n" for r in rows))
