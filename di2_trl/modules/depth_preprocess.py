"""RGB normalisation and the release's depth preprocessing (clip, /max, 3 channels, resize, normalise)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict.nn import TensorDictModule
from torch import nn

from di2_trl import keys
from di2_trl.modules.common import PerKey, check_last_dims, flatten_batch
from di2_trl.modules.config import PreprocessConfig


class RGBNormalize(nn.Module):
    """uint8 [0, 255] or float [0, 1] RGB → float32 normalised, resized to ``size`` if needed."""

    def __init__(self, cfg: PreprocessConfig, size: int) -> None:
        super().__init__()
        self.size = size
        self.register_buffer("mean", torch.tensor(cfg.mean).view(3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(cfg.std).view(3, 1, 1), persistent=False)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        check_last_dims(rgb, (3, None, None), "RGB image")
        x = rgb.float() / 255.0 if rgb.dtype == torch.uint8 else rgb.float()
        x = _resize(x, self.size, "bilinear")
        return (x - self.mean) / self.std


class DepthPreprocess(nn.Module):
    """Metric depth [1, H, W] → clip [min, max] m, /max, copy to 3 channels, resize, RGB normalisation.

    Clipping first matters: the background is the far plane (tens of metres).
    """

    def __init__(self, cfg: PreprocessConfig, size: int) -> None:
        super().__init__()
        self.size = size
        self.lo, self.hi = cfg.depth_min, cfg.depth_max
        self.register_buffer("mean", torch.tensor(cfg.mean).view(3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(cfg.std).view(3, 1, 1), persistent=False)

    def forward(self, depth: torch.Tensor) -> torch.Tensor:
        check_last_dims(depth, (1, None, None), "depth image (metres)")
        x = depth.float().clamp(self.lo, self.hi) / self.hi
        x = _resize(x, self.size, "nearest").expand(*x.shape[:-3], 3, self.size, self.size)
        return (x - self.mean) / self.std


def _resize(x: torch.Tensor, size: int, mode: str) -> torch.Tensor:
    if x.shape[-2:] == (size, size):
        return x
    flat, lead = flatten_batch(x, 3)
    kw = {"align_corners": False} if mode == "bilinear" else {}
    out = F.interpolate(flat, size=(size, size), mode=mode, **kw)
    return out.reshape(*lead, *out.shape[1:])


def rgb_preprocess_module(cfg: PreprocessConfig, size: int, cameras: Sequence[str]) -> TensorDictModule:
    return TensorDictModule(
        PerKey(RGBNormalize(cfg, size)),
        in_keys=[keys.rgb(c) for c in cameras],
        out_keys=[keys.rgb_in(c) for c in cameras],
    )


def depth_preprocess_module(cfg: PreprocessConfig, size: int, cameras: Sequence[str]) -> TensorDictModule:
    return TensorDictModule(
        PerKey(DepthPreprocess(cfg, size)),
        in_keys=[keys.depth(c) for c in cameras],
        out_keys=[keys.depth_in(c) for c in cameras],
    )
