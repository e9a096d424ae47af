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
"""

from __future__ import annotations

from typing import Any

import torch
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

    def forward(self, *tokens: torch.Tensor) -> tuple[Any, ...]:
        shapes = [t.shape for t in tokens]
        flat = torch.cat([t.float().reshape(-1, t.shape[-1]) for t in tokens]).unsqueeze(0)  # [1, M, D]
        quantised, indices, loss = self.vq(flat)
        quantised, indices = quantised[0], indices[0]
        qs, idx, start = [], [], 0
        for s in shapes:
            m = s[:-1].numel()
            qs.append(quantised[start : start + m].reshape(s))
            idx.append(indices[start : start + m].reshape(s[:-1]))
            start += m
        return (*qs, *idx, loss.sum(), usage_stats(indices))
