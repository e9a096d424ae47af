"""The losses' formulas on hand-made numbers: the action loss (Huber with its δ, MSE, the gripper BCE and its
weight), the masked means (one valid frame, none), the align loss over cameras and CMKD's distillation term
(release: summed over the cameras). Complements tests/test_objectives.py, whose checks use δ = 1, no mask
or many valid frames."""

from __future__ import annotations

import math
import re

import pytest
import torch
from tensordict import TensorDict

from di2_trl import keys
from di2_trl.modules import tiny_config
from di2_trl.objectives import ActionLoss, AlignLoss, CMKDLoss, CodebookLoss, make_loss
from di2_trl.policies import build_policy

CAMS = ("front", "wrist")


def _huber(d: float, delta: float) -> float:
    return 0.5 * d * d if abs(d) < delta else delta * (abs(d) - 0.5 * delta)


def _bce(logit: float, y: float) -> float:
    s = 1 / (1 + math.exp(-logit))
    return -(y * math.log(s) + (1 - y) * math.log(1 - s))


def _action_td(mask: list[list[bool]] | None = None) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    td = TensorDict({}, batch_size=[2, 3])
    td[keys.POSE] = torch.rand(2, 3, 6, generator=g) * 2 - 1
    td[keys.GRIPPER_LOGIT] = torch.randn(2, 3, 1, generator=g) * 2
    td[keys.ACTION] = torch.rand(2, 3, 7, generator=g) * 2 - 1
    if mask is not None:
        td[keys.MASK] = torch.tensor(mask)
    return td


def _frame_terms(td: TensorDict, b: int, t: int, delta: float, pose_loss: str) -> tuple[float, float]:
    pose, target = td[keys.POSE][b, t].tolist(), td[keys.ACTION][b, t].tolist()
    per = [(_huber(p - y, delta) if pose_loss == "huber" else (p - y) ** 2) for p, y in zip(pose, target[:6],
                                                                                             strict=True)]
    y = 1.0 if target[6] > 0 else 0.0
    return sum(per) / 6, _bce(float(td[keys.GRIPPER_LOGIT][b, t, 0]), y)


@pytest.mark.parametrize("pose_loss, delta, weight", [("huber", 0.3, 0.01), ("huber", 1.0, 0.5), ("mse", 1.0, 0.01)])
def test_action_loss_by_hand(pose_loss, delta, weight):
    mask = [[False, True, True], [True, False, True]]
    td = _action_td(mask)
    frames = [(b, t) for b in range(2) for t in range(3) if mask[b][t]]
    terms = [_frame_terms(td, b, t, delta, pose_loss) for b, t in frames]
    out = ActionLoss(pose_loss=pose_loss, huber_delta=delta, gripper_weight=weight)(td)
    assert float(out["loss_pose"]) == pytest.approx(sum(p for p, _ in terms) / len(terms), rel=1e-5)
    assert float(out["loss_gripper"]) == pytest.approx(weight * sum(g for _, g in terms) / len(terms), rel=1e-5)


def test_action_loss_defaults_one_valid_frame_and_none():
    loss = ActionLoss()
    assert (loss.pose_loss, loss.huber_delta, loss.gripper_weight) == ("huber", 1.0, 0.01)
    td = _action_td([[False, False, True], [False, False, False]])
    pose, grip = _frame_terms(td, 0, 2, 1.0, "huber")
    out = loss(td)
    assert float(out["loss_pose"]) == pytest.approx(pose, rel=1e-5)  # a mean over one frame, not halved
    assert float(out["loss_gripper"]) == pytest.approx(0.01 * grip, rel=1e-5)
    out = loss(_action_td([[False] * 3] * 2))
    assert float(out["loss_pose"]) == 0.0 and float(out["loss_gripper"]) == 0.0  # no valid frame: 0, not NaN
    # no mask: every frame counts
    td = _action_td()
    terms = [_frame_terms(td, b, t, 1.0, "huber") for b in range(2) for t in range(3)]
    assert float(loss(td)["loss_pose"]) == pytest.approx(sum(p for p, _ in terms) / 6, rel=1e-5)


def _tokens(seed: int = 0, shape=(2, 3, 4, 5)) -> torch.Tensor:
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed))


def _masked_token_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> float:
    per = ((pred - target) ** 2).mean((-1, -2))  # one value per frame: mean over tokens and channels
    return float((per * mask).sum() / mask.sum())


def test_align_loss_is_the_camera_mean_of_the_masked_token_mse():
    mask = torch.tensor([[True, False, True], [False, False, True]])
    td = TensorDict({keys.MASK: mask}, batch_size=[2, 3])
    per_cam = []
    for i, c in enumerate(CAMS):
        td[keys.depth_pred_tokens(c)] = _tokens(2 * i)
        td[keys.depth_tokens(c)] = _tokens(2 * i + 1)
        per_cam.append(_masked_token_mse(_tokens(2 * i), _tokens(2 * i + 1), mask.float()))
    out = AlignLoss(CAMS)(td)
    assert float(out["loss_align"]) == pytest.approx(sum(per_cam) / 2, rel=1e-5)  # (1/cams)·Σ MSE


