"""Depth realism: a structured-light / active-stereo sensor model in the style of a RealSense D435.

One severity parameter s >= 0 scales every effect; s = 0 returns the input unchanged.
- axial noise growing with z^2 (stereo depth error ~ z^2 / (f * b) * disparity error), part
  per-pixel and part spatially correlated (low-resolution noise, upsampled), as real stereo
  matching produces blotches rather than white noise;
- holes (0 = missing, as the sensor reports): at depth discontinuities (occlusion shadows where only
  one imager sees the surface), below the minimum range, and a sprinkle of random dropouts;
- quantisation in disparity space (sub-pixel step), which gives coarser depth steps far away.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite
from torchrl.envs.transforms import Transform

from di2_trl import keys


@dataclass(frozen=True)
class SensorModel:
    """D435-like constants at severity 1 (datasheet: <2 % error at 2 m, 50 mm baseline, 87° HFOV)."""

    baseline_m: float = 0.05
    hfov_deg: float = 87.0
    native_width: int = 848  # disparity errors are in the sensor's own pixels, whatever the image size
    subpixel: float = 0.08  # disparity error (px, 1 sigma) at severity 1
    quant_subpixel: float = 1 / 32  # disparity quantisation step (px) at severity 1
    min_range_m: float = 0.105
    correlated: float = 0.5  # share of the noise variance that is spatially correlated
    corr_cells: int = 8  # the correlated noise lives on a grid this many times coarser
    edge_jump: float = 0.03  # a jump of inverse depth above this fraction of it marks an edge
    edge_hole_p: float = 0.6  # probability that an edge pixel is missing at severity 1
    dropout_p: float = 0.005  # random missing pixels at severity 1


def depth_noise(
    depth_m: torch.Tensor,
    severity: float,
    *,
    generator: torch.Generator | None = None,
    focal_px: float | None = None,
    sensor: SensorModel = SensorModel(),
) -> torch.Tensor:
    """Noisy copy of ``depth_m`` (float metres ``[..., 1, H, W]``, 0 = missing). ``focal_px`` (of the
    sensor's native imager, where the disparity errors live) defaults to its HFOV at native width."""
    if severity < 0:
        raise ValueError(f"depth noise severity must be >= 0, got {severity}")
    if severity == 0:
        return depth_m
    if depth_m.ndim < 3 or depth_m.shape[-3] != 1:
        raise ValueError(f"depth must be [..., 1, H, W], got {list(depth_m.shape)}")
    lead, (h, w) = depth_m.shape[:-3], depth_m.shape[-2:]
    z = depth_m.reshape(-1, 1, h, w).float()
    b = z.shape[0]
    f = focal_px if focal_px is not None else (sensor.native_width / 2) / math.tan(math.radians(sensor.hfov_deg) / 2)
    fb = f * sensor.baseline_m
    valid = z > 0

    def randn(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=generator, dtype=z.dtype)

    # noise in disparity (px) -> depth: dz = z^2 / (f b) * dd
    sig_d = sensor.subpixel * severity
    gh, gw = max(1, h // sensor.corr_cells), max(1, w // sensor.corr_cells)
    coarse = F.interpolate(randn(b, 1, gh, gw), size=(h, w), mode="bilinear", align_corners=False)
    dd = sig_d * (math.sqrt(sensor.correlated) * coarse + math.sqrt(1 - sensor.correlated) * randn(b, 1, h, w))
    disp = fb / z.clamp_min(1e-6) + dd
    q = sensor.quant_subpixel * severity
    disp = torch.round(disp / q) * q
    out = fb / disp.clamp_min(1e-6)

    # holes at depth discontinuities. Inverse depth is linear in pixel coordinates on any plane, so its
    # second difference is ~0 on flat (even steeply slanted) surfaces and large across an occlusion edge
    inv = 1.0 / z.clamp_min(1e-3)
    pad = F.pad(inv, (1, 1, 1, 1), mode="replicate")
    d2 = torch.maximum(
        (pad[..., 1:-1, 2:] + pad[..., 1:-1, :-2] - 2 * inv).abs(),
        (pad[..., 2:, 1:-1] + pad[..., :-2, 1:-1] - 2 * inv).abs(),
    )
    edge = d2 > sensor.edge_jump * inv
    edge = F.max_pool2d(edge.float(), 3, stride=1, padding=1) > 0  # shadows are a few pixels wide
    u = torch.rand(b, 1, h, w, generator=generator)
    holes = (edge & (u < min(1.0, sensor.edge_hole_p * severity))) | (z < sensor.min_range_m)
    holes |= torch.rand(b, 1, h, w, generator=generator) < min(1.0, sensor.dropout_p * severity)
    holes |= ~valid | (disp <= 0)
    out = torch.where(holes, torch.zeros_like(out), out)
    return out.to(depth_m.dtype).reshape(*lead, 1, h, w)


class DepthNoise(Transform):
    """:func:`depth_noise` as a torchrl Transform (env outputs, reset included, and replay buffers).
    Works on float metres: place it after :class:`~di2_trl.data.transforms.DecodeFrames` in a buffer."""

    def __init__(
        self,
        in_keys: Sequence[tuple[str, str]] | None = None,
        *,
        severity: float = 1.0,
        seed: int | None = 0,
        focal_px: float | None = None,
        sensor: SensorModel = SensorModel(),
    ):
        in_keys = list(in_keys) if in_keys is not None else [keys.depth(c) for c in keys.CAMERAS]
        super().__init__(in_keys=in_keys, out_keys=list(in_keys))
        if severity < 0:
            raise ValueError(f"depth noise severity must be >= 0, got {severity}")
        self.severity, self.focal_px, self.sensor = severity, focal_px, sensor
        self.generator = torch.Generator()
        if seed is not None:
            self.generator.manual_seed(seed)
        self._far: float | None = None  # the env's far plane, once the transform sits in an env

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        out = depth_noise(obs, self.severity, generator=self.generator, focal_px=self.focal_px, sensor=self.sensor)
        # the env reports depth clipped to its far plane; noisy depth keeps that range (0 = hole)
        return out.clamp_max(self._far) if self._far is not None and self.severity > 0 else out

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        # holes are reported as 0 m, below the camera's near plane: widen the lower bound
        for key in self.in_keys:
            spec = observation_spec.get(key, None)
            if isinstance(spec, Bounded):
                high = spec.space.high
                self._far = float(high.max()) if self._far is None else max(self._far, float(high.max()))
                observation_spec.set(
                    key, Bounded(torch.zeros_like(high), high, shape=spec.shape, dtype=spec.dtype, device=spec.device)
                )
        return observation_spec

    def __repr__(self) -> str:
        return f"DepthNoise(severity={self.severity}, keys={self.in_keys})"
