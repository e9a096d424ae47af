"""The action-chunk head: its chunk targets, its masked loss, ACT's temporal ensembling and receding horizon at
deployment (hand-computed), action normalisation, and the bad inputs the policy issue names."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from di2_trl import keys
from di2_trl.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from di2_trl.data.windows import action_chunks
from di2_trl.modules import tiny_config
from di2_trl.modules.chunk_head import ChunkActionHead, ChunkEnsembleHead, ensemble_weights
from di2_trl.modules.config import HeadConfig
from di2_trl.modules.head import PoseNorm
from di2_trl.objectives import ActionLoss
from di2_trl.policies import build_policy
from tests._di2_batch import frame_batch

CFG = tiny_config()


def chunk_cfg(k: int = 4, **head):
    return CFG.replace(components={"head": "chunk"}, head={**CFG.head.to_dict(), "chunk": k, **head})


def test_action_chunks_stay_in_their_episode():
    labels = torch.arange(5, dtype=torch.float32).unsqueeze(-1).expand(5, 7)  # row r has label r
    chunk, mask = action_chunks(labels, torch.tensor([0, 3]), torch.tensor([3, 2]), 3)
    assert chunk[:, :, 0].tolist() == [[0, 1, 2], [1, 2, 2], [2, 2, 2], [3, 4, 4], [4, 4, 4]]
    assert mask.tolist() == [[True, True, True], [True, True, False], [True, False, False],
                             [True, True, False], [True, False, False]]


def test_the_chunk_loss_is_l1_over_the_chunk_and_masks_steps_past_the_end():
    pose = torch.zeros(1, 2, 3, 6)
    logit = torch.zeros(1, 2, 3, 1)
    target = torch.full((1, 2, 3, 7), 0.5)
    chunk_mask = torch.tensor([[[True, True, False], [True, False, False]]])
    td = TensorDict({keys.POSE: pose, keys.GRIPPER_LOGIT: logit, keys.ACTION: torch.zeros(1, 2, 7),
                     keys.ACTION_CHUNK: target, keys.ACTION_CHUNK_MASK: chunk_mask}, [1, 2])
    out = ActionLoss(pose_loss="l1")(td)
    assert float(out["loss_pose"]) == pytest.approx(0.5)
    # the masked entries (past the episode's end) do not count, whatever their label
    td[keys.ACTION_CHUNK][0, 0, 2] = 100.0
    td[keys.ACTION_CHUNK][0, 1, 1:] = -100.0
    assert float(ActionLoss(pose_loss="l1")(td)["loss_pose"]) == pytest.approx(0.5)
    # the gripper: BCE(0, 1) = log 2 on the three valid entries, weighted 0.01
    assert float(out["loss_gripper"]) == pytest.approx(0.01 * math.log(2), rel=1e-5)
    huber = ActionLoss(pose_loss="huber")(td)["loss_pose"]  # Huber(0.5) = 0.5 · 0.5² = 0.125
    assert float(huber) == pytest.approx(0.125)


def test_ensemble_weights_are_acts_oldest_first():
    m, k = 0.5, 4
    w = ensemble_weights(torch.tensor([[3], [1], [4]]), k, m)
    # three valid rows (predicted 0, 1, 2 steps ago): the oldest (row 2) has i = 0
    raw = [math.exp(-m * 2), math.exp(-m * 1), 1.0, 0.0]
    assert w[0].tolist() == pytest.approx([r / sum(raw) for r in raw])
    assert w[1].tolist() == pytest.approx([1.0, 0.0, 0.0, 0.0])
    raw = [math.exp(-m * 3), math.exp(-m * 2), math.exp(-m * 1), 1.0]
    assert w[2].tolist() == pytest.approx([r / sum(raw) for r in raw])


class ScriptedChunks(nn.Module):
    """A chunk head whose chunk at step s has entry i = s/10 + i/100 on every pose dimension, gripper logit +5."""

    def __init__(self, k: int) -> None:
        super().__init__()
        self.chunk, self.in_dim, self.calls = k, 3, 0

    def last(self, window: torch.Tensor, n: torch.Tensor):
        s, self.calls = self.calls, self.calls + 1
        entry = s / 10 + torch.arange(self.chunk, dtype=torch.float32) / 100
        pose = entry.view(1, self.chunk, 1).expand(window.shape[0], self.chunk, 6)
        return pose, torch.full((window.shape[0], self.chunk, 1), 5.0)


def _run(head: ChunkEnsembleHead, steps: int) -> list[float]:
    td = TensorDict({keys.HEAD_IN: torch.zeros(1, 3)}, [1])
    out = []
    for t in range(steps):
        td.set(keys.IS_INIT, torch.tensor([[t == 0]]))
        head(td)
        out.append(float(td[keys.ACTION][0, 0]))
        for key in (keys.HISTORY_FEATURES, keys.HISTORY_LEN, keys.HISTORY_CHUNKS, keys.HISTORY_AGE):
            td.set(key, td.get(("next", *key)))
    return out


def test_temporal_ensembling_matches_the_hand_computed_average():
    k, m = 3, 0.1
    actions = _run(ChunkEnsembleHead(ScriptedChunks(k), window=2, m=m), 5)

    def expected(t: int) -> float:
        preds = [(s, s / 10 + (t - s) / 100) for s in range(max(0, t - k + 1), t + 1)]  # oldest first
        w = [math.exp(-m * i) for i in range(len(preds))]
        return sum(wi * p for wi, (_, p) in zip(w, preds, strict=True)) / sum(w)

    assert actions == pytest.approx([expected(t) for t in range(5)], abs=1e-6)


def test_receding_horizon_executes_each_plan_in_turn():
    actions = _run(ChunkEnsembleHead(ScriptedChunks(4), window=2, execute=2), 6)
    # plans at steps 0, 2, 4; each executed for two steps (entries 0, 1)
    assert actions == pytest.approx([0.0, 0.01, 0.2, 0.21, 0.4, 0.41], abs=1e-6)


def test_reset_clears_the_buffer_and_a_wrong_batch_is_refused():
    head = ChunkEnsembleHead(ScriptedChunks(3), window=2, m=0.0)
    _run(head, 3)
    again = _run(head, 1)  # is_init at its first step: no chunk of the last episode takes part
    assert again == pytest.approx([0.3])
    # a buffer primed for another chunk length (or batch) than this policy's
    td = TensorDict({keys.HEAD_IN: torch.zeros(2, 3), keys.HISTORY_CHUNKS: torch.zeros(2, 2, 2, 7)}, [2])
    with pytest.raises(ValueError, match="primer allocates"):
        head(td)


def test_bad_chunk_settings_are_refused():
    with pytest.raises(ValueError, match="chunk"):
        HeadConfig(chunk=0)
    with pytest.raises(ValueError, match="ensemble_m"):
        HeadConfig(ensemble_m=-1.0)
    with pytest.raises(ValueError, match=r"head.execute = 5 must be <= head.chunk = 4"):
        HeadConfig(chunk=4, execute=5)
    with pytest.raises(ValueError, match="m = -0.5 must be >= 0"):
        ChunkEnsembleHead(ScriptedChunks(3), window=2, m=-0.5)
    with pytest.raises(ValueError, match="6 values each"):
        HeadConfig(pose_low=(0.0,) * 5, pose_high=(1.0,) * 5)


def test_pose_normalisation_round_trips_and_a_still_dimension_gives_no_nan():
    norm = PoseNorm([-0.2, -0.1, 0.0, 0.3, 0.0, -1.0], [0.2, 0.3, 0.0, 0.5, 0.1, 1.0])  # dimension 2 never moves
    pose = torch.tensor([[0.1, 0.1, 0.0, 0.4, 0.05, 0.5]])
    n = norm.normalize(pose)
    assert torch.isfinite(n).all()
    assert n.tolist()[0] == pytest.approx([0.5, 0.0, 0.0, 0.0, 0.0, 0.5], abs=1e-6)
    assert norm.unnormalize(n)[0].tolist() == pytest.approx(pose[0].tolist())
    with pytest.raises(ValueError, match="low <= high"):
        PoseNorm([0.0] * 6, [-1.0] * 6)
    assert PoseNorm().normalize(pose) is pose  # no statistics: the identity (every older checkpoint)


def test_the_chunk_head_trains_and_deploys_in_a_policy(tmp_path):
    torch.manual_seed(0)
    cfg = chunk_cfg(4, pose_low=(-0.5,) * 6, pose_high=(0.5,) * 6)
    ch = build_policy("rgb", cfg)
    assert isinstance(ch.modules["head"], ChunkActionHead)
    deploy = ch.deploy.eval()
    td = frame_batch(cfg, 2, depth=False)
    deploy(td)
    assert td[keys.ACTION].shape == (2, 7) and torch.isfinite(td[keys.ACTION]).all()
    assert td[keys.ACTION][:, :6].abs().max() <= 0.5 + 1e-6  # tanh in [-1, 1], unnormalised to the data's range
    assert td["next", *keys.HISTORY_CHUNKS].shape == (2, 4, 4, 7)
    ck = save_checkpoint(tmp_path / "ck", ch)
    back = load_checkpoint(ck)
    assert back.cfg.head.pose_low == (-0.5,) * 6 and isinstance(back.modules["head"], ChunkActionHead)
    # an LSTM-head config asked of a chunk-head checkpoint: the mismatch names both
    with pytest.raises(CheckpointError, match=r"components.*chunk.*lstm|head.*chunk"):
        load_checkpoint(ck, cfg=cfg.replace(components={}))
    lstm = save_checkpoint(tmp_path / "lstm", build_policy("rgb", CFG))
    with pytest.raises(CheckpointError, match="lstm.*chunk|chunk.*lstm"):
        load_checkpoint(lstm, cfg=chunk_cfg(4))


def test_a_chunk_longer_than_a_step_limit_is_refused():
    from di2_trl.evaluation.runner import check_chunk_fits

    ch = build_policy("rgb", chunk_cfg(16))
    check_chunk_fits(ch, {"goal/open_drawer": 16}, "ck")
    with pytest.raises(ValueError, match=r"ck: head.chunk = 16 is longer than the step limit of \{'goal/x': 8\}"):
        check_chunk_fits(ch, {"goal/open_drawer": 200, "goal/x": 8}, "ck")
    check_chunk_fits(build_policy("rgb", CFG), {"goal/x": 1}, "ck")  # the LSTM head: one action per step


def test_evaluation_carries_the_chunk_state_from_step_to_step():
    """The rollout's policy wrapper writes back every recurrent-state key the chain writes: without the chunks and
    their age, deployment would act on the newest chunk alone (no ensembling)."""
    from di2_trl.evaluation.rollout import DeployedPolicy

    ch = build_policy("rgb", chunk_cfg(4))
    policy = DeployedPolicy(ch.deploy.eval())
    for key in (keys.HISTORY_FEATURES, keys.HISTORY_LEN, keys.HISTORY_CHUNKS, keys.HISTORY_AGE):
        assert ("next", *key) in policy.out_keys
    td = frame_batch(chunk_cfg(4), 1, depth=False)
    out = policy(td)
    assert out["next", *keys.HISTORY_CHUNKS].shape == (1, 4, 4, 7) and int(out["next", *keys.HISTORY_AGE]) == 1
