"""``train.logger`` picks one of TorchRL's loggers: csv, tensorboard, wandb, mlflow (the optional ones when their
package is installed; otherwise a clear error naming it) or none."""

from __future__ import annotations

import importlib.util

import pytest

from di2_trl.train import logging as train_logging
from di2_trl.train.config import TrainConfig


@pytest.mark.parametrize("kind,package", [("wandb", "wandb"), ("mlflow", "mlflow"), ("tensorboard", "tensorboard")])
def test_a_logger_whose_package_is_missing_is_named(tmp_path, monkeypatch, kind, package):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == package else real(name, *a))
    with pytest.raises(ValueError, match=rf"train.logger={kind} needs the '{package}' package.*pip install"):
        train_logging.make_logger(kind, tmp_path / "logs", "run")
    assert not (tmp_path / "logs").exists()


def test_unknown_loggers_are_refused_by_the_config_and_the_factory(tmp_path):
    with pytest.raises(ValueError, match="train.logger must be one of csv, tensorboard, wandb, mlflow, none"):
        TrainConfig(logger="neptune")
    with pytest.raises(ValueError, match="unknown logger 'neptune'"):
        train_logging.make_logger("neptune", tmp_path, "run")
    assert TrainConfig(logger="wandb").logger == "wandb" and TrainConfig().logger == "csv"


def test_csv_and_none(tmp_path):
    from torchrl.record.loggers.csv import CSVLogger

    logger = train_logging.make_logger("csv", tmp_path / "logs", "run")
    assert isinstance(logger, CSVLogger)
    logger.log_scalar("loss", 1.5, step=3)
    assert (tmp_path / "logs" / "run" / "scalars" / "loss.csv").read_text().startswith("3,1.5")
    assert train_logging.make_logger("none", tmp_path, "run") is None


class _Recorder:
    def __init__(self, **kwargs):
        self.kwargs = kwargs


@pytest.mark.parametrize("kind,module,cls", [("wandb", "torchrl.record.loggers.wandb", "WandbLogger"),
                                             ("mlflow", "torchrl.record.loggers.mlflow", "MLFlowLogger")])
def test_wandb_and_mlflow_are_torchrl_s_loggers_under_the_run_s_log_dir(tmp_path, monkeypatch, kind, module, cls):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: object() if name == kind else real(name, *a))
    monkeypatch.setattr(importlib.import_module(module), cls, _Recorder)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    logger = train_logging.make_logger(kind, tmp_path / "logs", "warmup-di2")
    assert logger.kwargs["exp_name"] == "warmup-di2"
    if kind == "wandb":
        assert logger.kwargs["log_dir"] == str(tmp_path / "logs")
    else:
        assert logger.kwargs["tracking_uri"] == (tmp_path / "logs" / "mlruns").resolve().as_uri()
        monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://tracking:5000")
        assert train_logging.make_logger(kind, tmp_path, "x").kwargs["tracking_uri"] == "http://tracking:5000"
