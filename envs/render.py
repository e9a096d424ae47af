"""Offscreen RGB + metric depth of several cameras, one GL pass per camera.

One ``mjv_updateScene`` + ``mjr_render`` + ``mjr_readPixels`` per camera reads colour and z-buffer
together (about twice as fast as two ``mujoco.Renderer`` calls). The GL context is created on first
use, so an env can be pickled to a ``ParallelEnv`` worker before it ever renders.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import mujoco
import numpy as np


def _gl_context_class():
    """The GL backend named by MUJOCO_GL (default EGL), chosen here rather than at ``import mujoco``:
    another library may have imported mujoco before ``envs`` set MUJOCO_GL (torchrl does)."""
    backend = os.environ.get("MUJOCO_GL", "egl").lower()
    if backend == "egl":
        from mujoco.egl import GLContext  # noqa: PLC0415

        return GLContext
    if backend == "osmesa":
        from mujoco.osmesa import GLContext  # noqa: PLC0415

        return GLContext
    return mujoco.GLContext


class CameraRenderer:
    """``depth=False``: colour only; the z-buffer is not read back (RGB-only evaluation:
    ``make_env(..., depth=False)``)."""

    def __init__(self, model: mujoco.MjModel, cameras: Sequence[str], height: int, width: int, *,
                 depth: bool = True) -> None:
        if height < 8 or width < 8:
            raise ValueError(f"image size must be at least 8x8, got {height}x{width}")
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(
                f"image {height}x{width} exceeds the model's offscreen buffer "
                f"{model.vis.global_.offheight}x{model.vis.global_.offwidth}"
            )
        self.model = model
        self.height, self.width = height, width
        self.depth = depth
        self.cam_ids = {}
        for c in cameras:
            cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, c)
            if cid < 0:
                raise ValueError(f"unknown camera {c!r}")
            self.cam_ids[c] = cid
        extent = model.stat.extent
        self.near = float(model.vis.map.znear * extent)
        self.far = float(model.vis.map.zfar * extent)
        self._gl = None
        self._ctx = None
        self._scene = None
        self._opt = mujoco.MjvOption()
        # hide collision-only geoms (group 3) and sites
        self._opt.geomgroup[3] = 0
        self._opt.sitegroup[:] = 0
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._viewport = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), np.uint8)
        self._z = np.empty((height, width), np.float32) if depth else None
        # metric depth = near / (1 - z * (1 - near / far)) of the non-linear z-buffer value z in [0, 1]
        self._z_scale = 1.0 - self.near / self.far

    def _ensure(self) -> None:
        if self._ctx is not None:
            return
        self._gl = _gl_context_class()(max(self.width, 64), max(self.height, 64))
        self._gl.make_current()
        self._ctx = mujoco.MjrContext(self.model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._scene = mujoco.MjvScene(self.model, maxgeom=1000)

    def render(self, data: mujoco.MjData) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
        """{camera: (rgb uint8 [3,H,W], depth float32 [1,H,W] metres in [near, far], or None with
        ``depth=False``)}; row 0 = top. Every call returns new arrays (an observation keeps them)."""
        self._ensure()
        self._gl.make_current()
        out = {}
        first = True
        for name, cid in self.cam_ids.items():
            self._cam.fixedcamid = cid
            if first:
                mujoco.mjv_updateScene(self.model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL,
                                       self._scene)
                first = False
            else:
                # the geoms do not depend on the camera: move it and rebuild the lights only (~7% faster)
                mujoco.mjv_updateCamera(self.model, data, self._cam, self._scene)
                mujoco.mjv_makeLights(self.model, data, self._scene)  # the headlight follows the camera
            mujoco.mjr_render(self._viewport, self._scene, self._ctx)
            mujoco.mjr_readPixels(self._rgb, self._z, self._viewport, self._ctx)
            # GL rows are bottom-up
            rgb = np.ascontiguousarray(self._rgb[::-1].transpose(2, 0, 1))
            out[name] = (rgb, self._linear_depth() if self._z is not None else None)
        return out

    def _linear_depth(self) -> np.ndarray:
        """The z-buffer as metric depth, [1, H, W], rows flipped: computed in place in the returned array, in
        float32, the same operations in the same order as ``clip(near / (1 - z * scale), near, far)``."""
        d = np.empty((1, self.height, self.width), np.float32)
        v = d[0]
        np.multiply(self._z[::-1], self._z_scale, out=v)
        np.subtract(1.0, v, out=v)
        np.divide(self.near, v, out=v)
        np.clip(v, self.near, self.far, out=v)
        return d

    def release(self) -> None:
        """Release the GL context from the calling thread, so that another thread can render next.
        An EGL context is current to one thread at a time: an env built and reset in one thread (a Ray
        actor's constructor) and stepped in another (its methods) failed with EGL_BAD_ACCESS. Releasing
        costs a few ms, so the env does it once per episode (at reset), not per frame."""
        if self._gl is not None and _gl_context_class().__module__ == "mujoco.egl":
            from mujoco.egl import EGL  # noqa: PLC0415

            EGL.eglReleaseThread()

    def close(self) -> None:
        # mjr_freeContext deletes GL objects by name in whichever context is current, and every
        # context numbers its objects alike: freeing ours while another env's context is current
        # deleted that env's offscreen buffers (its front and wrist images then came out equal)
        if self._ctx is not None:
            self._gl.make_current()
            self._ctx.free()
            self._ctx = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __del__(self) -> None:
        # an env dropped without close(): free in our own context, not in whichever is current
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown may already have torn down EGL
            pass
