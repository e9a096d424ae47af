"""A Ray worker killed (SIGKILL) in the middle of an evaluation episode on a local cluster (issue 33 item 8):
its unfinished episodes rerun on fresh actors and the evaluation equals the in-process one."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from di2_trl.checkpoint import save_checkpoint
from di2_trl.evaluation.runner import EvalConfig, evaluate
from di2_trl.modules.config import tiny_config
from di2_trl.policies import build_policy

ray = pytest.importorskip("ray")

from di2_trl.evaluation.ray_backend import ray_session  # noqa: E402

TASKS = ["goal/open_drawer", "goal/close_drawer"]


@pytest.mark.slow
def test_eval_on_ray_with_a_worker_killed_mid_episode_gives_the_in_process_episodes(tmp_path: Path) -> None:
    marker = tmp_path / "killed"
    torch.manual_seed(0)
    cfg = tiny_config().replace(components={"head": {"target": "tests.helpers.dying_head:head",
                                                     "marker": str(marker), "driver": os.getpid(), "at": 5}})
    ckpt = save_checkpoint(tmp_path / "ck", build_policy("rgb", cfg, trust_code=True),
                           extra={"env": {"height": 32, "width": 32}})
    run = EvalConfig(trials=2, max_steps=10, progress=False, trust_code=True)
    serial = evaluate(ckpt, TASKS, tmp_path / "serial", run)
    assert not marker.exists()  # the driver's own head never kills
    with ray_session(num_cpus=2):
        res = evaluate(ckpt, TASKS, tmp_path / "ray", run.replace(backend="ray", ray_workers=2))
    assert marker.is_file(), "no worker was killed: the test tested nothing"
    assert int(marker.read_text()) != os.getpid()
    assert res.meta["complete"] and res.episodes == serial.episodes
    assert sorted(p.name for p in (tmp_path / "ray" / "episodes").iterdir()) == \
        sorted(p.name for p in (tmp_path / "serial" / "episodes").iterdir())
