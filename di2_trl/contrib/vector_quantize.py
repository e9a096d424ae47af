"""vector-quantize-pytorch's ``VectorQuantize`` in the codebook slot (``pip install vector-quantize-pytorch``).

```yaml
components:
  codebook: {target: "di2_trl.contrib.vector_quantize:VectorQuantizeCodebook", decay: 0.8}
```

The adapter meets :class:`di2_trl.modules.contracts.CodebookSlot`: every camera's tokens are quantised
in one call (one codebook shared by the cameras, as the DAC), and ``forward`` returns the quantised
tokens and indices per camera, VectorQuantize's loss and the usage statistics. By default the codewords
are parameters trained by the codebook stage's optimiser (``learnable_codebook=True, ema_update=False``:
the codebook stage needs trainable parameters); any other ``VectorQuantize`` argument is passed through.

Like the built-in codebook (:class:`di2_trl.modules.codebook.DepthAwareCodebook`): in eval mode (validation)
the loss is the quantisation error ``commitment_weight · ‖z_q − z‖²`` of the batch, the value the training loss
has (VectorQuantize itself returns 0 there), and the statistics are ``perplexity``, ``used_codes`` and
``dead_codes`` (codes whose running usage ``p_k``, ``p_k ← λ p_k + (1 − λ) freq_k`` with the codebook config's
``decay`` λ, is under ``dead_threshold / N``; updated only while the codebook trains).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from di2_trl.modules.config import ModelConfig
from di2_trl.modules.contracts import usage_stats


class VectorQuantizeCodebook(nn.Module):
    def __init__(self, cfg: ModelConfig, **vq_args: Any) -> None:
        super().__init__()
        try:
            from vector_quantize_pytorch import VectorQuantize
        except ImportError as err:
            raise ImportError("VectorQuantizeCodebook needs vector-quantize-pytorch: "
                              "pip install vector-quantize-pytorch") from err
        args = {"codebook_size": cfg.codebook.num_codes, "commitment_weight": cfg.codebook.beta,
                "learnable_codebook": True, "ema_update": False, **vq_args}
        self.vq = VectorQuantize(dim=cfg.width, **args)
        self.num_codes = cfg.codebook.num_codes
        self.decay = cfg.codebook.decay
        self.dead_threshold = cfg.codebook.dead_threshold
        self.register_buffer("usage", torch.zeros(self.num_codes))  # p_k, as the built-in codebook's

    @property
    def updating(self) -> bool:
        """The usage is updated as the codewords are: in training mode while they train (frozen: never)."""
        return self.training and any(p.requires_grad for p in self.vq.parameters())

    def forward(self, *tokens: torch.Tensor) -> tuple[Any, ...]:
        shapes = [t.shape for t in tokens]
        flat = torch.cat([t.float().reshape(-1, t.shape[-1]) for t in tokens]).unsqueeze(0)  # [1, M, D]
        quantised, indices, loss = self.vq(flat)
        if not self.vq.training:
            # VectorQuantize returns a zero loss in eval mode: the error the training loss measures, on this batch
            loss = self.vq.commitment_weight * F.mse_loss(quantised, flat)
        quantised, indices = quantised[0], indices[0]
        freq = torch.bincount(indices.reshape(-1), minlength=self.num_codes).float() / max(1, indices.numel())
        if self.updating:
            with torch.no_grad():
                if torch.distributed.is_available() and torch.distributed.is_initialized():
                    freq = freq.clone()  # every rank's tokens count (DDP averages gradients only)
                    torch.distributed.all_reduce(freq)
                    freq /= torch.distributed.get_world_size()
                self.usage.mul_(self.decay).add_(freq, alpha=1 - self.decay)
        qs, idx, start = [], [], 0
        for s in shapes:
            m = s[:-1].numel()
            qs.append(quantised[start : start + m].reshape(s))
            idx.append(indices[start : start + m].reshape(s[:-1]))
            start += m
        stats = {**usage_stats(indices),
                 "dead_codes": (self.usage < self.dead_threshold / self.num_codes).sum().float().detach()}
        return (*qs, *idx, loss.sum(), stats)
