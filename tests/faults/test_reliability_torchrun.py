"""A torchrun rank killed (SIGKILL) in the middle of a 2-rank training run (issue 33 item 8): torchrun ends the
run with an error naming the rank, and `--resume` with 2 ranks gives the weights of an uninterrupted run."""

from __future__ import annotations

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
from tests.test_recipes import tiny_run

REPO = Path(__file__).resolve().parents[2]
STEPS, EVERY = 40, 4


def _cmd(config: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
            "-m", "di2_trl.recipes.pretrain", "--config", str(config), *extra]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}


def _rank_pid(parent: int, rank: int) -> int | None:
    """The process below ``parent`` whose environment says RANK=``rank`` (a torchrun worker)."""
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            env = (d / "environ").read_bytes().split(b"\0")
            stat = (d / "stat").read_text()
        except OSError:
            continue
        if f"RANK={rank}".encode() in env and b"TORCHELASTIC_RUN_ID" in b"\0".join(env):
            # a descendant of this test's torchrun
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            while ppid > 1:
                if ppid == parent:
                    return int(d.name)
                try:
                    ppid = int((Path("/proc") / str(ppid) / "stat").read_text().rsplit(")", 1)[1].split()[1])
                except OSError:
                    break
    return None


def _latest_step(out: Path) -> int:
    import json

    try:
        return int(json.loads((out / "checkpoints" / "latest.json").read_text())["step"])
    except (OSError, ValueError, KeyError):
        return 0


@pytest.mark.slow
def test_a_killed_rank_ends_the_run_and_resume_gives_the_uninterrupted_weights(tmp_path: Path) -> None:
    data = make_synthetic_dataset(tmp_path / "ds", episodes_per_task=3, tasks=2, size=16)
    configs = {}
    for name in ("ref", "killed"):
        configs[name] = tmp_path / f"{name}.yaml"
        save_yaml(tiny_run(data, tmp_path / name, train={"steps": STEPS, "ckpt_every": EVERY, "val_every": EVERY,
                                                           "keep_checkpoints": 100}), configs[name])
    done = subprocess.run(_cmd(configs["ref"]), env=_env(), cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    out = tmp_path / "killed"
    proc = subprocess.Popen(_cmd(configs["killed"]), env=_env(), cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    killed = None
    deadline = time.monotonic() + 600
    while proc.poll() is None and time.monotonic() < deadline:
        if _latest_step(out) >= 2 * EVERY:
            killed = _rank_pid(proc.pid, 1)
            if killed is not None:
                os.kill(killed, signal.SIGKILL)
                break
        time.sleep(0.05)
    _, err = proc.communicate(timeout=300)
    assert killed is not None, "the run finished before rank 1 could be killed: make it longer"
    assert proc.returncode != 0 and not (out / "model").exists()
    assert "exitcode" in err and "-9" in err and "rank" in err  # torchrun names the failed rank and its signal
    assert _latest_step(out) < STEPS
    done = subprocess.run(_cmd(configs["killed"], "--resume"), env=_env(), cwd=REPO, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    got = load_file(str(out / "model" / "weights.safetensors"))
    want = load_file(str(tmp_path / "ref" / "model" / "weights.safetensors"))
    assert set(got) == set(want)
    for k in want:
        assert torch.equal(got[k], want[k]), k
