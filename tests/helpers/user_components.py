"""Tiny user components, one per slot, written to the contracts of di2_trl/modules/contracts.py only
(no built-in class, no attribute the contracts do not name). Imported by path: ``tests.helpers.user_components:X``."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from di2_trl import keys
from di2_trl.modules.contracts import usage_stats


class TinyViT(nn.Module):
    """images [*B, 3, S, S] → [*B, N, vit.width]: a patch embedding and a LayerNorm."""

    def __init__(self, cfg) -> None:
        super().__init__()
        self.patch = cfg.vit.patch
        self.embed = nn.Conv2d(3, cfg.vit.width, cfg.vit.patch, cfg.vit.patch)
        self.norm = nn.LayerNorm(cfg.vit.width)
        self.requires_grad_(not cfg.vit.freeze)

    def forward(self, images):
        lead = images.shape[:-3]
        x = self.embed(images.reshape(-1, *images.shape[-3:]).float()).flatten(2).transpose(1, 2)
        return self.norm(x).reshape(*lead, *x.shape[1:])


class TinyText(nn.Module):
    """strings → (tokens [N, L, width], mask [N, L]): one learned token per word length bucket."""

    def __init__(self, cfg) -> None:
        super().__init__()
        self.max_len = 3
        self.embed = nn.Embedding(8, cfg.width)

    def forward(self, strings):
        ids = torch.zeros(len(strings), self.max_len, dtype=torch.long)
        for i, s in enumerate(strings):
            words = s.split()[: self.max_len]
            ids[i, : len(words)] = torch.tensor([1 + len(w) % 7 for w in words])
        return self.embed(ids), ids != 0


class TinyProj(nn.Module):
    """vit tokens [*B, N, vit.width] → [*B, K, width]: average groups of patches, then a linear map."""

    def __init__(self, cfg) -> None:
        super().__init__()
        self.k = cfg.perceiver.latents
        self.lin = nn.Linear(cfg.vit.width, cfg.width)

    def forward(self, vit_tokens):
        *lead, n, d = vit_tokens.shape
        x = vit_tokens.float().reshape(*lead, self.k, n // self.k, d).mean(-2)
        return self.lin(x)


class TinyDCM(nn.Module):
    """rgb tokens [*B, K, width] → predicted depth tokens [*B, K, width], on the detached input."""

    def __init__(self, cfg, hidden: int = 16) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(cfg.width, hidden), nn.GELU(), nn.Linear(hidden, cfg.width))

    def forward(self, rgb_tokens):
        return self.net(rgb_tokens.detach().float())


class TinyVQ(nn.Module):
    """Nearest codeword (L2), straight-through; no ``dim``, no side methods: everything comes out of forward."""

    def __init__(self, cfg, codes: int = 8) -> None:
        super().__init__()
        self.codes = nn.Parameter(torch.randn(codes, cfg.width) * 0.1)

    def forward(self, *tokens):
        flat = torch.cat([t.float().reshape(-1, t.shape[-1]) for t in tokens])
        idx = torch.cdist(flat.detach(), self.codes.detach()).argmin(-1)
        zq = self.codes[idx]
        loss = F.mse_loss(zq, flat.detach()) + 0.25 * F.mse_loss(flat, zq.detach())
        st = flat + (zq - flat).detach()
        qs, ids, start = [], [], 0
        for t in tokens:
            m = t.shape[:-1].numel()
            qs.append(st[start : start + m].reshape(t.shape))
            ids.append(idx[start : start + m].reshape(t.shape[:-1]))
            start += m
        return (*qs, *ids, loss, usage_stats(idx))


class TinyFusion(nn.Module):
    """(text, text_mask, visual, visual_mask) → hidden [*B, L, width]: text + the masked mean visual token."""

    def __init__(self, cfg) -> None:
        super().__init__()
        self.lin = nn.Linear(cfg.width, cfg.width)

    def forward(self, text, text_mask, visual, visual_mask):
        w = visual_mask.unsqueeze(-1).float()
        pooled = (visual.float() * w).sum(-2) / w.sum(-2).clamp(min=1.0)
        return torch.tanh(self.lin(text.float() + pooled.unsqueeze(-2)))


class TinyHead(nn.Module):
    """A causal per-frame MLP: x [*B, T, in_dim] → (pose [*B, T, 6], logit [*B, T, 1]); no ``last()``."""

    def __init__(self, cfg) -> None:
        super().__init__()
        self.in_dim = cfg.width + (cfg.head.proprio_dim if cfg.head.use_proprio else 0)
        self.net = nn.Linear(self.in_dim, keys.POSE_DIM + 1)

    def forward(self, x, mask=None):
        y = self.net(x)
        return torch.tanh(y[..., : keys.POSE_DIM]), y[..., keys.POSE_DIM :]


USER = {"vit": TinyViT, "text": TinyText, "proj_rgb": TinyProj, "proj_depth": TinyProj, "dcm": TinyDCM,
        "codebook": TinyVQ, "fusion": TinyFusion, "head": TinyHead}
