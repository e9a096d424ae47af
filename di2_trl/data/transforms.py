"""Buffer-side conversions of stored frames: uint8 RGB -> float [0, 1], uint16 mm -> float metres,
and the release's depth preprocessing for the ViT. Each is a torchrl ``Transform`` so it can sit in a
replay buffer (or an env), and works on any leading batch dims."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from di2_trl import keys
from di2_trl.data.depth_codec import DEPTH_DTYPE, decode_depth

# OpenCLIP's image normalisation (the release's ViT); the depth image gets the same one
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


class DecodeFrames(Transform):
    """RGB uint8 -> float32 in [0, 1]; depth uint16 millimetres -> float32 metres (0 = missing).
    Already-float inputs are left as they are, so the transform is idempotent."""

    def __init__(self, cams: Sequence[str] = keys.CAMERAS, *, rgb: bool = True):
        self.cams, self.rgb = tuple(cams), rgb
        super().__init__(in_keys=[], out_keys=[])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for cam in self.cams:
            rk, dk = keys.rgb(cam), keys.depth(cam)
            rgb = tensordict.get(rk, None) if self.rgb else None
            if rgb is not None and rgb.dtype == torch.uint8:
                tensordict.set(rk, rgb.to(torch.float32).div_(255.0))
            d = tensordict.get(dk, None)
            if d is not None and d.dtype == DEPTH_DTYPE:
                tensordict.set(dk, decode_depth(d))
        return tensordict

    _call = forward

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self.forward(tensordict_reset)

    def __repr__(self) -> str:
        return f"DecodeFrames(cams={self.cams}, rgb={self.rgb})"


def preprocess_depth(
    depth_m: torch.Tensor,
    *,
    clip: tuple[float, float] = (0.01, 5.0),
    size: tuple[int, int] | None = None,
    mean: Sequence[float] = CLIP_MEAN,
    std: Sequence[float] = CLIP_STD,
) -> torch.Tensor:
    """METHOD.md / release: clip metres to [0.01, 5], divide by 5, copy the channel into 3,
    resize to the RGB size, then the RGB normalisation. ``[..., 1, H, W]`` -> ``[..., 3, h, w]``."""
    lo, hi = clip
    x = depth_m.clamp(lo, hi) / hi
    if size is not None and tuple(x.shape[-2:]) != tuple(size):
        lead = x.shape[:-3]
        x = F.interpolate(x.reshape(-1, *x.shape[-3:]), size=size, mode="bilinear", align_corners=False)
        x = x.reshape(*lead, *x.shape[-3:])
    # (x - m) / s as one fused pass that broadcasts the single channel into three
    scale = 1.0 / torch.tensor(std, dtype=x.dtype).view(3, 1, 1)
    bias = -torch.tensor(mean, dtype=x.dtype).view(3, 1, 1) * scale
    return torch.addcmul(bias, x, scale)


class DepthPreprocess(Transform):
    """Writes ``keys.depth_in(cam)`` (ViT-ready depth, see :func:`preprocess_depth`) from float depth
    in metres; resized to the RGB image's size when the RGB key is present."""

    def __init__(
        self,
        cams: Sequence[str] = keys.CAMERAS,
        *,
        clip: tuple[float, float] = (0.01, 5.0),
        mean: Sequence[float] = CLIP_MEAN,
        std: Sequence[float] = CLIP_STD,
    ):
        self.cams, self.clip, self.mean, self.std = tuple(cams), clip, tuple(mean), tuple(std)
        super().__init__(in_keys=[], out_keys=[])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for cam in self.cams:
            d = tensordict.get(keys.depth(cam))
            if d.dtype == DEPTH_DTYPE:
                d = decode_depth(d)
            rgb = tensordict.get(keys.rgb(cam), None)
            size = tuple(rgb.shape[-2:]) if rgb is not None else None
            out = preprocess_depth(d, clip=self.clip, size=size, mean=self.mean, std=self.std)
            tensordict.set(keys.depth_in(cam), out)
        return tensordict

    _call = forward

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self.forward(tensordict_reset)

    def __repr__(self) -> str:
        return f"DepthPreprocess(cams={self.cams}, clip={self.clip}, mean={self.mean}, std={self.std})"


def shift_images(x: torch.Tensor, dx: torch.Tensor, dy: torch.Tensor, pad: int) -> torch.Tensor:
    """Each image of ``x [..., C, H, W]`` (any dtype) moved by ``(dx, dy) - pad`` pixels, edges repeated:
    the crop at offset ``(dx, dy)`` of the image padded by ``pad`` px with edge replication. ``dx``/``dy``
    hold one offset in ``[0, 2 * pad]`` per image."""
    lead, (c, h, w) = x.shape[:-3], x.shape[-3:]
    flat = x.reshape(-1, c, h, w)
    rows = (torch.arange(h) + dy.view(-1, 1) - pad).clamp_(0, h - 1)  # [n, H]
    cols = (torch.arange(w) + dx.view(-1, 1) - pad).clamp_(0, w - 1)  # [n, W]
    n = torch.arange(flat.shape[0]).view(-1, 1, 1)
    out = flat[n, :, rows[:, :, None], cols[:, None, :]]  # [n, H, W, C]
    return out.permute(0, 3, 1, 2).reshape(*lead, c, h, w)


class RandomShift(Transform):
    """Random-shift augmentation (DrQ's RandomShiftsAug, which the DI² release applies with 10 px on
    the static camera and 4 px on the gripper camera): every frame of every camera in ``pads`` moves by
    an integer offset in ``[-pad, pad]`` on each axis, edges repeated. A frame's RGB and depth move
    together, so depth stays registered to RGB. ``generator`` is the transform's own RNG: its state is
    part of the sampler state a resumed training run restores."""

    def __init__(self, pads: dict[str, int], *, seed: int = 0) -> None:
        bad = {c: p for c, p in pads.items() if not isinstance(p, int) or p < 0}
        if bad:
            raise ValueError(f"random shift pads must be integers >= 0, got {bad}")
        self.pads = {c: p for c, p in pads.items() if p > 0}
        super().__init__(in_keys=[], out_keys=[])
        self.generator = torch.Generator().manual_seed(seed)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for cam, pad in self.pads.items():
            rgb = tensordict.get(keys.rgb(cam), None)
            if rgb is None:
                raise KeyError(f"RandomShift: no {keys.rgb(cam)} in the batch (a feature-cache batch has no "
                               "images to shift: train on images, or drop window.random_shift)")
            n = rgb.shape[:-3].numel()
            dx = torch.randint(0, 2 * pad + 1, (n,), generator=self.generator)
            dy = torch.randint(0, 2 * pad + 1, (n,), generator=self.generator)
            tensordict.set(keys.rgb(cam), shift_images(rgb, dx, dy, pad))
            depth = tensordict.get(keys.depth(cam), None)
            if depth is not None:
                tensordict.set(keys.depth(cam), shift_images(depth, dx, dy, pad))
        return tensordict

    _call = forward

    def __repr__(self) -> str:
        return f"RandomShift(pads={self.pads})"