@pytest.mark.parametrize("reduction", ["sum", "mean"])
def test_cmkd_distillation_over_the_cameras(reduction):
    mask = torch.tensor([[True, True, False], [True, False, True]])
    td = _action_td(mask.tolist())
    per_cam = []
    for i, c in enumerate(CAMS):
        student = _tokens(10 + i).requires_grad_()
        teacher = _tokens(20 + i).requires_grad_()
        td[keys.rgb_tokens(c)] = student
        td[keys.depth_tokens(c)] = teacher
        per_cam.append(_masked_token_mse(student.detach(), teacher.detach(), mask.float()))
    out = CMKDLoss(CAMS, weight=2.0, camera_reduction=reduction)(td)
    # the release: weight·Σ_cams MSE (cmkd_loss_num + cmkd_loss_bin); "mean" divides by the cameras
    want = sum(per_cam) if reduction == "sum" else sum(per_cam) / len(CAMS)
    assert out["loss_kd"].item() == pytest.approx(2.0 * want, rel=1e-5)
    assert CMKDLoss(CAMS).weight == 1.0 and CMKDLoss(CAMS).camera_reduction == "sum"
    out["loss_kd"].backward()
    assert td[keys.rgb_tokens("front")].grad is not None and td[keys.depth_tokens("wrist")].grad is None


def test_each_stage_gets_its_loss():
    cfg = tiny_config()
    di2 = build_policy("di2", cfg)
    assert type(make_loss("di2", "align", di2)) is AlignLoss
    assert type(make_loss("di2", "codebook", di2)) is CodebookLoss
    for stage in ("warmup", "finetune"):
        assert type(make_loss("di2", stage, di2)) is ActionLoss
    cmkd = make_loss("cmkd", "baseline", build_policy("cmkd", cfg), weight=2.0, pose_loss="mse", gripper_weight=0.1)
    assert type(cmkd) is CMKDLoss and (cmkd.weight, cmkd.pose_loss, cmkd.gripper_weight) == (2.0, "mse", 0.1)
    assert type(make_loss("rgbd", "baseline", build_policy("rgbd", cfg))) is ActionLoss
    loss = make_loss("di2", "align", di2)
    assert loss.network is di2.train and loss.cameras == list(cfg.cameras)
    assert make_loss("rgb", "baseline", build_policy("rgb", cfg), huber_delta=0.5).huber_delta == 0.5


def test_a_renamed_mask_key_is_the_one_read():
    mask = torch.tensor([[True, False, True], [False, False, True]])
    td = _action_td()
    td["valid"] = mask  # no "mask" key: a loss that ignored the renamed key would average over every frame
    for i, c in enumerate(CAMS):
        td[keys.depth_pred_tokens(c)] = _tokens(2 * i)
        td[keys.depth_tokens(c)] = _tokens(2 * i + 1)
        td[keys.rgb_tokens(c)] = _tokens(2 * i)
    align = AlignLoss(CAMS)
    align.set_keys(mask="valid")
    per_cam = [_masked_token_mse(_tokens(2 * i), _tokens(2 * i + 1), mask.float()) for i in range(2)]
    assert align(td)["loss_align"].item() == pytest.approx(sum(per_cam) / 2, rel=1e-5)
    cmkd = CMKDLoss(CAMS)
    cmkd.set_keys(mask="valid")
    ref = CMKDLoss(CAMS)(td.clone().set(keys.MASK, mask))
    torch.testing.assert_close(cmkd(td)["loss_kd"], ref["loss_kd"])
    action = ActionLoss()
    action.set_keys(mask="valid")
    frames = [_frame_terms(td, b, t, 1.0, "huber") for b in range(2) for t in range(3) if mask[b, t]]
    assert action(td)["loss_pose"].item() == pytest.approx(sum(p for p, _ in frames) / len(frames), rel=1e-5)


def test_action_loss_rejects_a_label_of_the_wrong_width():
    td = _action_td()
    td[keys.ACTION] = td[keys.ACTION][..., :6]
    with pytest.raises(ValueError, match=r"'action' shape \[2, 3, 6\] does not match the prediction \[2, 3\] \+ \[7\]"):
        ActionLoss()(td)


def test_codebook_loss_logs_the_codebooks_statistics():
    td = TensorDict({keys.CODEBOOK_LOSS: torch.full((2,), 0.5),
                     keys.CODEBOOK_STATS: TensorDict({"perplexity": torch.full((2,), 3.0),
                                                      "dead_codes": torch.full((2,), 7.0)}, batch_size=[2])},
                    batch_size=[2])
    out = CodebookLoss()(td)
    assert {k: float(v) for k, v in out.items()} == {"loss_vq": 0.5, "perplexity": 3.0, "dead_codes": 7.0}


