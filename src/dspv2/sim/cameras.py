"""Offscreen RGB-D rendering of the robot's cameras, intrinsics and OpenCV extrinsics.

Settings follow ``reference/simulation_notes.md``: no shadows and no MSAA (set in the MJCF by
:class:`~dspv2.sim.mjcf.SceneBuilder`), and a depth camera's RGB and depth come from **one**
``mjr_readPixels`` call after one render pass (separate passes cost ~1.6x).

Conventions:

- intrinsics ``(fx, fy, cx, cy)`` in pixels, pixel (0, 0) centred at (0, 0) (OpenCV): square
  pixels, ``f = (H / 2) / tan(fovy / 2)``, ``cx = (W - 1) / 2``, ``cy = (H - 1) / 2``, computed for
  the size actually rendered (so they scale with it: half the width, half the focal length);
- ``T_base_cam`` maps OpenCV camera coordinates (+x right, +y down, +z forward) to the base
  frame. MuJoCo cameras look along their -z with +y up, hence ``R_cv = R_mj @ diag(1, -1, -1)``;
- depth: metric distance along the optical axis (z in the OpenCV camera frame), float32 metres,
  0 where nothing was hit or beyond ``depth_max``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import mujoco
import numpy as np

from dspv2 import geometry

MJ_TO_CV = np.diag([1.0, -1.0, -1.0])

VIEW_ORDER = ("overview", "head", "left_wrist", "right_wrist", "torso")


def tile_frame(rgb: dict[str, np.ndarray], order: Sequence[str] | None = None) -> np.ndarray:
    """Tile camera images (same size) into a near-square grid, in ``order`` (default: view order)."""
    names = [c for c in (order or VIEW_ORDER) if c in rgb] + [
        c for c in rgb if c not in (order or VIEW_ORDER)
    ]
    if not names:
        raise ValueError("no camera images to tile")
    h, w = rgb[names[0]].shape[:2]
    cols = math.ceil(math.sqrt(len(names)))
    rows = math.ceil(len(names) / cols)
    out = np.zeros((rows * h, cols * w, 3), dtype=np.uint8)
    for i, name in enumerate(names):
        r, c = divmod(i, cols)
        img = rgb[name]
        if img.shape[:2] != (h, w):
            raise ValueError(f"camera {name!r} image is {img.shape[:2]}, expected {(h, w)} like {names[0]!r}")
        out[r * h : (r + 1) * h, c * w : (c + 1) * w] = img
    return out


def _gl_context(width: int, height: int):
    """An offscreen GL context for ``MUJOCO_GL`` (default ``egl``), even if mujoco was imported first.

    ``mujoco.GLContext`` is fixed when mujoco is imported; a process that imported mujoco before
    setting ``MUJOCO_GL`` would get GLFW, which needs a display. Pick the backend explicitly.
    """
    backend = os.environ.setdefault("MUJOCO_GL", "egl").lower()
    try:
        if backend == "egl":
            from mujoco.egl import GLContext
        elif backend == "osmesa":
            from mujoco.osmesa import GLContext
        else:
            GLContext = mujoco.GLContext  # noqa: N806
        return GLContext(width, height)
    except Exception as err:  # noqa: BLE001 - name the backend and the fix
        raise RuntimeError(
            f"cannot create an offscreen OpenGL context with MUJOCO_GL={backend!r}: {err}. Headless machines "
            "need EGL (Debian: libegl1 libgl1-mesa-dri libegl-mesa0) or MUJOCO_GL=osmesa (libosmesa6)."
        ) from err


def intrinsics(model: mujoco.MjModel, camera: str, width: int, height: int) -> np.ndarray:
    """(fx, fy, cx, cy) of a MuJoCo camera rendered at ``width`` x ``height``."""
    fovy = math.radians(float(model.cam_fovy[model.camera(camera).id]))
    f = (height / 2.0) / math.tan(fovy / 2.0)
    return np.array([f, f, (width - 1) / 2.0, (height - 1) / 2.0], dtype=np.float64)


def T_world_cam(data: mujoco.MjData, cam_id: int) -> np.ndarray:
    """World pose of a camera in the OpenCV convention."""
    T = np.eye(4)
    T[:3, :3] = data.cam_xmat[cam_id].reshape(3, 3) @ MJ_TO_CV
    T[:3, 3] = data.cam_xpos[cam_id]
    return T


def T_base_cams(
    model: mujoco.MjModel, data: mujoco.MjData, cameras: tuple[str, ...], T_world_base: np.ndarray
):
    """``{camera: T_base_cam}`` (OpenCV) for the current state."""
    inv = geometry.invert_transform(T_world_base)
    return {c: inv @ T_world_cam(data, model.camera(c).id) for c in cameras}


class CameraRenderer:
    """Renders a fixed set of model cameras at one image size through an offscreen GL context.

    Args:
        model: compiled model (its ``vis.global_.offwidth/offheight`` must be >= the image size).
        cameras: camera names, rendered in this order.
        width, height: image size in pixels.
        depth_cameras: cameras whose depth is read too.
        depth_max: depth beyond this (metres) is reported as 0 (invalid).
        znear, zfar: clip planes in metres (converted to MuJoCo's fractions of ``stat.extent``).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        cameras: tuple[str, ...],
        width: int,
        height: int,
        depth_cameras: tuple[str, ...] = ("head",),
        depth_max: float = 10.0,
        znear: float = 0.02,
        zfar: float = 30.0,
    ) -> None:
        for c in (*cameras, *depth_cameras):
            if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, c) < 0:
                names = [model.camera(i).name for i in range(model.ncam)]
                raise ValueError(f"model has no camera {c!r}; cameras: {names}")
        if model.vis.global_.offwidth < width or model.vis.global_.offheight < height:
            raise ValueError(
                f"image size {width}x{height} exceeds the model's offscreen buffer "
                f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}"
            )
        self.model = model
        self.cameras = tuple(cameras)
        self.depth_cameras = tuple(depth_cameras)
        self.width, self.height = int(width), int(height)
        self.depth_max = float(depth_max)
        extent = float(model.stat.extent)
        model.vis.map.znear = znear / extent
        model.vis.map.zfar = zfar / extent
        self.znear, self.zfar = znear, zfar
        self._gl = _gl_context(self.width, self.height)
        self._gl.make_current()
        self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR  # 1 at znear .. 0 at zfar
        self._scene = mujoco.MjvScene(model, maxgeom=2000)
        self._opt = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._cam_ids = {c: model.camera(c).id for c in self.cameras}
        self._rgb = np.empty((self.height, self.width, 3), dtype=np.uint8)
        self._depth = np.empty((self.height, self.width), dtype=np.float32)

    def intrinsics(self) -> dict[str, np.ndarray]:
        return {c: intrinsics(self.model, c, self.width, self.height) for c in self.cameras}

    def _to_metres(self, buf: np.ndarray) -> np.ndarray:
        """Reverse-Z depth buffer (1 = near, 0 = far) -> metric depth along the optical axis."""
        n, f = self.znear, self.zfar
        b = buf.astype(np.float64)
        with np.errstate(divide="ignore"):
            z = (f * n) / (n + b * (f - n))
        z[(b <= 0.0) | (z > self.depth_max)] = 0.0
        return z.astype(np.float32)

    def render(self, data: mujoco.MjData) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """``({cam: uint8 (H, W, 3)}, {depth cam: float32 (H, W)})`` for the current state."""
        self._gl.make_current()
        rgb_out, depth_out = {}, {}
        for cam in self.cameras:
            self._cam.fixedcamid = self._cam_ids[cam]
            mujoco.mjv_updateScene(
                self.model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene
            )
            mujoco.mjr_render(self._rect, self._scene, self._ctx)
            want_depth = cam in self.depth_cameras
            mujoco.mjr_readPixels(self._rgb, self._depth if want_depth else None, self._rect, self._ctx)
            rgb_out[cam] = np.flipud(self._rgb).copy()  # GL rows are bottom-up
            if want_depth:
                depth_out[cam] = self._to_metres(np.flipud(self._depth))
        return rgb_out, depth_out

    def render_geom_ids(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """``{cam: int32 (H, W)}`` id of the model geom seen at each pixel (-1 = none): for checks
        of what a camera sees (segmentation rendering; not an observation)."""
        self._gl.make_current()
        flags = self._scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        out = {}
        try:
            for cam in self.cameras:
                self._cam.fixedcamid = self._cam_ids[cam]
                mujoco.mjv_updateScene(
                    self.model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene
                )
                mujoco.mjr_render(self._rect, self._scene, self._ctx)
                mujoco.mjr_readPixels(self._rgb, None, self._rect, self._ctx)
                rgb = np.flipud(self._rgb).astype(np.int64)
                seg = rgb[..., 0] + 256 * rgb[..., 1] + 65536 * rgb[..., 2] - 1  # scene geom index
                lookup = np.full(self._scene.ngeom + 1, -1, dtype=np.int32)
                for i in range(self._scene.ngeom):
                    g = self._scene.geoms[i]
                    if g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                        lookup[i] = g.objid
                seg[(seg < 0) | (seg >= self._scene.ngeom)] = self._scene.ngeom
                out[cam] = lookup[seg]
        finally:
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 0
        return out

    def close(self) -> None:
        if getattr(self, "_ctx", None) is not None:
            self._ctx.free()
            self._ctx = None
        if getattr(self, "_gl", None) is not None:
            self._gl.free()
            self._gl = None

    def __del__(self) -> None:  # pragma: no cover - best effort at interpreter exit
        try:  # noqa: SIM105 - contextlib may already be torn down at interpreter exit
            self.close()
        except Exception:  # noqa: BLE001, S110 - and the GL library too
            pass
