"""Masked-autoencoder pre-training of the shared ViT (He et al., CVPR 2022; MVP / VC-1 for control).

The ViT sees a random ``1 - mask_ratio`` of its patches; a light decoder (its own width and blocks, mask
tokens, positional embeddings) reconstructs the pixels of the hidden ones; the loss is the mean squared
error over the *masked* patches only, on per-patch normalised pixels (``norm_pix``, MAE's default). Once
trained, only the ViT is kept: frozen, it encodes RGB and depth alike in every later stage.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from di2_trl.config import Config
from di2_trl.modules.common import check_last_dims
from di2_trl.modules.vit import ViT, _Block


@dataclass
class MAEConfig(Config):
    BOUNDS: ClassVar[dict[str, str]] = {
        "mask_ratio": "(0, 1)",
        "decoder_width": "[1, inf)",
        "decoder_depth": "[1, inf)",
        "decoder_heads": "[1, inf)",
    }
    mask_ratio: float = 0.75
    decoder_width: int = 64
    decoder_depth: int = 1
    decoder_heads: int = 2
    norm_pix: bool = True  # targets are each patch's pixels standardised over the patch


def patchify(images: torch.Tensor, patch: int) -> torch.Tensor:
    """[B, C, H, W] → [B, (H/p)·(W/p), p·p·C], patches in the ViT's row-major order, pixels (row, col, channel)."""
    b, c, h, w = images.shape
    x = images.reshape(b, c, h // patch, patch, w // patch, patch)
    return x.permute(0, 2, 4, 3, 5, 1).reshape(b, (h // patch) * (w // patch), patch * patch * c)


def random_masking(batch: int, num_patches: int, keep: int, generator: torch.Generator | None = None,
                   device: torch.device | str = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """Per image, a uniformly random set of ``keep`` visible patches. Returns ``ids_keep`` [B, keep] (the
    visible patches' indices) and ``mask`` [B, N] (1 = hidden, the patches the loss is computed on)."""
    noise = torch.rand(batch, num_patches, generator=generator, device=device)
    ids_keep = noise.argsort(dim=1)[:, :keep]
    mask = torch.ones(batch, num_patches, device=device)
    mask.scatter_(1, ids_keep, 0.0)
    return ids_keep, mask


class MAEDecoder(nn.Module):
    """Visible tokens of the ViT → the pixels of every patch ([B, N, p·p·3])."""

    def __init__(self, vit: ViT, cfg: MAEConfig) -> None:
        super().__init__()
        n, d = vit.num_patches, cfg.decoder_width
        self.embed = nn.Linear(vit.cfg.width, d)
        self.mask_token = nn.Parameter(torch.zeros(d))
        self.pos = nn.Parameter(torch.randn(n, d) * 0.02)
        self.blocks = nn.ModuleList(_Block(d, cfg.decoder_heads, 4.0) for _ in range(cfg.decoder_depth))
        self.norm = nn.LayerNorm(d)
        self.pred = nn.Linear(d, vit.cfg.patch ** 2 * 3)

    def forward(self, visible: torch.Tensor, ids_keep: torch.Tensor, num_patches: int) -> torch.Tensor:
        b, _, _ = visible.shape
        x = self.mask_token.expand(b, num_patches, -1).clone()
        x.scatter_(1, ids_keep.unsqueeze(-1).expand(-1, -1, x.shape[-1]), self.embed(visible))
        x = x + self.pos
        for blk in self.blocks:
            x = blk(x)
        return self.pred(self.norm(x))


def encode_visible(vit: ViT, images: torch.Tensor, ids_keep: torch.Tensor) -> torch.Tensor:
    """The ViT's forward on the visible patches only (its own patch embedding, positions, blocks, norm)."""
    x = vit.patch_embed(images).flatten(2).transpose(1, 2) + vit.pos
    x = x.gather(1, ids_keep.unsqueeze(-1).expand(-1, -1, x.shape[-1]))
    x = vit.pre_norm(x)
    for blk in vit.blocks:
        x = blk(x)
    return vit.norm(x)


def masked_reconstruction_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                               norm_pix: bool) -> torch.Tensor:
    """MAE's loss: per-patch MSE averaged over the hidden patches (``mask`` = 1) only."""
    if norm_pix:
        mean, var = target.mean(-1, keepdim=True), target.var(-1, keepdim=True)
        target = (target - mean) / (var + 1e-6).sqrt()
    per_patch = (pred - target).pow(2).mean(-1)
    return (per_patch * mask).sum() / mask.sum()


class MAELoss(LossModule):
    """Masked-autoencoder loss; owns the ViT (``network``) and its decoder (TorchRL's loss convention).

    Reads normalised images ``[B, 3, S, S]`` (``tensor_keys.image``) and writes ``loss_mae``. Masks come from
    torch's global RNG, which step checkpoints save, so a resumed run draws the same ones."""

    @dataclass
    class _AcceptedKeys:
        image: NestedKey = "image"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, network: ViT, cfg: MAEConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or MAEConfig()
        self.network = network
        self.decoder = MAEDecoder(network, self.cfg)
        self.keep = max(1, round(network.num_patches * (1 - self.cfg.mask_ratio)))

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def reconstruct(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Predicted patches, their targets (raw pixels) and the mask, for one batch of images."""
        s = self.network.cfg.image_size
        check_last_dims(images, (3, s, s), "MAE input image")
        n = self.network.num_patches
        ids_keep, mask = random_masking(images.shape[0], n, self.keep, device=images.device)
        pred = self.decoder(encode_visible(self.network, images, ids_keep), ids_keep, n)
        return pred, patchify(images, self.network.cfg.patch), mask

    def forward(self, td: TensorDictBase) -> TensorDict:
        images = td.get(self.tensor_keys.image, None)
        if images is None:
            raise KeyError(f"MAELoss: input has no '{self.tensor_keys.image}' (keys: {sorted(map(str, td.keys()))})")
        pred, target, mask = self.reconstruct(images)
        loss = masked_reconstruction_loss(pred, target, mask, self.cfg.norm_pix)
        return TensorDict({"loss_mae": loss}, [])

