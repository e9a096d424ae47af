"""Small refusals (issue 33 item 7): `--chunk 0` like a negative chunk, an out-of-range number says so with
its range, a command refused for a bad argument leaves its output directory as it was."""

from __future__ import annotations

from pathlib import Path

import pytest

from di2_trl.cli import main
from di2_trl.config import ConfigError
from di2_trl.data.synthetic import make_synthetic_dataset


@pytest.mark.parametrize("chunk", ["0", "-3"])
def test_convert_refuses_a_chunk_below_one(tmp_path: Path, capsys, chunk: str) -> None:
    src = make_synthetic_dataset(tmp_path / "src", episodes_per_task=1, tasks=1, lengths=(5,))
    assert main(["convert", str(src), "--out", str(tmp_path / "dst"), "--layout", "zstd", "--chunk", chunk]) == 2
    err = capsys.readouterr().err
    assert f"CombineConfig.chunk = {chunk} is outside [1, 4096]: out of range" in err
    assert not (tmp_path / "dst").exists()


def test_an_out_of_range_number_says_out_of_range_with_the_range(tmp_path: Path, capsys) -> None:
    from di2_trl.train.config import OptimConfig

    with pytest.raises(ConfigError, match=r"OptimConfig.lr = 1e\+30 is outside \(0, 10\]: out of range"):
        OptimConfig.from_dict({"lr": "1e30"})  # YAML 1.1 reads 1e30 as a string
    assert OptimConfig.from_dict({"lr": "3e-4"}).lr == 3e-4
    with pytest.raises(ConfigError, match="must be a number, got 'fast'"):
        OptimConfig.from_dict({"lr": "fast"})
    with pytest.raises(ConfigError, match="must be a number, got 'nan'"):
        OptimConfig.from_dict({"lr": "nan"})
    assert main(["train", "pretrain", f"out_dir={tmp_path / 'o'}", "train.optim.lr=1e30"]) == 2
    assert "OptimConfig.lr = 1e+30 is outside (0, 10]: out of range" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("argv", [
    ["collect", "--suite", "gaol", "--demos", "1"],
    ["collect", "--suite", "goal", "--task", "open_drawr", "--demos", "1"],
])
def test_a_refused_collection_writes_nothing(tmp_path: Path, capsys, argv: list[str]) -> None:
    out = tmp_path / "new" / "ds"
    assert main([*argv, "--out", str(out), "--no-progress"]) == 2
    assert "unknown" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()
    # the corrected command is then accepted for that directory (it was refused for it before: collect.json)
    out.mkdir(parents=True)
    assert main([*argv, "--out", str(out), "--no-progress"]) == 2
    assert not list(out.iterdir())


def test_a_refused_training_leaves_no_directory_behind(tmp_path: Path, capsys) -> None:
    out = tmp_path / "runs" / "pre"
    assert main(["train", "pretrain", f"out_dir={out}", f"datasets=[{tmp_path / 'missing'}]"]) == 2
    assert "dataset directory not found" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize(("extra", "message"), [(["--suite", "gaol"], "unknown suite 'gaol'"),
                                                (["--suite", "goal", "--trials", "0"], "trials must be in [1, 50]")])
def test_a_refused_evaluation_writes_nothing(tmp_path: Path, capsys, extra: list[str], message: str) -> None:
    from di2_trl.checkpoint import save_checkpoint
    from di2_trl.modules.config import tiny_config
    from di2_trl.policies import build_policy

    ckpt = save_checkpoint(tmp_path / "ck", build_policy("rgb", tiny_config()))
    out = tmp_path / "evals" / "run"
    assert main(["eval", str(ckpt), *extra, "--out", str(out), "--no-progress"]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "evals").exists()
