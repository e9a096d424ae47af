"""CRD's defaults (Tian et al.'s), its argument bounds, the bank's initialisation, the unset normalisation
constant, the no-valid-frame and held-out branches, the negatives' independence across windows, and the
errors that name what is wrong — the edges the formula tests of test_objectives_crd.py leave open
(written against the survivors of a mutmut run over objectives.py, docs/TRAINING.md)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch

from di2_trl import keys
from di2_trl.modules.config import DCMConfig
from di2_trl.modules.dcm import MLPCompletion
from di2_trl.objectives import ActionLoss, CRDLoss, make_loss
from tests.test_objectives_crd import CAM, NEG, _batch, _crd


def test_defaults_are_those_of_crd():
    loss = CRDLoss(4, CAM)  # what a loss built without options runs with (not only what its signature says)
    got = {"dim": loss.student_proj.out_features, "teacher_dim": loss.teacher_proj.out_features,
           "temperature": loss.temperature, "negatives": loss.negatives, "momentum": loss.momentum,
           "objective": loss.objective, "weight": loss.weight}
    assert got == {"dim": 128, "teacher_dim": 128, "temperature": 0.07, "negatives": 4096, "momentum": 0.5,
                   "objective": "nce", "weight": 1.0}


@pytest.mark.parametrize("bad", [{"temperature": 0.0}, {"temperature": -0.1}, {"negatives": 0},
                                 {"momentum": 1.0}, {"momentum": -0.01}, {"momentum": 1.5}])
def test_out_of_range_arguments_are_refused_naming_them(bad):
    with pytest.raises(ValueError, match=r"need temperature > 0, negatives >= 1, 0 <= momentum < 1; got"):
        CRDLoss(4, CAM, **bad)


def test_boundary_arguments_are_accepted():
    for ok in ({"temperature": 1e-3}, {"negatives": 1}, {"momentum": 0.0}, {"momentum": 0.999}):
        CRDLoss(4, CAM, **ok)
    CRDLoss(4, CAM, episodes={0: 1, 5: 1})  # two episodes of one frame: the smallest bank
    with pytest.raises(ValueError, match="objective = 'ce' is not 'nce' or 'infonce'"):
        CRDLoss(4, CAM, objective="ce")
    with pytest.raises(ValueError, match=r">= 2 episodes of >= 1 frame .*\{0: 2, 1: 0\}"):
        CRDLoss(4, CAM, episodes={0: 2, 1: 0})


def test_the_bank_starts_uniform_in_plus_minus_one_over_sqrt_dim_over_three():
    loss = CRDLoss(4, CAM, episodes={0: 3000, 1: 3000}, dim=12)  # stdv = 1/√(12/3) = 0.5
    for mem in (loss.memory_student, loss.memory_teacher):
        assert mem.shape == (6000, 12)
        assert -0.5 <= float(mem.min()) < -0.499 and 0.499 < float(mem.max()) <= 0.5
        assert abs(float(mem.mean())) < 0.01


def test_a_fresh_bank_has_no_normalisation_constant_until_its_first_training_batch():
    loss = CRDLoss(2, CAM, episodes={0: 2, 1: 1, 2: 1}, dim=2, temperature=0.5, negatives=3)
    assert float(loss.z_student) < 0 and float(loss.z_teacher) < 0  # unset
    loss.eval()
    loss.contrastive(_batch(), negatives=torch.tensor([NEG]))
    assert float(loss.z_student) < 0  # an evaluation batch does not fix it
    loss.train()
    loss.contrastive(_batch(), negatives=torch.tensor([NEG]))
    z = float(loss.z_student)
    assert z > 0 and float(loss.z_teacher) > 0
    # every score is a dot product of unit vectors: Z = n · mean exp(score/τ) lies in n·[e^{-2}, e^{2}]
    assert 4 * math.exp(-2) <= z <= 4 * math.exp(2)


def test_the_action_options_and_make_loss_options_reach_the_loss():
    loss = CRDLoss(4, CAM, pose_loss="mse", gripper_weight=0.5, huber_delta=2.0)
    assert (loss.pose_loss, loss.gripper_weight, loss.huber_delta) == ("mse", 0.5, 2.0)
    chains = SimpleNamespace(cfg=SimpleNamespace(cameras=CAM, width=4), train=None)
    made = make_loss("crd", "finetune", chains, temperature=0.2, negatives=7, gripper_weight=0.3)
    assert isinstance(made, CRDLoss) and (made.temperature, made.negatives, made.gripper_weight) == (0.2, 7, 0.3)


def test_a_batch_without_a_valid_frame_gives_zero_terms():
    loss = _crd()
    loss.sample_negatives = lambda ordinal: torch.tensor([NEG])  # type: ignore[method-assign]
    out = loss(_batch(mask=(False, False)))
    out = out.detach()
    assert float(out["loss_crd"]) == 0.0 and float(out["crd_student"]) == 0.0 and float(out["crd_teacher"]) == 0.0
    got = _crd().contrastive(_batch(mask=(False, False)), negatives=torch.tensor([NEG]))
    assert set(got) == {"student", "teacher"} and float(got["student"].detach()) == 0.0


def test_forward_logs_each_direction_and_the_in_batch_variant_by_name():
    loss = _crd()
    loss.sample_negatives = lambda ordinal: torch.tensor([NEG])  # type: ignore[method-assign]
    out = loss(_batch())
    terms = _crd().contrastive(_batch(), negatives=torch.tensor([NEG]))
    for name in ("student", "teacher"):
        assert float(out[f"crd_{name}"]) == pytest.approx(float(terms[name].detach()), rel=1e-6)
    plain = CRDLoss(2, CAM, dim=2)  # no bank: the in-batch InfoNCE
    assert set(plain.contrastive(_batch())) == {"in_batch"}
    assert "crd_in_batch" in plain(_batch()).keys()


def test_each_window_draws_its_own_negatives_and_a_window_keeps_its_episode():
    loss = CRDLoss(4, CAM, episodes={0: 50, 1: 50, 2: 50}, negatives=64)
    torch.manual_seed(0)
    neg = loss.sample_negatives(torch.tensor([0, 0]))
    assert not torch.equal(neg[0], neg[1])  # two windows of one episode, two independent draws
    seen = []
    loss = _crd()
    loss.sample_negatives = lambda ordinal: seen.append(ordinal.tolist()) or torch.tensor([NEG])  # type: ignore
    loss.contrastive(_batch(mask=(False, True)))  # a padded frame does not change the window's episode
    loss.eval()
    loss.contrastive(_batch(episode=9))  # a held-out window: any slot (-1)
    assert seen == [[0], [-1]]


def test_errors_name_the_loss_the_key_and_the_shapes():
    for key in (keys.rgb_tokens("front"), keys.depth_tokens("front"), keys.EPISODE, keys.STEP):
        td = _batch()
        del td[key]
        with pytest.raises(KeyError, match=r"^.CRDLoss: missing input key"):
            _crd().contrastive(td, negatives=torch.tensor([NEG]))
    with pytest.raises(ValueError, match=r"CRDLoss: negatives \[2, 3\] for 1 windows"):
        _crd().contrastive(_batch(), negatives=torch.tensor([NEG, NEG]))
    two = torch.cat([_batch(episode=0), _batch(episode=9)])  # one window in the bank, one outside it
    with pytest.raises(KeyError, match=r"training frames of episodes \[9\] have no memory-bank slot"):
        _crd().contrastive(two, negatives=torch.tensor([NEG, NEG]))


def test_loading_another_state_names_the_source_the_class_and_both_banks():
    state = _crd().own_state_dict()
    other = CRDLoss(2, CAM, episodes={0: 2, 1: 1, 5: 1}, dim=2)
    with pytest.raises(ValueError, match=r"^loss state: CRD memory bank of another layout .*holds episodes "
                                         r"\[0, 1, 2\], this run's \[0, 1, 5\]"):
        other.load_own_state_dict(state)
    with pytest.raises(ValueError, match=r"^ckpt/7: CRD memory bank"):
        other.load_own_state_dict(state, "ckpt/7")
    partial = {k: v for k, v in state.items() if k != "bank_episode"} | {"bank_start": torch.tensor([0, 1, 2])}
    with pytest.raises(ValueError, match=r"bank_start differs: the saved bank holds episodes \[\], this run's"):
        other.load_own_state_dict(partial)  # a saved state without its episode list still gets the message
    plain = CRDLoss(2, CAM, dim=2)  # no bank: the bank's buffers are unexpected keys, named
    with pytest.raises(KeyError, match=r"^.ckpt/7: does not match CRDLoss's own state: missing \[\], "
                                       r"unexpected \['bank_episode'"):
        plain.load_own_state_dict(state, "ckpt/7")
    with pytest.raises(KeyError, match=r"^.loss state: does not match"):
        plain.load_own_state_dict(state)
    with pytest.raises(KeyError, match=r"^.loss state: does not match ActionLoss's own state: missing \[\], "
                                       r"unexpected \['memory_student'"):
        ActionLoss().load_own_state_dict({"memory_student": torch.zeros(1)})


def test_an_unknown_completion_shape_is_refused_naming_the_choices():
    with pytest.raises(ValueError, match=r"MLPCompletion: shape must be 'release' or 'wide', got 'deep'"):
        MLPCompletion(DCMConfig(), 6, 8, tokens=4, shape="deep")  # type: ignore[arg-type]
    # the release's hidden width d/2, at least one unit
    assert MLPCompletion(DCMConfig(), 6, 2, tokens=4).net[0].out_features == 1
    assert MLPCompletion(DCMConfig(), 6, 3, tokens=4).net[0].out_features == 1
    assert MLPCompletion(DCMConfig(), 6, 1, tokens=4).net[0].out_features == 1
