"""Depth-Aware Codebook: nearest-codeword quantisation with CVQ-VAE-style re-initialisation of unused codes.

Per training step, with ``d`` the similarities [M, N] of the M flattened tokens to the N codewords:

- ``p_k ← λ p_k + (1 − λ) mean_m onehot[m, k]``
- ``α_k = exp(−p_k · 10 N / (1 − λ) − 1e-3)``
- ``c_k ← c_k (1 − α_k) + z̄_k α_k`` with the anchor ``z̄_k`` from ``probrandom`` (a token sampled
  from softmax(d[:, k])), ``closest`` (argmax_m d[m, k]) or ``random`` (a pool of past features).

The update runs only in training mode and while the codewords are trainable, so a frozen (eval or
``requires_grad=False``) codebook never changes. One codebook is shared by all cameras: their tokens
are quantised, and the codebook updated, in one call.

Everything the pipeline uses comes out of ``forward`` (the codebook slot's contract,
:class:`di2_trl.modules.contracts.CodebookSlot`): the quantised tokens and indices per camera, the VQ
loss (computed after this call's update, on its indices) and the usage statistics; the chain's
:class:`CodebookModule` writes them to the TensorDict, where ``CodebookLoss`` reads them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from di2_trl import keys
from di2_trl.modules.common import check_last_dims
from di2_trl.modules.config import CodebookConfig
from di2_trl.modules.contracts import broadcast_scalars


class DepthAwareCodebook(nn.Module):
    def __init__(self, cfg: CodebookConfig, dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.dim = dim
        n = cfg.num_codes
        self.embed = nn.Parameter(torch.empty(n, dim).uniform_(-1.0 / n, 1.0 / n))
        self.register_buffer("usage", torch.zeros(n))  # p_k
        self.register_buffer("pool", torch.zeros(n, dim))  # past features for the "random" anchor
        self.register_buffer("pool_filled", torch.zeros((), dtype=torch.long))

    @property
    def updating(self) -> bool:
        return self.training and self.cfg.reinit and self.embed.requires_grad

    def similarity(self, z: torch.Tensor) -> torch.Tensor:
        """d [M, N]: cosine similarity (default) or negative squared L2 distance."""
        if self.cfg.distance == "cosine":
            return F.normalize(z, dim=-1) @ F.normalize(self.embed, dim=-1).t()
        return -(z.pow(2).sum(-1, keepdim=True) - 2 * z @ self.embed.t() + self.embed.pow(2).sum(-1))

    def quantize(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """z [M, D] → (codewords [M, D], indices [M], similarities [M, N])."""
        with torch.no_grad():
            d = self.similarity(z.detach())
            idx = d.argmax(-1)
        return F.embedding(idx, self.embed), idx, d

    def forward(self, *zs: torch.Tensor) -> tuple[torch.Tensor | dict[str, torch.Tensor], ...]:
        """Tokens per camera [..., K, D] → (straight-through quantised tokens per camera, code indices per
        camera, VQ loss, usage statistics)."""
        for i, z in enumerate(zs):
            check_last_dims(z, (None, self.dim), f"codebook input {i}")
        sizes = [z.shape for z in zs]
        flat = torch.cat([z.float().reshape(-1, self.dim) for z in zs], 0)
        zq, idx, d = self.quantize(flat)
        onehot_mean = torch.bincount(idx, minlength=self.cfg.num_codes).float() / idx.numel()
        if self.updating:
            self.update(flat.detach(), d, onehot_mean)
        stats = self._stats(onehot_mean, idx)
        loss = self.vq_loss(flat, idx)  # with the codewords as updated by this call
        zq_st = flat + (zq - flat).detach()  # straight-through estimator
        outs: list[torch.Tensor] = []
        start = 0
        for s in sizes:
            m = s[:-1].numel()
            outs.append(zq_st[start : start + m].reshape(s))
            start += m
        start = 0
        for s in sizes:
            m = s[:-1].numel()
            outs.append(idx[start : start + m].reshape(s[:-1]))
            start += m
        return (*outs, loss, stats)

    @torch.no_grad()
    def update(self, z: torch.Tensor, d: torch.Tensor, onehot_mean: torch.Tensor) -> None:
        lam, n = self.cfg.decay, self.cfg.num_codes
        ranks = _world_size()
        if ranks > 1:  # data-parallel training: the usage of every rank's tokens (DDP averages gradients only)
            onehot_mean = onehot_mean.clone()
            torch.distributed.all_reduce(onehot_mean)
            onehot_mean /= ranks
        self.usage.mul_(lam).add_(onehot_mean, alpha=1 - lam)
        alpha = torch.exp(-self.usage * n * 10.0 / (1 - lam) - 1e-3).unsqueeze(1)
        anchor = self.anchors(z, d)
        if ranks > 1:  # rank 0's anchors everywhere, so the codewords stay identical on every rank
            torch.distributed.broadcast(anchor, src=0)
        self.embed.data.mul_(1 - alpha).add_(anchor * alpha)

    def anchors(self, z: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        """z̄ [N, D]: one anchor feature per codeword."""
        if self.cfg.anchor == "closest":
            return z[d.argmax(0)]
        if self.cfg.anchor == "probrandom":
            return z[torch.multinomial(F.softmax(d.t(), dim=1), 1).view(-1)]
        self._push_pool(z)
        filled = int(self.pool_filled)
        return self.pool[torch.randint(filled, (self.cfg.num_codes,), device=z.device)]

    def _push_pool(self, z: torch.Tensor) -> None:
        # fill the pool in order, then replace random slots (CVQ-VAE's FeaturePool does the same)
        n = self.pool.shape[0]
        filled = int(self.pool_filled)
        if filled < n:
            k = min(n - filled, z.shape[0])
            self.pool[filled : filled + k] = z[torch.randperm(z.shape[0], device=z.device)[:k]]
            self.pool_filled.fill_(filled + k)
            z = z[k:]
        if z.shape[0]:
            k = min(z.shape[0], n // 2)
            self.pool[torch.randperm(n, device=z.device)[:k]] = z[torch.randperm(z.shape[0], device=z.device)[:k]]

    def _stats(self, onehot_mean: torch.Tensor, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        n = self.cfg.num_codes
        p = onehot_mean
        with torch.no_grad():
            return {
                "perplexity": torch.exp(-(p * torch.log(p + 1e-10)).sum()),
                "used_codes": torch.tensor(float(torch.unique(idx).numel())),
                "dead_codes": (self.usage < self.cfg.dead_threshold / n).sum().float(),
            }

    def vq_loss(self, z: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """β‖z − sg(z_q)‖² + ‖z_q − sg(z)‖² with z_q the (raw) codewords of ``idx`` (``forward`` returns it)."""
        zq = F.embedding(idx, self.embed)
        z = z.float()
        return self.cfg.beta * F.mse_loss(z, zq.detach()) + F.mse_loss(zq, z.detach())

    def extra_repr(self) -> str:
        c = self.cfg
        return f"num_codes={c.num_codes}, dim={self.dim}, distance={c.distance}, anchor={c.anchor}"


class CodebookModule(TensorDictModuleBase):
    """The codebook slot in a chain: quantise every camera's tokens with the one shared codebook core and
    write, besides the quantised tokens and indices, the core's VQ loss (``keys.CODEBOOK_LOSS``) and its
    statistics (nested under ``keys.CODEBOOK_STATS``), broadcast over the batch dims."""

    def __init__(self, core: nn.Module, in_keys: Sequence, out_keys: Sequence, index_keys: Sequence) -> None:
        super().__init__()
        if not (len(in_keys) == len(out_keys) == len(index_keys)):
            raise ValueError(f"codebook: {len(in_keys)} in_keys, {len(out_keys)} out_keys, {len(index_keys)} "
                             "index keys; one of each per camera")
        self.module = core
        self.token_keys, self.q_keys, self.index_keys = list(in_keys), list(out_keys), list(index_keys)
        self.in_keys = list(in_keys)
        self.out_keys = self.q_keys + self.index_keys + [keys.CODEBOOK_LOSS, keys.CODEBOOK_STATS]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        for k in self.token_keys:
            if k not in td.keys(include_nested=True):
                raise KeyError(f"codebook: missing input key {k!r}")
        n = len(self.token_keys)
        out = self.module(*[td.get(k) for k in self.token_keys])
        name = type(self.module).__name__
        if not isinstance(out, tuple) or len(out) != 2 * n + 2 or not isinstance(out[-1], Mapping):
            raise TypeError(
                f"codebook {name}: forward(*tokens) must return (*quantised, *indices, loss_vq, stats) — "
                f"{2 * n + 2} items for {n} cameras with stats a mapping of scalars — got "
                f"{type(out).__name__} of {len(out) if isinstance(out, tuple) else 1} items "
                "(see CodebookSlot in di2_trl/modules/contracts.py)")
        loss = torch.as_tensor(out[2 * n])
        if loss.numel() != 1:
            raise ValueError(f"codebook {name}: loss_vq must be a scalar, got shape {list(loss.shape)}")
        for k, v in zip(self.q_keys + self.index_keys, out[: 2 * n], strict=True):
            td.set(k, v)
        td.set(keys.CODEBOOK_LOSS, loss.reshape(()).expand(td.batch_size))
        td.set(keys.CODEBOOK_STATS, TensorDict(broadcast_scalars(out[-1], td.batch_size), batch_size=td.batch_size))
        return td


def codebook_module(core: nn.Module, in_keys: Sequence, out_keys: Sequence, index_keys: Sequence) -> CodebookModule:
    """Quantise the depth tokens of every camera with the one shared codebook."""
    return CodebookModule(core, in_keys, out_keys, index_keys)


def _world_size() -> int:
    dist = torch.distributed
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1
