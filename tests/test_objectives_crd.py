"""CRD with its memory bank (Tian et al., ICLR 2020) and CMKD summed over cameras: values computed by hand
from the formulas, the bank's negatives (other episodes only), its momentum update, its normalisation
constant, eval mode, and the bank as resumable loss state."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from di2_trl import keys
from di2_trl.objectives import CRD_EPS, CMKDLoss, CRDLoss

CAM = ["front"]


def _unit(*v: float) -> list[float]:
    n = math.sqrt(sum(x * x for x in v))
    return [x / n for x in v]


def _dot(a: list[float], b: list[float]) -> float:
    return sum(x * y for x, y in zip(a, b, strict=True))


def _crd(objective: str = "nce", **kw) -> CRDLoss:
    """2-d embeddings whose heads are the identity, one camera, one token per frame; a bank of 4 slots:
    episode 0 → slots 0, 1; episode 1 → slot 2; episode 2 → slot 3."""
    loss = CRDLoss(2, CAM, episodes={0: 2, 1: 1, 2: 1}, dim=2, temperature=0.5, negatives=3, momentum=0.25,
                   objective=objective, **kw)
    with torch.no_grad():
        for proj in (loss.student_proj, loss.teacher_proj):
            proj.weight.copy_(torch.eye(2))
            proj.bias.zero_()
        loss.memory_student.copy_(torch.tensor([_unit(1, 0), _unit(0, 1), _unit(1, 1), _unit(-1, 2)]))
        loss.memory_teacher.copy_(torch.tensor([_unit(2, 1), _unit(1, -1), _unit(-1, -1), _unit(0, 1)]))
        loss.z_student.fill_(2.0)
        loss.z_teacher.fill_(3.0)
    return loss


RGB = [[3.0, 4.0], [1.0, 0.0]]  # the two frames' RGB token (student), before normalisation
DEPTH = [[0.0, 2.0], [1.0, 1.0]]  # their depth token (teacher)


def _batch(episode=0, steps=(0, 1), mask=(True, True)) -> TensorDict:
    """One window of two frames: tokens [1, 2, K=1, 2], actions for the action terms."""
    td = TensorDict({}, batch_size=[1, 2])
    td[keys.rgb_tokens("front")] = torch.tensor([[[RGB[0]], [RGB[1]]]])
    td[keys.depth_tokens("front")] = torch.tensor([[[DEPTH[0]], [DEPTH[1]]]])
    td[keys.EPISODE] = torch.full((1, 2), episode)
    td[keys.STEP] = torch.tensor(steps).reshape(1, 2, 1)
    td[keys.MASK] = torch.tensor([list(mask)])
    td[keys.POSE] = torch.zeros(1, 2, 6)
    td[keys.GRIPPER_LOGIT] = torch.zeros(1, 2, 1)
    td[keys.ACTION] = torch.zeros(1, 2, 7)
    return td


MEM_S = [_unit(1, 0), _unit(0, 1), _unit(1, 1), _unit(-1, 2)]
MEM_T = [_unit(2, 1), _unit(1, -1), _unit(-1, -1), _unit(0, 1)]
NEG = [2, 3, 3]  # the window's negatives: slots of episodes 1 and 2


def _nce_by_hand(anchors, positives, negatives, z, tau=0.5, n=4) -> float:
    """CRD's eq. 18 / ContrastLoss: −(1/A)·Σ_i [log P⁺/(P⁺ + K/n) + Σ_k log (K/n)/(P⁻ + K/n)], P = exp(x/τ)/Z."""
    c = len(negatives) / n
    total = 0.0
    for a, p in zip(anchors, positives, strict=True):
        pp = math.exp(_dot(a, p) / tau) / z
        total += math.log(pp / (pp + c + CRD_EPS))
        for q in negatives:
            pq = math.exp(_dot(a, q) / tau) / z
            total += math.log(c / (pq + c + CRD_EPS))
    return -total / len(anchors)


def _infonce_by_hand(anchors, positives, negatives, tau=0.5) -> float:
    total = 0.0
    for a, p in zip(anchors, positives, strict=True):
        e = [math.exp(_dot(a, p) / tau)] + [math.exp(_dot(a, q) / tau) for q in negatives]
        total += -math.log(e[0] / sum(e))
    return total / len(anchors)


