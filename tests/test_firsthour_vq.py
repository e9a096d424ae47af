"""The vector-quantize-pytorch codebook swap reports what the built-in codebook reports: its real quantisation error
in eval mode (validation; VectorQuantize itself returns 0 there) and its code usage (perplexity, used and dead
codes)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from di2_trl.modules.codebook import DepthAwareCodebook
from di2_trl.modules.config import tiny_config

pytest.importorskip("vector_quantize_pytorch")

from di2_trl.contrib.vector_quantize import VectorQuantizeCodebook  # noqa: E402


def _tokens(seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(3, 4, 32, generator=g), torch.randn(3, 4, 32, generator=g)  # two cameras [B, K, D]


def test_eval_mode_reports_the_quantisation_error_the_training_loss_measures():
    torch.manual_seed(0)
    cb = VectorQuantizeCodebook(tiny_config())
    a, b = _tokens()
    cb.train()
    train_loss = cb(a, b)[4]
    cb.eval()
    with torch.no_grad():
        qa, qb, ia, ib, eval_loss, _ = cb(a, b)
    assert eval_loss.item() > 0
    torch.testing.assert_close(eval_loss, train_loss.detach())
    codewords = cb.vq.codebook[torch.cat([ia.reshape(-1), ib.reshape(-1)])]
    z = torch.cat([a.reshape(-1, 32), b.reshape(-1, 32)])
    torch.testing.assert_close(eval_loss, tiny_config().codebook.beta * F.mse_loss(codewords, z))
    torch.testing.assert_close(qa.reshape(-1, 32), codewords[:12])


def test_code_usage_is_reported_like_the_built_in_codebook():
    cfg = tiny_config()
    torch.manual_seed(0)
    cb = VectorQuantizeCodebook(cfg).train()
    builtin = DepthAwareCodebook(cfg.codebook, cfg.width).train()
    a, b = _tokens()
    stats = cb(a, b)[5]
    assert set(stats) == set(builtin(a, b)[5]) == {"perplexity", "used_codes", "dead_codes"}
    idx = torch.cat([t.reshape(-1) for t in cb(a, b)[2:4]])
    # two training calls: p_k = λ(1-λ)f + (1-λ)f for the same tokens (the codewords do not move without a step)
    lam, n = cfg.codebook.decay, cfg.codebook.num_codes
    freq = torch.bincount(idx, minlength=n).float() / idx.numel()
    torch.testing.assert_close(cb.usage, (lam * (1 - lam) + (1 - lam)) * freq)
    stats = cb(a, b)[5]
    used = torch.unique(idx).numel()
    assert stats["used_codes"].item() == used
    assert stats["dead_codes"].item() == (cb.usage < cfg.codebook.dead_threshold / n).sum().item()
    p = freq[freq > 0]
    torch.testing.assert_close(stats["perplexity"], torch.exp(-(p * p.log()).sum()), atol=1e-4, rtol=1e-4)


def test_usage_is_frozen_in_eval_mode_and_with_frozen_codewords():
    torch.manual_seed(0)
    cb = VectorQuantizeCodebook(tiny_config())
    a, b = _tokens()
    cb.eval()
    cb(a, b)
    assert not cb.usage.any()
    stats = cb(a, b)[5]
    assert stats["dead_codes"].item() == tiny_config().codebook.num_codes  # nothing trained yet: all dead
    cb.train().vq.requires_grad_(False)
    cb(a, b)
    assert not cb.usage.any()
    cb.vq.requires_grad_(True)
    cb(a, b)
    assert cb.usage.sum().item() == pytest.approx(1 - tiny_config().codebook.decay)
