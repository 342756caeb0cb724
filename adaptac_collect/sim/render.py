"""Offscreen RGB-D rendering of one fixed camera in a single pass (colour and depth read from the same frame).

The GL context (EGL with MUJOCO_GL=egl) is bound to the thread that creates the renderer; render and close it there.
"""

from __future__ import annotations

import threading

import mujoco
import numpy as np

DEPTH_UNITS_PER_M = 1000.0  # uint16 millimetres
DEPTH_MAX_UNITS = np.iinfo(np.uint16).max


class RGBDRenderer:
    def __init__(self, model: mujoco.MjModel, camera_id: int, width: int, height: int, shadows: bool = False):
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(f"image {width}x{height} exceeds the model's offscreen buffer "
                             f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}; set <visual><global "
                             "offwidth/offheight> (the rig does this from SimRigConfig.image_width/height)")
        self._owner = threading.get_ident()
        self._model = model
        self.width, self.height = width, height
        self._gl = mujoco.GLContext(width, height)
        self._gl.make_current()
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        # Reversed depth map: 1 at the near plane, 0 at the far plane (and where nothing was drawn).
        self._con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=max(1000, 2 * model.ngeom))
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = shadows
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = camera_id
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), dtype=np.uint8)
        self._zbuf = np.empty((height, width), dtype=np.float32)
        extent = model.stat.extent
        self.near_m = float(model.vis.map.znear * extent)
        self.far_m = float(model.vis.map.zfar * extent)

    def _check_thread(self) -> None:
        if threading.get_ident() != self._owner:
            raise RuntimeError("RGBDRenderer used from a thread other than the one that created it; EGL contexts "
                               "are thread-bound: create the renderer in the thread that renders")

    def render(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """(colour (H, W, 3) uint8 RGB, depth (H, W) uint16 mm along the optical axis; 0 = no return)."""
        self._check_thread()
        if self._con is None:
            raise RuntimeError("renderer is closed")
        self._gl.make_current()
        mujoco.mjv_updateScene(self._model, data, self._option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL,
                               self._scene)
        mujoco.mjr_render(self._rect, self._scene, self._con)
        mujoco.mjr_readPixels(self._rgb, self._zbuf, self._rect, self._con)
        colour = np.flipud(self._rgb).copy()
        return colour, self.zbuffer_to_depth_mm(np.flipud(self._zbuf))

    def zbuffer_to_depth_mm(self, zbuf: np.ndarray) -> np.ndarray:
        """Reversed-Z buffer value d (1 near, 0 far) -> metric depth z = n f / (n + d (f - n)) -> uint16 mm."""
        n, f = self.near_m, self.far_m
        d = zbuf.astype(np.float32)
        no_return = d <= 0.0
        z = (n * f) / (n + d * np.float32(f - n))
        mm = np.rint(z * DEPTH_UNITS_PER_M)
        mm[no_return | (z >= f)] = 0
        return np.clip(mm, 0, DEPTH_MAX_UNITS).astype(np.uint16)

    def close(self) -> None:
        if self._con is None:
            return
        self._check_thread()
        self._gl.make_current()
        self._con.free()
        self._con = None
        self._gl.free()
        self._gl = None
