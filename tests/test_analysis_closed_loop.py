"""The closed-loop action error: the real-depth path shadows the executed RGB-only path with its own
rolling window along the policy's own rollouts (real env, the one rollout driver)."""

from __future__ import annotations

import json

import pytest
import torch

from di2_trl import keys
from di2_trl.checkpoint import save_checkpoint
from di2_trl.evaluation.analysis_actions import continuous_action
from di2_trl.evaluation.analysis_closed_loop import (
    EXECUTED,
    REAL_DEPTH,
    SHADOW_LEN,
    ShadowedPolicy,
    closed_loop_action_error,
    shadowed_primer,
)
from di2_trl.evaluation.analysis_replay import replay
from di2_trl.evaluation.rollout import collect_episodes
from di2_trl.modules.config import tiny_config
from di2_trl.policies import build_policy
from tests._di2_batch import open_gates

ENV = {"height": 16, "width": 16}
TASK = "spatial/bowl_behind_plate"


@pytest.fixture(scope="module")
def cks(tmp_path_factory):
    root = tmp_path_factory.mktemp("closed_loop")
    torch.manual_seed(0)
    out = {}
    for v in ("di2", "di2_no_dac", "rgb"):
        ch = build_policy(v, tiny_config())
        open_gates(ch)  # a random init has closed gates: the actions would ignore the depth tokens
        out[v] = save_checkpoint(root / v, ch, extra={"env": ENV})
    return out


def _rollout(chains, executed, shadow, steps=4):
    from di2_trl import envs

    seed = envs.get_task(TASK).eval_seeds[0]
    env_cfg = {**ENV, "max_steps": steps}
    runs = collect_episodes([(TASK, seed)], shadowed_primer(chains.make_tensordict_primer()),
                            ShadowedPolicy(executed, shadow), env_cfg=env_cfg, max_steps=steps, modality="rgbd",
                            depth_noise=0.0, noise_seed=0, workers=1, backend="parallel_env")
    trajs = list(runs)
    assert len(trajs) == 1
    return trajs[0]


def test_the_shadow_keeps_its_own_window_and_matches_an_open_loop_replay(cks):
    from di2_trl.checkpoint import load_checkpoint

    ch = load_checkpoint(cks["di2"], from_cache=False)
    ch.modules.eval()
    # the same chain as executed and shadow: identical windows give identical actions at every step
    same = _rollout(ch, ch.deploy, ch.deploy)
    torch.testing.assert_close(same.get(EXECUTED), same.get(REAL_DEPTH), rtol=0, atol=0)
    assert same.get(("next", *SHADOW_LEN)).flatten().tolist() == [1, 2, 3, 4]  # the shadow's window grows
    # the real pair: the recorded actions are those the two chains give on the rollout's frames, replayed
    traj = _rollout(ch, ch.deploy, ch.deploy_rgbd)
    assert traj.shape[0] == 4 and keys.depth("front") in traj.keys(True)  # the env rendered depth
    instruction = traj.get(keys.INSTRUCTION)
    instruction = instruction if isinstance(instruction, str) else instruction.tolist()[0]
    out = replay({"exec": ch.deploy, "real": ch.deploy_rgbd}, traj, instruction,
                 {"exec": [keys.POSE, keys.GRIPPER_LOGIT], "real": [keys.POSE, keys.GRIPPER_LOGIT]})
    torch.testing.assert_close(traj.get(EXECUTED), continuous_action(out["exec"]))
    torch.testing.assert_close(traj.get(REAL_DEPTH), continuous_action(out["real"]))
    assert float((traj.get(EXECUTED) - traj.get(REAL_DEPTH)).norm(dim=-1).max()) > 0  # predicted ≠ real depth


def test_closed_loop_action_error_files_and_refusals(cks, tmp_path):
    r = closed_loop_action_error([cks["di2"], cks["di2_no_dac"]], [TASK], tmp_path / "cl", trials=1, max_steps=3,
                                 progress=False)
    assert set(r["summary"]) == {"di2: DCM + DAC", "di2_no_dac: DCM alone"}
    for name, s in r["summary"].items():
        assert s["steps"] == 3 and s["episodes"] == 1 and s["mean"] > 0
        assert [len(c) for c in r["per_step"][name]] == [3]
        assert s["mean"] == pytest.approx(sum(r["per_step"][name][0]) / 3)
    saved = json.loads((tmp_path / "cl" / "closed_loop.json").read_text())
    assert saved["tasks"] == [TASK] and [e["init_seed"] for e in saved["episodes"]["di2: DCM + DAC"]][0] >= 0
    assert "| di2: DCM + DAC |" in (tmp_path / "cl" / "closed_loop.md").read_text()
    assert (tmp_path / "cl" / "closed_loop.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="predicts no depth"):
        closed_loop_action_error([cks["rgb"]], [TASK], tmp_path / "x", progress=False)
    with pytest.raises(ValueError, match="trials must be"):
        closed_loop_action_error([cks["di2"]], [TASK], tmp_path / "y", trials=0, progress=False)
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_cli_analyze_closed_loop(cks, tmp_path, capsys):
    from di2_trl.cli import main

    assert main(["analyze", "closed-loop", str(cks["di2"]), "--task", TASK, "--trials", "1", "--max-steps", "2",
                 "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    assert "closed-loop action error" in capsys.readouterr().out
    assert (tmp_path / "o" / "closed_loop.json").is_file()
