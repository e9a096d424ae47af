"""Lossless-at-millimetre depth storage: float32 metres <-> uint16 millimetres.

0 encodes a missing pixel (a hole, as a real depth sensor reports it) and decodes back to 0 m, so
downstream code can tell holes from valid depth. 65.535 m is far beyond any tabletop far plane.
"""

from __future__ import annotations

import torch

DEPTH_DTYPE = torch.uint16
DEPTH_UNITS = "mm"
DEPTH_SCALE_M = 0.001  # metres per stored unit
MAX_DEPTH_M = 65535 * DEPTH_SCALE_M


def encode_depth(depth_m: torch.Tensor) -> torch.Tensor:
    """float metres -> uint16 millimetres (rounded; NaN/negative -> 0 = missing)."""
    if not depth_m.is_floating_point():
        raise TypeError(f"encode_depth expects float metres, got dtype {depth_m.dtype}")
    d = torch.nan_to_num(depth_m.float(), nan=0.0, posinf=0.0, neginf=0.0)
    mm = torch.round(d / DEPTH_SCALE_M).clamp_(0, 65535)
    return mm.to(torch.int32).to(DEPTH_DTYPE)


def decode_depth(depth_mm: torch.Tensor) -> torch.Tensor:
    """uint16 millimetres -> float32 metres (0 stays 0 = missing)."""
    if depth_mm.dtype != DEPTH_DTYPE:
        raise TypeError(f"decode_depth expects {DEPTH_DTYPE} millimetres, got dtype {depth_mm.dtype}")
    return depth_mm.to(torch.float32).mul_(DEPTH_SCALE_M)  # direct u16 -> f32: one pass, exact
