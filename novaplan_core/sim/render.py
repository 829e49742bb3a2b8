"""Offscreen RGB-D rendering of the front camera, one GL pass per frame.

MuJoCo's ``Renderer`` reads colour and depth in two separate render passes; on a
software GL (llvmpipe) that doubles the cost of every video frame, so this class
renders once and reads both buffers. Shadows and anti-aliasing are off.

Each camera's GL context is current only while it draws (``GLContext.as_current``): left
current, an EGL context stays bound to the thread that used it last, even after that
thread exits, and no other thread can make it current. A camera collected on another
thread (the cyclic GC runs on whichever thread allocates) then could not free its
``MjrContext`` in its own context, and the ``MjrContext``'s destructor freed its GL names
in the context current there instead: the live camera's offscreen framebuffer, after
which every render returned the last image drawn (the same frame for every video frame).
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Callable

import mujoco
import numpy as np

from novaplan_core.errors import RenderError

ExtraGeoms = Callable[[mujoco.MjvScene], None]
"""Callback that appends user geoms (e.g. the simulated hand) to the scene before drawing."""

_GL_LOCK = threading.RLock()
"""Serialises GL use. Re-entrant: a camera collected by the GC while this thread draws with another
frees its resources in its own context (``as_current`` then restores the one drawing)."""
_UNFREED: list[mujoco.MjrContext] = []
"""``MjrContext``s whose GL context could not be made current to free them: kept, never destroyed,
because their destructor would free their GL names in whatever context is current instead."""


class RGBDCamera:
    """Renders (rgb uint8 (H, W, 3), depth float32 metres (H, W)) from a named camera."""

    def __init__(self, model: mujoco.MjModel, camera: str | int, width: int, height: int, max_geom: int = 2000):
        self._model = model
        self._width = width
        self._height = height
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = (
            camera if isinstance(camera, int)
            else mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        )
        self._option = mujoco.MjvOption()
        self._scene = mujoco.MjvScene(model, maxgeom=max_geom)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._context: mujoco.MjrContext | None = None
        with _GL_LOCK:
            self._gl = mujoco.GLContext(width, height)
            with self._gl.as_current():
                try:
                    self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
                except mujoco.FatalError as exc:
                    raise RenderError(
                        f"offscreen OpenGL is unavailable ({exc}); MuJoCo chose its GL backend "
                        f"(MUJOCO_GL={os.environ.get('MUJOCO_GL', 'unset')}) when first imported: set "
                        "MUJOCO_GL=egl (or osmesa) or import novaplan_core before mujoco, and install "
                        "libegl1 libgl1-mesa-dri libopengl0 (or libosmesa6)"
                    ) from exc
                mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._rgb = np.empty((height, width, 3), dtype=np.uint8)
        self._zbuf = np.empty((height, width), dtype=np.float32)
        extent = model.stat.extent
        near = np.float32(model.vis.map.znear * extent)
        far = np.float32(model.vis.map.zfar * extent)
        # Window depth z in [0, 1] (standard, not reversed, in this offscreen context)
        # maps to metric depth as near * far / (far - z (far - near)).
        self._near = float(near)
        self._far = float(far)

    def render(self, data: mujoco.MjData, extra: ExtraGeoms | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Draw ``data`` (kinematics must be current) and return (rgb, depth).

        Depth is metres along the optical axis; pixels that see nothing are 0. Any thread may call
        this: the GL context is current on the calling thread only while it draws.
        """
        if self._context is None:
            raise RenderError("this RGBDCamera was closed; make a new one to render")
        with _GL_LOCK, self._gl.as_current():
            mujoco.mjv_updateScene(
                self._model, data, self._option, None, self._camera,
                mujoco.mjtCatBit.mjCAT_ALL, self._scene,
            )
            if extra is not None:
                extra(self._scene)
            mujoco.mjr_render(self._rect, self._scene, self._context)
            mujoco.mjr_readPixels(self._rgb, self._zbuf, self._rect, self._context)
            rgb = np.flipud(self._rgb).copy()
            z = np.flipud(self._zbuf).astype(np.float64)
        depth = self._near * self._far / (self._far - z * (self._far - self._near))
        depth[~np.isfinite(depth) | (depth >= 0.99 * self._far) | (depth <= 0)] = 0.0
        return rgb, depth.astype(np.float32)

    def close(self) -> None:
        """Free the GL resources (from any thread).

        Raises:
            RenderError: the GL context is current on another thread, so its ``MjrContext`` cannot be
                freed; it is kept (``_UNFREED``) rather than freed in the wrong context.
        """
        with _GL_LOCK:
            context, self._context = getattr(self, "_context", None), None
            gl = getattr(self, "_gl", None)
            if context is not None and gl is not None:
                with contextlib.ExitStack() as current:
                    try:
                        current.enter_context(gl.as_current())
                    except Exception as exc:  # PyOpenGL's EGLError, mujoco's RuntimeError
                        _UNFREED.append(context)
                        raise RenderError(
                            f"cannot free a camera's GL resources on thread {threading.current_thread().name!r}: "
                            f"its GL context is current on another thread ({type(exc).__name__}); kept unfreed"
                        ) from exc
                    context.free()
            if gl is not None:
                gl.free()
                self._gl = None

    def __del__(self) -> None:  # best effort; GL may already be gone at exit
        try:
            self.close()
        except Exception:
            pass
