"""Camera placement and calibration (intrinsics/extrinsics) in MuJoCo's convention."""

from __future__ import annotations

import math

import mujoco
import numpy as np

CAMERA_NAMES: tuple[str, ...] = ("front", "wrist")
FRONT_POS = (1.25, 0.0, 0.78)
FRONT_TARGET = (0.34, 0.0, 0.13)
FRONT_FOVY = 58.0
WRIST_FOVY = 75.0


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
