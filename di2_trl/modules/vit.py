"""Plain-PyTorch ViT encoder shared by RGB and depth (same weights), freezable, safetensors weights."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from di2_trl.io import read_json
from di2_trl.modules.common import Attention, FeedForward, FreezableEncoder, PerKey, check_last_dims, flatten_batch
from di2_trl.modules.config import ViTConfig
from di2_trl.tensors import load_into, parse_tensors, read_tensor_file


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, dim // heads)
        self.ff = FeedForward(dim, int(mlp_ratio))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm(x)
        x = x + self.attn(h, h)
        return x + self.ff(x)


class ViT(FreezableEncoder):
    """Patch embedding + pre-LN transformer; returns the patch tokens (no CLS), [..., N, width]."""

    def __init__(self, cfg: ViTConfig) -> None:
        super().__init__()
        if cfg.image_size % cfg.patch:
            raise ValueError(f"vit.image_size={cfg.image_size} is not a multiple of vit.patch={cfg.patch}")
        self.cfg = cfg
        self.num_patches = (cfg.image_size // cfg.patch) ** 2
        self.patch_embed = nn.Conv2d(3, cfg.width, cfg.patch, cfg.patch)
        self.pos = nn.Parameter(torch.randn(self.num_patches, cfg.width) * 0.02)
        self.pre_norm = nn.LayerNorm(cfg.width)
        self.blocks = nn.ModuleList(_Block(cfg.width, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(cfg.width)
        if cfg.freeze:
            self.freeze()

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        s = self.cfg.image_size
        check_last_dims(images, (3, s, s), "ViT input image")
        x, lead = flatten_batch(images, 3)
        x = self.patch_embed(x).flatten(2).transpose(1, 2) + self.pos
        x = self.pre_norm(x)
        for blk in self.blocks:
            x = blk(x)
        x = self.norm(x)
        return x.reshape(*lead, self.num_patches, self.cfg.width)


ENCODER_RECORD = "encoder.json"  # written beside the weights by `di2 train encoder`: config + checksums
ARCH_FIELDS = ("image_size", "patch", "width", "depth", "heads", "mlp_ratio")


def load_vit_weights(vit: ViT, path: str | Path) -> None:
    """Load weights from a local safetensors file; the error lists missing/unexpected/misshapen keys.
    A file with an ``encoder.json`` beside it (an encoder run's output) is verified against its checksums
    and its ViT architecture; any other file is read as is (no checksum is recorded for it)."""

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ViT weights not found: {path}")
    record = path.parent / ENCODER_RECORD
    rec = read_json(record, "encoder record") if record.is_file() else None
    if isinstance(rec, dict) and rec.get("file") == path.name:
        arch = rec.get("vit") or {}
        bad = [f"{k}: weights {arch.get(k)} != model {getattr(vit.cfg, k)}" for k in ARCH_FIELDS
               if k in arch and arch[k] != getattr(vit.cfg, k)]
        if bad:
            raise ValueError(f"{path}: these ViT weights were trained with another architecture ({record}): "
                             + "; ".join(bad))
        state = read_tensor_file(path, rec, recorded_in=record, what="ViT weights")
    else:
        state = parse_tensors(path.read_bytes(), path)
    frozen = vit.frozen
    load_into(vit, state, source=path, what=f"the ViT (config {vit.cfg.to_dict()})", error=ValueError)
    if frozen:
        vit.freeze()


def make_vit(cfg: ViTConfig) -> ViT:
    """The ViT of ``cfg``: from ``cfg.weights`` or, without a file, a random init seeded by ``cfg.init_seed``."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.init_seed)
        vit = ViT(cfg)
    if cfg.weights:
        load_vit_weights(vit, cfg.weights)
    return vit


def vit_module(vit: nn.Module, in_keys: Sequence, out_keys: Sequence) -> TensorDictModule:
    """Encode each camera's image (RGB or preprocessed depth) with the same ViT."""
    return TensorDictModule(PerKey(vit), in_keys=list(in_keys), out_keys=list(out_keys))
