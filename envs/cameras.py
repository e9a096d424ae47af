"""Camera placement and calibration (intrinsics/extrinsics) in MuJoCo's convention."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from di2_trl.views import DEFAULT_FRONT_VIEW, FRONT_VIEW_NAMES  # noqa: F401 - DEFAULT_FRONT_VIEW: re-exported

CAMERA_NAMES: tuple[str, ...] = ("front", "wrist")
FRONT_POS = (1.25, 0.0, 0.78)
FRONT_TARGET = (0.34, 0.0, 0.13)
FRONT_FOVY = 58.0
WRIST_FOVY = 75.0

# chosen by measuring base tasks at 64 px (bench/front_view.py, first 4 base tasks): cubes 5-7 px wide (v1: 2-4),
# no background (v1: 33 %), the hand in view at reset
AGENTVIEW = ((0.95, 0.0, 0.66), (0.36, 0.0, 0.02), 42.0)

# The front camera's framings, by version (EnvConfig.front_view; datasets and checkpoints record theirs). A
# framing is never changed once shipped: a new one gets a new name.
#   "v1": the original view; a 4 cm cube is 2-4 px wide at 64 px, a third of the image is floor or beyond the table.
#   "agentview": framed as LIBERO's agent view (closer and lower, the workspace filling the image); measured
#     in tests/test_front_view.py and bench/front_view.py (cube width, background fraction).
FRONT_VIEWS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float], float]] = {
    "v1": (FRONT_POS, FRONT_TARGET, FRONT_FOVY),
    "agentview": AGENTVIEW,
}
if tuple(FRONT_VIEWS) != FRONT_VIEW_NAMES:  # di2_trl.views checks records against its list
    raise ImportError(f"envs.cameras.FRONT_VIEWS {tuple(FRONT_VIEWS)} != di2_trl.views.FRONT_VIEW_NAMES")


def front_view(name: str) -> tuple[tuple[float, float, float], tuple[float, float, float], float]:
    """``(pos, target, fovy)`` of the front camera's framing ``name``."""
    if name not in FRONT_VIEWS:
        raise ValueError(f"front_view must be one of {sorted(FRONT_VIEWS)}, got {name!r}")
    return FRONT_VIEWS[name]


def look_at_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> tuple[float, ...]:
    """MJCF ``xyaxes`` of a camera at ``pos`` looking at ``target`` (cameras look along -z)."""
    z = np.asarray(pos, float) - np.asarray(target, float)
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(up, float), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return (*x.tolist(), *y.tolist())


def intrinsics(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """Pinhole K for an image whose row 0 is the top (MuJoCo's fovy is vertical)."""
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2)
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def extrinsics(model: mujoco.MjModel, data: mujoco.MjData, cam: str) -> np.ndarray:
    """4x4 camera-to-world transform; the camera looks along its -z, image up is +y."""
    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam)
    t = np.eye(4)
    t[:3, :3] = data.cam_xmat[cid].reshape(3, 3)
    t[:3, 3] = data.cam_xpos[cid]
    return t
