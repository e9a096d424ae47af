"""Evaluation run directories: one writer at a time, and kill -9 at any point then the same command
gives the files of an uninterrupted run."""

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

from di2_trl.checkpoint import save_checkpoint
from di2_trl.evaluation.runner import EvalConfig, evaluate
from di2_trl.modules.config import tiny_config
from di2_trl.policies import build_policy

REPO = Path(__file__).resolve().parents[2]
TASKS = ["goal/open_drawer", "goal/close_drawer"]
ARGS = ["--suite", "goal", "--task", "open_drawer", "--task", "close_drawer", "--trials", "3", "--max-steps", "12",
        "--no-progress"]


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    root = tmp_path_factory.mktemp("ckpt") / "rgb"
    return save_checkpoint(root, build_policy("rgb", tiny_config()), extra={"env": {"height": 32, "width": 32}})


def _files(run: Path) -> dict[str, bytes]:
    return {p.relative_to(run).as_posix(): p.read_bytes() for p in sorted(run.rglob("*"))
            if p.is_file() and not p.name.startswith(".")}


def test_a_second_concurrent_evaluation_is_refused(ckpt: Path, tmp_path: Path) -> None:
    out = tmp_path / "busy"
    out.mkdir()
    with open(out / ".lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a running `di2 eval` holds it
        with pytest.raises(FileExistsError, match="another `di2 eval`"):
            evaluate(ckpt, TASKS, out, EvalConfig(trials=1, max_steps=2, progress=False))
    assert not (out / "episodes").exists()


def test_kill_9_then_rerun_gives_the_uninterrupted_files(ckpt: Path, tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "di2_trl.cli", "eval", str(ckpt), *ARGS]
    ref = tmp_path / "ref"
    subprocess.run([*cmd, "--out", str(ref)], cwd=REPO, check=True, capture_output=True, timeout=300)
    out = tmp_path / "killed"
    kills = 0
    for wanted in (1, 3):  # killed after the first finished episode, then after the third
        proc = subprocess.Popen([*cmd, "--out", str(out)], cwd=REPO, start_new_session=True,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 240
        while proc.poll() is None and time.monotonic() < deadline:
            if len(list((out / "episodes").glob("*.json"))) >= wanted:
                os.killpg(proc.pid, signal.SIGKILL)  # the CLI and any worker
                kills += 1
                break
            time.sleep(0.01)
        proc.wait()
    assert kills == 2, "the evaluation finished before it could be killed: make it longer"
    subprocess.run([*cmd, "--out", str(out)], cwd=REPO, check=True, capture_output=True, timeout=300)
    got, want = _files(out), _files(ref)
    assert sorted(got) == sorted(want)
    assert {k: v for k, v in got.items() if k != "results.json" and k != "results.md"} == \
        {k: v for k, v in want.items() if k != "results.json" and k != "results.md"}
    # the summaries differ only where they name their own run directory
    for name in ("results.json", "results.md"):
        assert got[name].replace(str(out).encode(), b"RUN") == want[name].replace(str(ref).encode(), b"RUN")