def test_without_a_network_a_loss_lists_the_keys_it_reads():
    assert AlignLoss(CAMS).in_keys == [(keys.TOKENS, "depth_pred"), (keys.TOKENS, "depth"), keys.MASK]
    assert CodebookLoss().in_keys == [keys.CODEBOOK_LOSS, keys.CODEBOOK_STATS]


def test_bad_input_errors_name_the_loss_the_key_and_the_shapes():
    full = _action_td()
    for key in (keys.POSE, keys.GRIPPER_LOGIT, keys.ACTION):
        with pytest.raises(KeyError, match=rf"^[\"']ActionLoss: missing input key {re.escape(repr(key))} \(run"):
            ActionLoss()(full.exclude(key))
    # L1 is a pose loss since the chunk head (ACT's, OpenVLA-OFT's); anything else is refused naming the three
    with pytest.raises(ValueError, match=r"^ActionLoss: pose_loss = 'l3' is not 'huber', 'mse' or 'l1'$"):
        ActionLoss(pose_loss="l3")
    td = TensorDict({keys.depth_pred_tokens("front"): _tokens(0), keys.depth_tokens("front"): _tokens(1)},
                    batch_size=[2, 3])
    for key in (keys.depth_pred_tokens("front"), keys.depth_tokens("front")):
        with pytest.raises(KeyError, match=rf"^[\"']AlignLoss: missing input key {re.escape(repr(key))} \(run"):
            AlignLoss(["front"])(td.exclude(key))
    td[keys.depth_tokens("front")] = _tokens(1, (2, 3, 4, 6))
    with pytest.raises(ValueError, match=r"^AlignLoss: \('tokens', 'depth_pred', 'front'\) \[2, 3, 4, 5\] vs "
                                         r"\('tokens', 'depth', 'front'\) \[2, 3, 4, 6\]$"):
        AlignLoss(["front"])(td)
    with pytest.raises(KeyError, match=r"^[\"']CMKDLoss: missing input key \('tokens', 'rgb', 'front'\)"):
        CMKDLoss(["front"])(full.update({keys.depth_tokens("front"): _tokens(1)}))
    with pytest.raises(TypeError, match=r"^CodebookLoss\(network=\.\.\.\) takes the training chain, got int \(the "
                                        r"codebook's loss and statistics are read from the TensorDict it writes\)$"):
        CodebookLoss(network=5)
    with pytest.raises(KeyError, match=r"^[\"']CodebookLoss: missing input key \('codebook', 'loss_vq'\)"):
        CodebookLoss()(TensorDict({}, batch_size=[2]))
    empty = TensorDict({keys.CODEBOOK_LOSS: torch.zeros(0)}, batch_size=[0])
    with pytest.raises(ValueError, match=r"^CodebookLoss: \('codebook', 'loss_vq'\) is empty"):
        CodebookLoss()(empty)
    stats = TensorDict({"perplexity": torch.zeros(0)}, batch_size=[0])
    with pytest.raises(ValueError, match=r"^CodebookLoss: \('codebook', 'stats', 'perplexity'\) is empty"):
        CodebookLoss()(TensorDict({keys.CODEBOOK_LOSS: torch.tensor(1.0), keys.CODEBOOK_STATS: stats}, batch_size=[]))


def test_losses_on_single_frames():
    # a [B] batch (no time dim): the token MSE averages each frame's tokens and channels, then the valid frames
    mask = torch.tensor([True, False, True])
    pred, target = _tokens(0, (3, 4, 5)), _tokens(1, (3, 4, 5))
    td = TensorDict({keys.depth_pred_tokens("front"): pred, keys.depth_tokens("front"): target, keys.MASK: mask},
                    batch_size=[3])
    expect = _masked_token_mse(pred, target, mask.float())
    assert AlignLoss(["front"])(td)["loss_align"].item() == pytest.approx(expect, rel=1e-5)


def test_losses_stay_on_the_inputs_device():
    # "meta" stands in for an accelerator on a CPU-only machine: a tensor made without device= lands on the
    # CPU, and mixing it with the inputs fails
    dev = torch.device("meta")
    td = TensorDict({keys.POSE: torch.zeros(2, 3, 6), keys.GRIPPER_LOGIT: torch.zeros(2, 3, 1),
                     keys.ACTION: torch.zeros(2, 3, 7)}, batch_size=[2, 3]).to(dev)
    assert ActionLoss()(td)["loss_pose"].device == dev  # no mask: all-ones weights
    td[keys.MASK] = torch.ones(2, 3, dtype=torch.bool, device=dev)
    assert ActionLoss()(td)["loss_gripper"].device == dev
    td[keys.depth_pred_tokens("front")] = torch.zeros(2, 3, 4, 5, device=dev)
    td[keys.depth_tokens("front")] = torch.zeros(2, 3, 4, 5, device=dev)
    assert AlignLoss(["front"])(td)["loss_align"].device == dev
