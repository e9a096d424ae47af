"""Buffer-side transforms of stored frames: uint8 RGB -> float [0, 1] and uint16 mm -> float metres
(``DecodeFrames``), and the random-shift augmentation (``RandomShift``) — torchrl ``Transform``s, so
they sit in a replay buffer (or an env), on any leading batch dims. The release's depth preprocessing
for the ViT is the model's own (``di2_trl.modules.depth_preprocess``)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from di2_trl import keys
from di2_trl.data.depth_codec import DEPTH_DTYPE, decode_depth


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
