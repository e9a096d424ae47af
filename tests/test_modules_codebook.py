"""The Depth-Aware Codebook against METHOD.md's formulas, and its behaviour on clustered features."""

from __future__ import annotations

import math

import pytest
import torch

from di2_trl.modules import DepthAwareCodebook
from di2_trl.modules.config import CodebookConfig


def _cb(**kw) -> DepthAwareCodebook:
    return DepthAwareCodebook(CodebookConfig(**kw), dim=2)


def test_init_uniform_range():
    cb = DepthAwareCodebook(CodebookConfig(num_codes=512), dim=16)
    assert cb.embed.abs().max() <= 1 / 512 and cb.embed.shape == (512, 16)
    # U(-1/K, 1/K) fills its range (std 1/(K sqrt 3)): a zero or narrower start fails here
    assert cb.embed.min() < -0.99 / 512 and cb.embed.max() > 0.99 / 512
    assert float(cb.embed.detach().std()) == pytest.approx(1 / (512 * 3**0.5), rel=0.05)


def test_hand_computed_update_closest():
    lam, n = 0.5, 2
    cb = _cb(num_codes=n, decay=lam, anchor="closest")
    with torch.no_grad():
        cb.embed.copy_(torch.tensor([[1.0, 0.0], [0.0, 1.0]]))
    z = torch.tensor([[2.0, 0.1], [1.5, -0.1], [3.0, 0.0]])
    cb.train()
    zq, idx, loss, stats = cb(z)
    # every token is nearest (cosine) to code 0; quantised output = the codeword before the update
    assert idx.tolist() == [0, 0, 0]
    torch.testing.assert_close(zq, torch.tensor([[1.0, 0.0]] * 3))
    # p ← λ·0 + (1−λ)·[1, 0];  α = exp(−p·10N/(1−λ) − 1e-3)
    p = torch.tensor([0.5, 0.0])
    torch.testing.assert_close(cb.usage, p)
    a0, a1 = math.exp(-0.5 * 10 * n / 0.5 - 1e-3), math.exp(-1e-3)
    # closest anchors: code 0 ← [3, 0] (cosine 1), code 1 ← [2, 0.1] (largest cosine to [0, 1])
    c0 = [1.0 * (1 - a0) + 3.0 * a0, 0.0]
    c1 = [2.0 * a1, 1.0 * (1 - a1) + 0.1 * a1]
    torch.testing.assert_close(cb.embed.data, torch.tensor([c0, c1]))
    assert stats["used_codes"] == 1 and float(stats["perplexity"]) == pytest.approx(1.0)
    assert stats["dead_codes"] == 1  # p_1 = 0 < dead_threshold / N
    # the VQ loss forward returns: with the codewords as this call updated them, on its indices
    codes = cb.embed.detach()[idx]
    torch.testing.assert_close(loss, 0.25 * ((z - codes) ** 2).mean() + ((codes - z) ** 2).mean())


def test_straight_through_and_vq_loss():
    cb = _cb(num_codes=4)
    z = torch.randn(5, 2, requires_grad=True)
    zq, idx, _, _ = cb(z)
    (zq * torch.arange(1.0, 3.0)).sum().backward()
    torch.testing.assert_close(z.grad, torch.tensor([[1.0, 2.0]] * 5))  # identity gradient
    z2 = torch.randn(5, 2, requires_grad=True)
    _, idx2, loss, _ = cb(z2)
    codes = cb.embed[idx2].detach()
    expect = 0.25 * ((z2 - codes) ** 2).mean() + ((codes - z2) ** 2).mean()
    torch.testing.assert_close(loss, expect)
    cb.embed.grad = None
    loss.backward()
    assert z2.grad is not None and cb.embed.grad is not None


@pytest.mark.parametrize("anchor", ["probrandom", "closest", "random"])
def test_frozen_in_eval_and_when_not_trainable(anchor):
    cb = _cb(num_codes=8, anchor=anchor)
    before = cb.embed.detach().clone()
    cb.eval()
    cb(torch.randn(10, 2))
    torch.testing.assert_close(cb.embed.data, before)
    cb.train()
    cb.embed.requires_grad_(False)
    cb(torch.randn(10, 2))
    torch.testing.assert_close(cb.embed.data, before)
    cb.embed.requires_grad_(True)
    cb(torch.randn(10, 2))
    assert not torch.allclose(cb.embed.data, before)  # unused codes are re-initialised


def test_shared_across_cameras_one_update():
    cb = _cb(num_codes=8)
    a, b = torch.randn(3, 4, 2), torch.randn(3, 4, 2)
    qa, qb, ia, ib, _, _ = cb(a, b)
    assert qa.shape == a.shape and ia.shape == (3, 4)
    # one usage update over all 24 tokens of both cameras
    counts = torch.bincount(torch.cat([ia.flatten(), ib.flatten()]), minlength=8).float() / 24
    torch.testing.assert_close(cb.usage, 0.01 * counts)


def _clustered(g: torch.Generator, centres: torch.Tensor, m: int) -> torch.Tensor:
    i = torch.randint(len(centres), (m,), generator=g)
    return centres[i] + 0.05 * torch.randn(m, centres.shape[1], generator=g)


@pytest.mark.parametrize("anchor", ["probrandom", "closest", "random"])
def test_dead_codes_reinitialised_and_perplexity_rises(anchor):
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    centres = torch.randn(32, 8, generator=g) * 2
    results = {}
    for reinit in (False, True):
        torch.manual_seed(1)
        cb = DepthAwareCodebook(CodebookConfig(num_codes=64, anchor=anchor, reinit=reinit), dim=8)
        init = cb.embed.detach().clone()
        opt = torch.optim.Adam(cb.parameters(), lr=3e-3)
        cb.train()
        for _ in range(60):
            z = _clustered(g, centres, 256)
            _, _, loss, _ = cb(z)
            opt.zero_grad()
            loss.backward()
            opt.step()
        cb.eval()
        z = _clustered(torch.Generator().manual_seed(5), centres, 2048)
        zq, idx, _, stats = cb(z)
        moved = ((cb.embed.detach() - init).norm(dim=1) > 1e-3).sum().item()
        results[reinit] = (float(stats["perplexity"]), ((zq - z) ** 2).mean().item(), moved)
    (p_plain, mse_plain, moved_plain), (p_cvq, mse_cvq, moved_cvq) = results[False], results[True]
    assert p_cvq > p_plain
    assert mse_cvq < mse_plain
    assert moved_cvq > moved_plain