def test_crd_nce_value_by_hand():
    s = [_unit(*RGB[0]), _unit(*RGB[1])]
    t = [_unit(*DEPTH[0]), _unit(*DEPTH[1])]
    # the student anchor meets the teacher memory (positive: its own slots 0, 1) and vice versa; the scores
    # are taken from the bank before this batch's update
    want_s = _nce_by_hand(s, [MEM_T[0], MEM_T[1]], [MEM_T[i] for i in NEG], z=2.0)
    want_t = _nce_by_hand(t, [MEM_S[0], MEM_S[1]], [MEM_S[i] for i in NEG], z=3.0)
    got = _crd().contrastive(_batch(), negatives=torch.tensor([NEG]))  # CRD's contrast_idx: fixed negatives
    assert float(got["student"].detach()) == pytest.approx(want_s, rel=1e-5)
    assert float(got["teacher"].detach()) == pytest.approx(want_t, rel=1e-5)
    # forward: weight·(student + teacher) under loss_crd, with the action terms beside it
    loss = _crd(weight=0.7)
    loss.sample_negatives = lambda ordinal: torch.tensor([NEG])  # type: ignore[method-assign]
    out = loss(_batch())
    assert float(out["loss_crd"].detach()) == pytest.approx(0.7 * (want_s + want_t), rel=1e-5)
    assert {"loss_pose", "loss_gripper", "crd_student", "crd_teacher"} <= set(out.keys())


def test_crd_infonce_value_by_hand():
    loss = _crd("infonce")
    got = loss.contrastive(_batch(), negatives=torch.tensor([NEG]))
    s = [_unit(*RGB[0]), _unit(*RGB[1])]
    t = [_unit(*DEPTH[0]), _unit(*DEPTH[1])]
    want_s = _infonce_by_hand(s, [MEM_T[0], MEM_T[1]], [MEM_T[i] for i in NEG])
    want_t = _infonce_by_hand(t, [MEM_S[0], MEM_S[1]], [MEM_S[i] for i in NEG])
    assert float(got["student"].detach()) == pytest.approx(want_s, rel=1e-5)
    assert float(got["teacher"].detach()) == pytest.approx(want_t, rel=1e-5)


def test_momentum_update_of_the_frames_slots_only():
    loss = _crd()
    loss.contrastive(_batch(), negatives=torch.tensor([NEG]))
    for mem, new, old in ((loss.memory_student, RGB, MEM_S), (loss.memory_teacher, DEPTH, MEM_T)):
        for slot in (0, 1):  # normalise(momentum·slot + (1 − momentum)·embedding), momentum 0.25
            v = [0.25 * o + 0.75 * e for o, e in zip(old[slot], _unit(*new[slot]), strict=True)]
            torch.testing.assert_close(mem[slot], torch.tensor(_unit(*v)))
        torch.testing.assert_close(mem[2:], torch.tensor(old[2:]))  # other episodes' slots are untouched
    # a masked (padding) frame neither counts nor updates its slot
    loss = _crd()
    got = loss.contrastive(_batch(mask=(False, True)), negatives=torch.tensor([NEG]))
    want = _nce_by_hand([_unit(*RGB[1])], [MEM_T[1]], [MEM_T[i] for i in NEG], z=2.0)
    assert float(got["student"].detach()) == pytest.approx(want, rel=1e-5)
    torch.testing.assert_close(loss.memory_student[0], torch.tensor(MEM_S[0]))


def test_normalisation_constant_is_fixed_at_the_first_training_batch():
    loss = _crd()
    with torch.no_grad():
        loss.z_student.fill_(-1.0)
        loss.z_teacher.fill_(-1.0)
    loss.contrastive(_batch(), negatives=torch.tensor([NEG]))
    s = [_unit(*RGB[0]), _unit(*RGB[1])]
    # Z = mean of exp(score/τ) over the [A, K+1] scores, times the bank size n (CRD's ContrastMemory)
    scores = [_dot(a, MEM_T[p]) for a, p in zip(s, (0, 1), strict=True)] + [_dot(a, MEM_T[i]) for a in s for i in NEG]
    want = sum(math.exp(x / 0.5) for x in scores) / len(scores) * 4
    assert float(loss.z_student) == pytest.approx(want, rel=1e-5)
    z = float(loss.z_student)
    loss.contrastive(_batch(), negatives=torch.tensor([NEG]))
    assert float(loss.z_student) == z  # then it stays


def test_eval_updates_nothing_and_held_out_frames_take_the_current_embedding():
    loss = _crd().eval()
    before = {k: v.clone() for k, v in loss.own_state_dict().items()}
    got = loss.contrastive(_batch(episode=9, steps=(0, 1)), negatives=torch.tensor([NEG]))
    s = [_unit(*RGB[0]), _unit(*RGB[1])]
    t = [_unit(*DEPTH[0]), _unit(*DEPTH[1])]
    assert float(got["student"].detach()) == pytest.approx(_nce_by_hand(s, t, [MEM_T[i] for i in NEG], z=2.0), rel=1e-5)
    for k, v in loss.own_state_dict().items():
        assert torch.equal(v, before[k]), k
    # in training, a frame outside the bank is a wiring error, as is a step past its episode's slots
    with pytest.raises(KeyError, match=r"episodes \[9\] have no memory-bank slot"):
        _crd()(_batch(episode=9))
    with pytest.raises(ValueError, match="step_count.* = 2 of episode 0 is outside its 2"):
        _crd()(_batch(steps=(1, 2)))


