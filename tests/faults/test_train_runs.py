"""Training run directories: one writer at a time, an existing run is never silently mixed with a new
one, logs never repeat a step, and kill -9 then --resume gives the weights of an uninterrupted run."""

from __future__ import annotations

import fcntl
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from di2_trl.config import save_yaml
from di2_trl.data.synthetic import make_synthetic_dataset
from di2_trl.recipes.train_stage import run_stage
from tests.test_recipes import tiny_run

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "d", episodes_per_task=3, tasks=2, size=16)


def _logged_steps(out: Path) -> dict[str, list[int]]:
    return {p.name: [int(float(r.split(",", 1)[0])) for r in p.read_text().splitlines() if r]
            for p in (out / "logs").rglob("*.csv")}


def _weights(model: Path) -> dict[str, torch.Tensor]:
    return load_file(str(model / "weights.safetensors"))


def test_existing_run_needs_resume_or_overwrite(data: Path, tmp_path: Path) -> None:
    cfg = tiny_run(data, tmp_path / "run")
    run_stage(cfg)
    with pytest.raises(FileExistsError, match=r"holds a training run .*--resume .*--overwrite"):
        run_stage(cfg)
    with pytest.raises(ValueError, match="exclude each other"):
        run_stage(cfg, resume=True, overwrite=True)
    run_stage(cfg, overwrite=True)
    run_stage(cfg.replace(train={**cfg.train.to_dict(), "steps": 6}), resume=True)
    steps = _logged_steps(tmp_path / "run")
    assert steps and all(len(v) == len(set(v)) for v in steps.values()), steps


def test_a_second_concurrent_training_is_refused(data: Path, tmp_path: Path) -> None:
    out = tmp_path / "busy"
    out.mkdir()
    with open(out / ".lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a running `di2 train` holds it
        with pytest.raises(FileExistsError, match="another `di2 train`"):
            run_stage(tiny_run(data, out))
    assert not (out / "run.yaml").exists()


def test_kill_9_then_resume_gives_the_uninterrupted_weights(data: Path, tmp_path: Path) -> None:
    # one thread in both processes: the reference runs inside pytest, whose thread count earlier tests may change
    long = {"steps": 120, "ckpt_every": 10, "val_every": 60, "log_every": 5, "num_threads": 1}
    ref = run_stage(tiny_run(data, tmp_path / "ref", train=long))
    cfg_file = tmp_path / "run.yaml"
    save_yaml(tiny_run(data, tmp_path / "killed", train=long), cfg_file)
    cmd = [sys.executable, "-m", "di2_trl.cli", "train", "pretrain", "--config", str(cfg_file)]
    kills = 0
    for _ in range(3):  # kill it twice, at different points, then let it finish
        proc = subprocess.Popen([*cmd, *(["--resume"] if kills else [])], cwd=REPO, start_new_session=True,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        latest = tmp_path / "killed" / "checkpoints" / "latest.json"
        seen = latest.read_text() if latest.is_file() else ""
        deadline = time.monotonic() + 120
        while kills < 2 and proc.poll() is None and time.monotonic() < deadline:
            if latest.is_file() and latest.read_text() != seen:
                time.sleep(0.05 * kills)
                os.killpg(proc.pid, signal.SIGKILL)
                kills += 1
                break
            time.sleep(0.01)
        _, err = proc.communicate(timeout=300)
        if proc.returncode == 0:
            break
        assert proc.returncode == -signal.SIGKILL, err.decode()[-3000:]
    assert kills == 2, "the run finished before it could be killed twice: make it longer"
    assert proc.returncode == 0
    got, want = _weights(tmp_path / "killed" / "model"), _weights(ref)
    assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in want)
    steps = _logged_steps(tmp_path / "killed")
    assert steps and all(len(v) == len(set(v)) for v in steps.values())
