"""What the front camera sees of a task: each object's width in pixels and the image's background fraction,
from a segmentation render of the reset scene (how the front view's framings, envs.cameras.FRONT_VIEWS,
were chosen and are tested)."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np


@dataclass
class Framing:
    """One front-camera render of a reset scene."""

    front_view: str
    size: int
    object_px: dict[str, int]  # object name -> columns its geoms cover
    background: float  # fraction of pixels on the floor, the table's legs or nothing (beyond the table)
    rgb: np.ndarray  # [H, W, 3] uint8


def measure_front_view(task: str, front_view: str, *, size: int = 64, init_seed: int = 0) -> Framing:
    """Render ``task``'s scene after reset (initial state ``init_seed``) from the front camera of framing
    ``front_view`` at ``size`` px and measure it."""
    from di2_trl.envs.env import EnvConfig, TabletopEnv

    env = TabletopEnv(task, config=EnvConfig(height=size, width=size, cameras=("front",), front_view=front_view),
                      init_seeds=[init_seed])
    try:
        env.reset()
        model, data = env.model, env.data
        mujoco.mj_forward(model, data)
        rgb, seg = _render_segmented(model, data, size)
        table = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "table")
        world_geom = np.zeros(model.ngeom + 1, bool)  # index -1 (nothing) maps to the last entry
        world_geom[:-1] = model.geom_bodyid == 0
        world_geom[table] = False
        world_geom[-1] = True
        background = float(world_geom[seg].mean())
        body_of = np.append(model.geom_bodyid, -1)[seg]
        widths = {}
        for name, info in env.world.objects.items():
            bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, info.body)
            cols = np.flatnonzero((body_of == bid).any(axis=0))
            widths[name] = int(cols.size)
        return Framing(front_view, size, widths, background, rgb)
    finally:
        env.close()


def _render_segmented(model: mujoco.MjModel, data: mujoco.MjData, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(rgb [H, W, 3] uint8, geom id [H, W], -1: nothing) of the front camera, in the env's GL backend."""
    from di2_trl.envs.render import _gl_context_class

    gl = _gl_context_class()(size, size)
    gl.make_current()
    try:
        ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, ctx)
        scene, opt, cam = mujoco.MjvScene(model, maxgeom=1000), mujoco.MjvOption(), mujoco.MjvCamera()
        opt.geomgroup[3] = 0  # as the env renders: no collision-only geoms
        cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        cam.fixedcamid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "front")
        rect = mujoco.MjrRect(0, 0, size, size)
        mujoco.mjv_updateScene(model, data, opt, None, cam, mujoco.mjtCatBit.mjCAT_ALL, scene)
        out = []
        for segment in (0, 1):
            scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = segment
            scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = segment
            mujoco.mjr_render(rect, scene, ctx)
            buf = np.empty((size, size, 3), np.uint8)
            mujoco.mjr_readPixels(buf, None, rect, ctx)
            out.append(np.flipud(buf))
        rgb, ids = out
        # segmentation colour = scene geom index + 1 (0: nothing); scene geoms point back to model geoms
        index = ids[..., 0].astype(np.int64) + (ids[..., 1].astype(np.int64) << 8) + \
            (ids[..., 2].astype(np.int64) << 16) - 1
        geom_of = np.array([scene.geoms[i].objid if scene.geoms[i].objtype == mujoco.mjtObj.mjOBJ_GEOM else -1
                            for i in range(scene.ngeom)] + [-1])
        seg = geom_of[np.where(index < 0, scene.ngeom, np.minimum(index, scene.ngeom))]
        ctx.free()
        return rgb.copy(), seg
    finally:
        gl.free()
