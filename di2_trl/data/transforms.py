"""Buffer-side conversion of stored frames: uint8 RGB -> float [0, 1], uint16 mm -> float metres — a
torchrl ``Transform`` so it can sit in a replay buffer (or an env), on any leading batch dims. The
release's depth preprocessing for the ViT is the model's own (``di2_trl.modules.depth_preprocess``)."""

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
