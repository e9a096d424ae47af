"""`di2 reproduce` killed (kill -9 of its process group) and rerun at a tiny scale (issue 33 item 8): the
rerun finishes the study, and its trained weights and evaluation episodes equal an uninterrupted study's."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from di2_trl.data.synthetic import make_synthetic_dataset
from di2_trl.recipes.train_stage import run_stage
from tests.test_recipes import tiny_run

REPO = Path(__file__).resolve().parents[2]
TASKS = ["object/red_can_in_basket", "goal/open_drawer"]


def _argv(out: Path, pre: Path) -> list[str]:
    return ["reproduce", "--no-progress", f"out_dir={out}", f"init_from={pre}", f"tasks={json.dumps(TASKS)}",
            "methods=[rgb,di2]", "demos=2", "size=32", "trials=1", "workers=1", "batch_size=2", "warmup_steps=2",
            "align_steps=2", "codebook_steps=1", "finetune_steps=2", "max_steps=3", "videos=0",
            "analysis_episodes=1", "closed_loop_trials=1", "noise_tasks=1", "noise_trials=1",
            "noise_severities=[0.0,1.0]"]


def _outputs(out: Path) -> dict[str, bytes]:
    """The study's weights and evaluation episodes (timings and paths aside)."""
    files = [*out.glob("train/**/model/weights.safetensors"), *out.glob("eval/**/episodes/*.json")]
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(files)}


@pytest.mark.slow
def test_reproduce_killed_then_rerun_equals_an_uninterrupted_study(tmp_path: Path, monkeypatch) -> None:
    from di2_trl.cli import main

    # every run of the comparison at one torch thread (the killed one is a subprocess with OMP_NUM_THREADS=1): the
    # thread rule (di2_trl.resources.torch_threads) honours it, and weights are only bit-equal at equal thread counts
    monkeypatch.setenv("OMP_NUM_THREADS", "1")

    data = make_synthetic_dataset(tmp_path / "syn", episodes_per_task=3, tasks=1, size=16)
    pre = run_stage(tiny_run(data, tmp_path / "pre", train={"steps": 2}))
    ref = tmp_path / "ref"
    assert main(_argv(ref, pre)) == 0
    out = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "di2_trl.cli", *_argv(out, pre)], cwd=REPO, env=env,
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline, killed = time.monotonic() + 900, False
    while proc.poll() is None and time.monotonic() < deadline:
        # after the first trained model, in the middle of the training phase
        if list(out.glob("train/**/model/weights.safetensors")):
            os.killpg(proc.pid, signal.SIGKILL)
            killed = True
            break
        time.sleep(0.05)
    proc.wait()
    assert killed, "the study finished before it could be killed"
    assert not (out / "RESULTS.md").exists()
    assert main(_argv(out, pre)) == 0
    got, want = _outputs(out), _outputs(ref)
    assert sorted(got) == sorted(want)
    assert any(k.startswith("train/") for k in got) and any(k.startswith("eval/") for k in got)
    assert {k for k in got if got[k] != want[k]} == set()