def test_negatives_come_uniformly_from_the_other_episodes_only():
    loss = CRDLoss(4, CAM, episodes={3: 5, 7: 3, 8: 4}, negatives=3000)  # slots 0-4, 5-7, 8-11
    torch.manual_seed(0)
    neg = loss.sample_negatives(torch.tensor([0, 1, 2, -1]))
    assert neg.shape == (4, 3000)
    own = [set(range(0, 5)), set(range(5, 8)), set(range(8, 12)), set()]
    for row, mine in zip(neg.tolist(), own, strict=True):
        assert set(row) == set(range(12)) - mine  # never its own episode, every other slot drawn
    counts = torch.bincount(neg[0], minlength=12)[5:].float()
    assert counts.min() > 0.8 * counts.mean()  # uniform over the 7 other slots
    with pytest.raises(ValueError, match=">= 2 episodes"):
        CRDLoss(4, CAM, episodes={0: 10})


def test_the_bank_is_resumable_loss_state():
    a = _crd()
    a.contrastive(_batch(), negatives=torch.tensor([NEG]))
    state = a.own_state_dict()
    assert {"memory_student", "memory_teacher", "z_student", "z_teacher", "bank_episode", "bank_start",
            "bank_length", "student_proj.weight"} <= set(state)
    b = CRDLoss(2, CAM, episodes={0: 2, 1: 1, 2: 1}, dim=2)
    b.load_own_state_dict(state)
    for k, v in state.items():
        assert torch.equal(b.own_state_dict()[k], v), k
    other = CRDLoss(2, CAM, episodes={0: 2, 1: 1, 5: 1}, dim=2)
    with pytest.raises(ValueError, match="another layout"):
        other.load_own_state_dict(state)


def test_window_batches_carry_what_the_bank_needs(tmp_path):
    """The window sampler's batches carry each frame's episode and step: CRD runs on them as they come."""
    from di2_trl.data.storage import open_dataset
    from di2_trl.data.synthetic import make_synthetic_dataset
    from di2_trl.data.windows import WindowConfig, make_window_buffer, split_episodes

    ds = open_dataset(make_synthetic_dataset(tmp_path / "d", episodes_per_task=3, tasks=2, size=16))
    train, _ = split_episodes(ds, 0.34, 0)
    buf = make_window_buffer(ds, train, WindowConfig(window=4, stride=2, pad=3, batch_size=3))
    lengths = ds.episode_bounds()[1]
    loss = CRDLoss(8, CAM, episodes={e: int(lengths[e]) for e in train}, negatives=16)
    torch.manual_seed(0)
    for _ in range(3):
        td = buf.sample()
        td[keys.rgb_tokens("front")] = torch.randn(*td.batch_size, 2, 8)
        td[keys.depth_tokens("front")] = torch.randn(*td.batch_size, 2, 8)
        slot, ordinal = loss.slots(td, td.batch_size)
        valid = td[keys.MASK]
        rows = td["index"]  # the dataset rows the sampler drew: slot = bank start of the episode + step
        starts = ds.episode_bounds()[0]
        for w in range(td.shape[0]):
            for i in range(td.shape[1]):
                if valid[w, i]:
                    e = int(td[keys.EPISODE][w, i])
                    j = train.index(e)
                    assert int(slot[w, i]) == sum(int(lengths[x]) for x in train[:j]) + int(rows[w, i] - starts[e])
        out = loss.contrastive(td)
        assert torch.isfinite(out["student"]) and torch.isfinite(out["teacher"])


def test_cmkd_sums_the_cameras_by_hand():
    g = torch.Generator().manual_seed(0)
    td = TensorDict({}, batch_size=[2, 1])
    for c in keys.CAMERAS:
        td[keys.rgb_tokens(c)] = torch.randn(2, 1, 2, 3, generator=g, requires_grad=True)
        td[keys.depth_tokens(c)] = torch.randn(2, 1, 2, 3, generator=g)
    td[keys.POSE] = torch.zeros(2, 1, 6)
    td[keys.GRIPPER_LOGIT] = torch.zeros(2, 1, 1)
    td[keys.ACTION] = torch.zeros(2, 1, 7)
    td[keys.MASK] = torch.tensor([[True], [False]])  # only the first window's frame counts

    def mse(c: str) -> float:  # mean over the valid frame's 2 tokens × 3 dims
        a, b = td[keys.rgb_tokens(c)][0, 0].tolist(), td[keys.depth_tokens(c)][0, 0].tolist()
        return sum((x - y) ** 2 for ra, rb in zip(a, b, strict=True) for x, y in zip(ra, rb, strict=True)) / 6

    want = mse("front") + mse("wrist")
    assert float(CMKDLoss(keys.CAMERAS, weight=0.5)(td)["loss_kd"].detach()) == pytest.approx(0.5 * want, rel=1e-6)
    mean = CMKDLoss(keys.CAMERAS, camera_reduction="mean")(td)["loss_kd"]
    assert float(mean.detach()) == pytest.approx(want / 2, rel=1e-6)
    with pytest.raises(ValueError, match="camera_reduction"):
        CMKDLoss(keys.CAMERAS, camera_reduction="max")  # type: ignore[arg-type]
