"""Loss values on hand-made inputs, masking, stop-gradients and the modality dropout."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from di2_trl import keys
from di2_trl.modules import VisualTokens, tiny_config
from di2_trl.modules.fusion import DEPTH_ONLY, RGB_ONLY, RGBD, VisualTokensModule
from di2_trl.objectives import (
    ActionLoss,
    AlignLoss,
    CMKDLoss,
    CodebookLoss,
    CRDLoss,
    ModalityDropout,
    make_loss,
    total_loss,
)
from di2_trl.policies import build_policy
from tests._di2_batch import window_batch

CFG = tiny_config()


def _pred_td(B=2, T=3, mask=None):
    g = torch.Generator().manual_seed(0)
    td = TensorDict({}, batch_size=[B, T])
    td[keys.POSE] = torch.rand(B, T, 6, generator=g) * 2 - 1
    td[keys.GRIPPER_LOGIT] = torch.randn(B, T, 1, generator=g)
    td[keys.ACTION] = torch.rand(B, T, 7, generator=g) * 2 - 1
    if mask is not None:
        td[keys.MASK] = mask
    return td


def test_action_loss_huber_bce_and_mask():
    mask = torch.tensor([[False, True, True], [True, True, True]])
    td = _pred_td(mask=mask)
    out = ActionLoss()(td)
    m = mask
    pose = F.huber_loss(td[keys.POSE][m], td[keys.ACTION][m][:, :6])
    grip = F.binary_cross_entropy_with_logits(td[keys.GRIPPER_LOGIT][m], (td[keys.ACTION][m][:, 6:] > 0).float())
    torch.testing.assert_close(out["loss_pose"], pose)
    torch.testing.assert_close(out["loss_gripper"], 0.01 * grip)
    mse = ActionLoss(pose_loss="mse")(td)["loss_pose"]
    torch.testing.assert_close(mse, F.mse_loss(td[keys.POSE][m], td[keys.ACTION][m][:, :6]))
    torch.testing.assert_close(total_loss(out), pose + 0.01 * grip)
    with pytest.raises(KeyError, match="pred"):
        ActionLoss()(TensorDict({}, batch_size=[2]))


def _token_td(B=4, T=2, K=3, D=8):
    td = TensorDict({}, batch_size=[B, T])
    for c in CFG.cameras:
        td[keys.rgb_tokens(c)] = torch.randn(B, T, K, D, requires_grad=True)
        td[keys.depth_tokens(c)] = torch.randn(B, T, K, D, requires_grad=True)
        td[keys.depth_pred_tokens(c)] = torch.randn(B, T, K, D, requires_grad=True)
    return td


def test_align_loss_value_and_stop_gradient():
    td = _token_td()
    out = AlignLoss(CFG.cameras)(td)
    expect = sum(F.mse_loss(td[keys.depth_pred_tokens(c)], td[keys.depth_tokens(c)]) for c in CFG.cameras) / 2
    torch.testing.assert_close(out["loss_align"], expect)
    out["loss_align"].backward()
    assert td[keys.depth_pred_tokens("front")].grad is not None
    assert td[keys.depth_tokens("front")].grad is None


def test_cmkd_loss_stop_gradient_on_teacher():
    td = _token_td()
    td.update(_pred_td(4, 2))
    out = CMKDLoss(CFG.cameras)(td)
    expect = sum(F.mse_loss(td[keys.rgb_tokens(c)], td[keys.depth_tokens(c)]) for c in CFG.cameras)  # release: summed
    torch.testing.assert_close(out["loss_kd"], expect)
    out["loss_kd"].backward()
    assert td[keys.rgb_tokens("front")].grad is not None and td[keys.depth_tokens("front")].grad is None


def test_crd_infonce():
    td = _token_td(B=8, T=1, D=CFG.width)
    td.update(_pred_td(8, 1))
    crd = CRDLoss(CFG.width, CFG.cameras)
    assert crd.student_proj.out_features == 128 and crd.temperature == 0.07
    loss = crd(td)["loss_crd"]
    assert torch.isfinite(loss) and loss > 0
    # with student = teacher and identical projections, positives dominate: loss far below log(N)
    for c in CFG.cameras:
        td[keys.depth_tokens(c)] = td[keys.rgb_tokens(c)].detach()
    crd.teacher_proj.load_state_dict(crd.student_proj.state_dict())
    assert crd(td)["loss_crd"] < 0.5 * math.log(8)


def test_codebook_loss_reports_usage():
    ch = build_policy("di2", CFG)
    out = CodebookLoss(ch.train)(window_batch(CFG, 2, 4))
    assert out["loss_vq"] > 0
    assert {"perplexity", "used_codes", "dead_codes"} <= set(out.keys())


def test_codebook_loss_is_the_codebooks_own_loss_read_from_the_tensordict():
    ch = build_policy("di2", CFG)
    ch.train.eval()  # no re-initialisation: the codebook is the same before and after the chain
    td = ch.train(window_batch(CFG, 2, 4))
    cb = ch.modules["codebook"]
    z = torch.cat([td[keys.depth_tokens(c)].reshape(-1, CFG.width) for c in CFG.cameras])
    zq = cb.embed[torch.cat([td[keys.codebook_index(c)].reshape(-1) for c in CFG.cameras])]
    expect = CFG.codebook.beta * ((z - zq) ** 2).mean() + ((zq - z) ** 2).mean()  # METHOD.md's VQ loss
    out = CodebookLoss()(td)  # no network: reads what the chain wrote
    torch.testing.assert_close(out["loss_vq"], expect)
    assert td[keys.CODEBOOK_LOSS].shape == td.batch_size  # a batch-level scalar, broadcast
    # it is whatever the TensorDict holds (the loss calls nothing on the codebook), renamed with set_keys
    td2 = TensorDict({("mine", "vq"): torch.full((2, 4), 3.0)}, batch_size=[2, 4])
    loss = CodebookLoss()
    with pytest.raises(KeyError, match="codebook"):
        loss(td2)
    loss.set_keys(loss_vq=("mine", "vq"))
    assert float(loss(td2)["loss_vq"]) == 3.0


def test_losses_declare_their_keys_torchrl_style():
    td = _pred_td()
    loss = ActionLoss()
    assert loss.tensor_keys.pose == keys.POSE and loss.default_keys().mask == keys.MASK
    renamed = td.rename_key_(keys.POSE, ("mine", "pose"))
    with pytest.raises(KeyError, match="pred"):
        loss(renamed)
    loss.set_keys(pose=("mine", "pose"))
    torch.testing.assert_close(loss(renamed)["loss_pose"], ActionLoss()(_pred_td())["loss_pose"])
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(posee="x")
    # per-camera keys are prefixes: camera c reads (*prefix, c)
    tk = _token_td()
    ref = AlignLoss(CFG.cameras)(tk)["loss_align"]
    for c in CFG.cameras:
        tk.rename_key_(keys.depth_pred_tokens(c), ("other", c))
    al = AlignLoss(CFG.cameras)
    al.set_keys(depth_pred="other")
    torch.testing.assert_close(al(tk)["loss_align"], ref)
    assert set(CRDLoss(CFG.width).tensor_keys.__dataclass_fields__) >= {"pose", "student", "teacher", "mask"}


def test_losses_own_the_network_they_train():
    ch = build_policy("crd", CFG)
    loss = make_loss("crd", "baseline", ch)
    policy = {id(p) for p in ch.modules.parameters()}
    assert policy <= {id(p) for p in loss.parameters()}  # registered submodule, not a hidden list
    assert loss.network is ch.train and any(k.startswith("network.") for k in loss.state_dict())
    # its own parameters are the projections only, in registration order
    assert [id(p) for p in loss.own_parameters()] == [id(p) for p in (*loss.student_proj.parameters(),
                                                                        *loss.teacher_proj.parameters())]
    own = loss.own_state_dict()
    assert sorted(own) == ["student_proj.bias", "student_proj.weight", "teacher_proj.bias", "teacher_proj.weight"]
    other = make_loss("crd", "baseline", build_policy("crd", CFG))
    other.load_own_state_dict(own)
    torch.testing.assert_close(other.student_proj.weight, loss.student_proj.weight)
    with pytest.raises(KeyError, match="missing"):
        other.load_own_state_dict({})
    assert make_loss("rgb", "baseline", build_policy("rgb", CFG)).own_state_dict() == {}


def test_a_loss_wraps_in_ddp(tmp_path):
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel as DDP

    from di2_trl.policies import set_trainable
    from tests._di2_batch import open_gates

    torch.manual_seed(0)
    ch = build_policy("crd", CFG)
    open_gates(ch)
    ch.train.train()
    params = set_trainable(ch, "baseline")
    loss = make_loss("crd", "baseline", ch)
    batch = window_batch(CFG, 3, 4)
    ref = total_loss(loss(batch.clone()))
    ref.backward()
    ref_grads = [p.grad.clone() for p in params]
    for p in (*params, *loss.own_parameters()):
        p.grad = None
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'pg'}", rank=0, world_size=1)
    try:
        ddp = DDP(loss)  # every trainable parameter is the loss's: DDP averages their gradients
        assert {id(p) for p in (*params, *loss.own_parameters())} <= {id(p) for p in ddp.parameters()}
        out = total_loss(ddp(batch.clone()))
        torch.testing.assert_close(out, ref)
        out.backward()
        for p, g in zip(params, ref_grads, strict=True):
            torch.testing.assert_close(p.grad, g)
        assert all(p.grad is not None for p in loss.own_parameters())
    finally:
        dist.destroy_process_group()


def test_modality_dropout_fractions_and_masks():
    torch.manual_seed(0)
    drop = ModalityDropout(0.3, 0.3, like=keys.rgb_tokens("front"))
    td = TensorDict({keys.rgb_tokens("front"): torch.zeros(20000, 3, 1, 1)}, batch_size=[20000, 3])
    mod = drop(td)[keys.MODALITY]
    assert (mod == mod[:, :1]).all()  # constant over the window
    frac = torch.bincount(mod[:, 0], minlength=3).float() / 20000
    torch.testing.assert_close(frac, torch.tensor([0.3, 0.3, 0.4]), atol=0.015, rtol=0)
    drop.eval()
    assert (drop(td)[keys.MODALITY] == RGBD).all()
    # the masks the fusion sees, and MM Prompt's prompt token per case
    core = VisualTokens(["rgb/front", "depth/front"], 4, prompts=True)
    vt = VisualTokensModule(core, {"rgb/front": keys.rgb_tokens("front"), "depth/front": keys.depth_tokens("front")},
                            use_modality=True)
    td = TensorDict({keys.rgb_tokens("front"): torch.zeros(3, 2, 4), keys.depth_tokens("front"): torch.zeros(3, 2, 4),
                     keys.MODALITY: torch.tensor([RGB_ONLY, DEPTH_ONLY, RGBD])}, batch_size=[3])
    vt(td)
    assert td[keys.VISUAL_MASK].tolist() == [[True, True, True, False, False], [True, False, False, True, True],
                                             [True] * 5]
    for i in range(3):
        torch.testing.assert_close(td[keys.VISUAL_TOKENS][i, 0], core.prompts[i, 0])


def test_action_loss_learns_the_expert_action_when_the_demos_are_noisy():
    td = _pred_td()
    clean = ActionLoss()(td)["loss_pose"]
    td[keys.EXPERT_ACTION] = torch.cat([td[keys.POSE], td[keys.ACTION][..., 6:]], -1).detach()
    out = ActionLoss()(td)
    assert float(out["loss_pose"]) == 0.0 and float(clean) > 0  # the label is the expert's, not the executed one
