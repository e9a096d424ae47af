"""train.device / train.precision and the evaluation policy's device: the CPU path is the default here,
CUDA that is not there is a clear error, and bf16 autocast reaches the training forward passes."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from di2_trl.data.synthetic import make_synthetic_dataset
from di2_trl.recipes.train_stage import run_stage
from di2_trl.train import TrainConfig
from di2_trl.train.config import resolve_device
from tests.test_recipes import tiny_run

no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")


def test_device_names() -> None:
    assert resolve_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="train.device must be"):
        TrainConfig(device="gpu")
    with pytest.raises(ValueError, match="device must be"):
        resolve_device("tpu")


@no_cuda
def test_cuda_where_there_is_none_is_a_clear_error(tmp_path: Path, capsys) -> None:
    from di2_trl.cli import main
    from di2_trl.evaluation.runner import EvalConfig, evaluate

    with pytest.raises(ValueError, match=r"device = 'cuda', but this machine has no CUDA device"):
        resolve_device("cuda")
    data = make_synthetic_dataset(tmp_path / "d", episodes_per_task=2, tasks=1, size=16)
    cfg = tiny_run(data, tmp_path / "run", train={"device": "cuda"})
    with pytest.raises(ValueError, match="no CUDA device"):
        run_stage(cfg)
    from di2_trl.checkpoint import save_checkpoint
    from di2_trl.modules.config import tiny_config
    from di2_trl.policies import build_policy

    env = {"env": {"height": 32, "width": 32}}
    ck = save_checkpoint(tmp_path / "ck", build_policy("rgb", tiny_config()), extra=env)
    with pytest.raises(ValueError, match="no CUDA device"):
        evaluate(ck, ["goal/open_drawer"], tmp_path / "e", EvalConfig(trials=1, max_steps=2, device="cuda",
                                                                        progress=False))
    assert not (tmp_path / "e").exists()
    assert main(["eval", str(ck), "--suite", "goal", "--task", "open_drawer", "--trials", "1", "--device", "cuda",
                 "--out", str(tmp_path / "e2"), "--no-progress"]) == 2
    assert "no CUDA device" in capsys.readouterr().err


def test_bf16_autocast_reaches_training(tmp_path: Path) -> None:
    data = make_synthetic_dataset(tmp_path / "d", episodes_per_task=3, tasks=2, size=16)
    fp32 = run_stage(tiny_run(data, tmp_path / "fp32"))
    bf16 = run_stage(tiny_run(data, tmp_path / "bf16", train={"precision": "bf16"}))
    a, b = load_file(str(fp32 / "weights.safetensors")), load_file(str(bf16 / "weights.safetensors"))
    assert a.keys() == b.keys() and all(torch.isfinite(v).all() for v in b.values())
    assert any(not torch.equal(a[k], b[k]) for k in a), "bf16 training gave the fp32 weights: autocast is not on"
    assert all(v.dtype == a[k].dtype for k, v in b.items())  # the weights stay fp32 (autocast, not casting)
