"""The Depth-Aware Codebook's equations (METHOD.md, "Codebook update") on hand-made numbers.

Complements tests/test_modules_codebook.py: there the update is checked where α is ~0 or ~1; here α is
mid-range (so its constants 10, N, 1 − λ and 1e-3 all show), the usage average starts from a non-zero
value (both λ terms show), the two VQ terms are told apart by their gradients (their values are equal,
so only the gradients show where β and the stop-gradients sit), and each anchor rule is checked.
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from di2_trl.modules import DepthAwareCodebook
from di2_trl.modules.config import CodebookConfig


def _cb(codes: torch.Tensor, **kw) -> DepthAwareCodebook:
    cb = DepthAwareCodebook(CodebookConfig(num_codes=codes.shape[0], **kw), dim=codes.shape[1])
    with torch.no_grad():
        cb.embed.copy_(codes)
    return cb


def test_defaults_are_the_release_values():
    c = CodebookConfig()
    assert (c.num_codes, c.distance, c.decay, c.anchor, c.beta, c.reinit) == (512, "cosine", 0.99, "probrandom",
                                                                               0.25, True)
    assert c.dead_threshold == 1e-3


def test_init_is_uniform_in_plus_minus_one_over_n():
    torch.manual_seed(0)
    cb = DepthAwareCodebook(CodebookConfig(num_codes=64), dim=32)
    e = cb.embed.detach()
    assert e.min() >= -1 / 64 and e.max() <= 1 / 64
    assert e.min() < -0.95 / 64 and e.max() > 0.95 / 64  # both ends of the range are reached
    assert abs(float(e.mean())) < 0.05 / 64


def test_similarity_cosine_and_negative_squared_l2():
    codes = torch.tensor([[1.0, 0.0], [10.0, 1.0], [-1.0, 2.0]])
    z = torch.tensor([[2.0, 0.2], [0.5, -3.0], [-4.0, 1.0]])
    cos = torch.tensor([[(z[m] @ codes[k]) / (z[m].norm() * codes[k].norm()) for k in range(3)] for m in range(3)])
    l2 = torch.tensor([[-((z[m] - codes[k]) ** 2).sum() for k in range(3)] for m in range(3)])
    torch.testing.assert_close(_cb(codes).similarity(z), cos)
    torch.testing.assert_close(_cb(codes, distance="l2").similarity(z), l2)
    # [2, 0.2] is parallel to code 1 but closest in L2 to code 0: the distance decides the codeword
    for distance, first in (("cosine", 1), ("l2", 0)):
        zq, idx, d = _cb(codes, distance=distance).quantize(z)
        assert idx.tolist() == [first, 0, 2]
        torch.testing.assert_close(zq, codes[idx])


def test_vq_loss_beta_on_the_commitment_term_and_stop_gradients():
    beta = 0.4
    codes = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]])
    cb = _cb(codes, beta=beta).eval()  # eval: no re-initialisation, the codewords stay as given
    z = torch.tensor([[2.0, 0.5], [0.3, 1.5], [-2.0, -1.0], [1.0, 0.2]], requires_grad=True)
    _, idx, loss, _ = cb(z)
    assert idx.tolist() == [0, 1, 2, 0]
    zq = codes[idx]
    sq = ((z.detach() - zq) ** 2).mean()
    torch.testing.assert_close(loss, (beta + 1.0) * sq)  # β‖z − sg(z_q)‖² + ‖z_q − sg(z)‖²: equal values
    loss.backward()
    numel = z.numel()
    # ∂/∂z: only the commitment term β‖z − sg(z_q)‖² reaches the encoder side
    torch.testing.assert_close(z.grad, beta * 2 * (z.detach() - zq) / numel)
    # ∂/∂c_k: only the codebook term ‖z_q − sg(z)‖², summed over the tokens assigned to k
    expect = torch.zeros_like(codes)
    for m, k in enumerate(idx.tolist()):
        expect[k] += 2 * (codes[k] - z.detach()[m]) / numel
    torch.testing.assert_close(cb.embed.grad, expect)


def test_straight_through_output_is_the_codeword_and_gives_the_codebook_no_gradient():
    codes = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    cb = _cb(codes).eval()
    z = torch.tensor([[3.0, 0.5], [0.1, 2.0], [2.0, -0.5]], requires_grad=True)
    zq, idx, _, _ = cb(z)
    torch.testing.assert_close(zq, codes[idx])  # forward: z_q
    w = torch.tensor([[1.0, -2.0], [0.5, 3.0], [2.0, 1.0]])
    (zq * w).sum().backward()
    torch.testing.assert_close(z.grad, w)  # backward: identity to z
    assert cb.embed.grad is None  # the fused tokens train no codeword (only the VQ loss does)


def test_usage_average_decay_and_update_with_closest_anchors():
    lam, n = 0.9, 2
    codes = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    cb = _cb(codes, decay=lam, anchor="closest", dead_threshold=0.3).train()
    p_old = torch.tensor([0.5, 0.002])
    cb.usage.copy_(p_old)
    # 63 tokens nearest to code 0 (the most similar is [3, 0]), one to code 1 ([0.2, 1])
    z = torch.cat([torch.tensor([[3.0, 0.0]]), torch.stack([torch.ones(62), torch.linspace(-0.5, 0.5, 62)], 1),
                   torch.tensor([[0.2, 1.0]])])
    _, idx, loss, stats = cb(z)
    assert idx.tolist() == [0] * 63 + [1]
    counts = torch.tensor([63 / 64, 1 / 64])
    p = lam * p_old + (1 - lam) * counts  # p_k ← λ p_k + (1 − λ) n_k
    torch.testing.assert_close(cb.usage, p)
    alpha = torch.exp(-p * 10 * n / (1 - lam) - 1e-3)  # α_k = exp(−p_k · 10N / (1 − λ) − 1e-3)
    assert 0.4 < float(alpha[1]) < 0.6  # mid-range: every constant of α changes the result
    anchors = torch.tensor([[3.0, 0.0], [0.2, 1.0]])  # closest: the batch token most similar to code k
    new = codes * (1 - alpha[:, None]) + anchors * alpha[:, None]  # c_k ← c_k (1 − α_k) + z̄_k α_k
    torch.testing.assert_close(cb.embed.detach(), new)
    torch.testing.assert_close(loss, 1.25 * ((z - new[idx]) ** 2).mean())  # on the updated codewords
    # dead: p_k < dead_threshold / N = 0.15 (code 1: p = 0.0034; code 0: p = 0.55); perplexity of this batch
    assert float(stats["dead_codes"]) == 1.0 and float(stats["used_codes"]) == 2.0
    h = -(counts * counts.log()).sum()
    assert float(stats["perplexity"]) == pytest.approx(math.exp(float(h)), rel=1e-5)


def test_probrandom_anchor_samples_a_token_from_softmax_over_its_similarities():
    torch.manual_seed(0)
    codes, z = torch.randn(12, 3), torch.randn(10, 3)
    cb = _cb(codes, decay=0.99).train()
    d = F.normalize(z, dim=-1) @ F.normalize(codes, dim=-1).t()  # [M, N]
    # per code k: a distribution over the M tokens (contiguous: torch.multinomial's draw depends on the layout)
    probs = torch.softmax(d, dim=0).t().contiguous()
    counts = torch.bincount(d.argmax(1), minlength=12).float() / 10
    alpha = torch.exp(-(0.01 * counts) * 10 * 12 / 0.01 - 1e-3)[:, None]
    torch.manual_seed(7)
    pick = torch.multinomial(probs, 1).view(-1)
    torch.manual_seed(7)
    cb(z)
    torch.testing.assert_close(cb.embed.detach(), codes * (1 - alpha) + z[pick] * alpha)
    # and not the rule with the softmax over the codes (a different draw with the same seed)
    torch.manual_seed(7)
    wrong = torch.multinomial(torch.softmax(d, dim=1).t().contiguous(), 1).view(-1)
    assert (wrong != pick).any()


def test_random_anchor_draws_from_a_pool_of_past_features():
    torch.manual_seed(0)
    codes = torch.randn(8, 2)
    cb = _cb(codes, anchor="random").train()
    z1 = torch.randn(3, 2)
    _, idx, _, _ = cb(z1)
    assert int(cb.pool_filled) == 3 and cb.pool_filled.dtype == torch.long  # filled in order with this batch
    assert sorted(cb.pool[:3].tolist()) == sorted(z1.tolist()) and (cb.pool[3:] == 0).all()
    # the unused codes (α ≈ 1) moved to a feature of the pool: recover the anchor from c ← c(1 − α) + z̄α
    unused = torch.ones(8, dtype=torch.bool)
    unused[idx] = False
    alpha = math.exp(-1e-3)
    anchors = (cb.embed.detach()[unused] - codes[unused] * (1 - alpha)) / alpha
    for a in anchors:
        assert torch.isclose(z1, a, atol=1e-4).all(1).any(), a
    z2 = torch.randn(9, 2) + 10.0
    cb(z2)
    assert int(cb.pool_filled) == 8
    rows = cb.pool.tolist()
    # 5 free slots filled, then at most N/2 = 4 slots replaced: the pool holds both batches
    from_z2 = sum(torch.isclose(z2, torch.tensor(r)).all(1).any().item() for r in rows)
    assert 5 <= from_z2 <= 8 and all(torch.isclose(torch.cat([z1, z2]), torch.tensor(r)).all(1).any() for r in rows)
    # a full pool: min(M, N/2) = 4 random slots take a feature of the new batch
    z3 = torch.randn(6, 2) - 10.0
    cb(z3)
    assert sum(torch.isclose(z3, torch.tensor(r)).all(1).any().item() for r in cb.pool.tolist()) == 4


def test_repr_names_the_settings():
    cb = DepthAwareCodebook(CodebookConfig(num_codes=8, distance="l2", anchor="closest"), dim=3)
    assert "num_codes=8, dim=3, distance=l2, anchor=closest" in repr(cb)


def test_a_zero_dead_threshold_counts_no_code_dead_and_inputs_are_checked():
    cb = _cb(torch.tensor([[1.0, 0.0], [0.0, 1.0]]), dead_threshold=0.0).train()
    _, _, _, stats = cb(torch.tensor([[2.0, 0.1]]))  # code 1 unused: p_1 = 0, not < 0
    assert float(cb.usage[1]) == 0.0 and float(stats["dead_codes"]) == 0.0
    with pytest.raises(ValueError, match=r"^codebook input 1: expected trailing shape \[\*, 2\], got \[3, 5\]$"):
        cb(torch.zeros(3, 2), torch.zeros(3, 5))


def test_no_update_without_reinit():
    codes = torch.randn(4, 2)
    cb = _cb(codes, reinit=False).train()
    cb(torch.randn(6, 2))
    torch.testing.assert_close(cb.embed.detach(), codes)
    assert (cb.usage == 0).all()


def test_cameras_are_quantised_together_and_returned_in_order():
    codes = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    cb = _cb(codes).eval()
    a = torch.tensor([[[2.0, 0.1], [0.1, 2.0]]])  # [1, 2, 2]
    b = torch.tensor([[[-3.0, 0.2], [1.0, 0.1], [0.0, 5.0]]])  # [1, 3, 2]: another token count
    qa, qb, ia, ib, loss, stats = cb(a, b)
    assert ia.tolist() == [[0, 1]] and ib.tolist() == [[2, 0, 1]]
    torch.testing.assert_close(qa, codes[ia])
    torch.testing.assert_close(qb, codes[ib])
    flat = torch.cat([a.reshape(-1, 2), b.reshape(-1, 2)])
    torch.testing.assert_close(loss, 1.25 * ((flat - codes[torch.cat([ia.view(-1), ib.view(-1)])]) ** 2).mean())
    counts = torch.tensor([2 / 5, 2 / 5, 1 / 5])
    assert float(stats["perplexity"]) == pytest.approx(math.exp(float(-(counts * counts.log()).sum())), rel=1e-5)
    assert float(stats["used_codes"]) == 3.0
    # any number of inputs: each gets its own slice back
    c = torch.tensor([[[-2.0, -0.5]]])
    outs = cb(a, b, c, a)
    assert [o.tolist() for o in outs[4:8]] == [[[0, 1]], [[2, 0, 1]], [[2]], [[0, 1]]]
    torch.testing.assert_close(outs[2], codes[torch.tensor([[2]])])
    torch.testing.assert_close(outs[3], qa)


def test_the_codebook_slot_checks_what_a_quantiser_returns():
    from di2_trl.modules.codebook import codebook_module

    class Bad(torch.nn.Module):
        def __init__(self, out):
            super().__init__()
            self.out = out

        def forward(self, *zs):
            return self.out

    td = TensorDict({"a": torch.zeros(2, 3, 2), "b": torch.zeros(2, 3, 2)}, batch_size=[2])
    z, i = torch.zeros(2, 3, 2), torch.zeros(2, 3, dtype=torch.long)
    loss = torch.tensor(0.0)
    # too short, a list, stats not a mapping
    for out, got in (((z, z, i, i, loss), "tuple of 5"), ([z, z, i, i, loss, {}], "list of 1"),
                     ((z, z, i, i, loss, 1), "tuple of 6")):
        msg = (r"^codebook Bad: forward\(\*tokens\) must return \(\*quantised, \*indices, loss_vq, stats\) — 6 items "
               rf"for 2 cameras with stats a mapping of scalars — got {got} items \(see CodebookSlot in "
               r"di2_trl/modules/contracts.py\)$")
        with pytest.raises(TypeError, match=msg):
            codebook_module(Bad(out), ["a", "b"], ["qa", "qb"], ["ia", "ib"])(td.clone())
    with pytest.raises(KeyError, match=r"^[\"']codebook: missing input key 'b'"):
        codebook_module(Bad(()), ["a", "b"], ["qa", "qb"], ["ia", "ib"])(td.exclude("b"))
    with pytest.raises(ValueError, match=r"codebook Bad: loss_vq must be a scalar, got shape \[2\]"):
        codebook_module(Bad((z, z, i, i, torch.zeros(2), {})), ["a", "b"], ["qa", "qb"], ["ia", "ib"])(td.clone())
    with pytest.raises(ValueError, match=r"^codebook: 2 in_keys, 1 out_keys, 2 index keys; one of each per camera$"):
        codebook_module(Bad(()), ["a", "b"], ["qa"], ["ia", "ib"])
