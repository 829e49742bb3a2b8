"""Offscreen RGB-D rendering of the front camera, one GL pass per frame.

MuJoCo's ``Renderer`` reads colour and depth in two separate render passes; on a
software GL (llvmpipe) that doubles the cost of every video frame, so this class
renders once and reads both buffers. Shadows and anti-aliasing are off.

A video holds the arm still while a simulated hand moves, and the FR3's visual meshes
(88k faces) are most of a frame's cost on llvmpipe. So the geoms of one group (the
menagerie's visual group 2) are drawn as a cached layer: while their poses, colours and
the lights are unchanged from the previous frame, each frame draws only the rest of the
scene and keeps, per pixel, whichever of the two is nearer, as the depth test of a single
pass would. With shadows and reflections off a geom's shading depends on no other geom,
so the result is the single pass's image (``tests/test_render_layer.py`` measures this).
A scene with a transparent geom outside the layer, or a layer that moved since the last
frame, is drawn in one pass as before.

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
LAYER_GROUP = 2
"""The menagerie's visual geom group: the FR3's meshes (the built-in arm's primitives are group 0)."""
_UNFREED: list[mujoco.MjrContext] = []
"""``MjrContext``s whose GL context could not be made current to free them: kept, never destroyed,
because their destructor would free their GL names in whatever context is current instead."""


class RGBDCamera:
    """Renders (rgb uint8 (H, W, 3), depth float32 metres (H, W)) from a named camera."""

    def __init__(self, model: mujoco.MjModel, camera: str | int, width: int, height: int, max_geom: int = 2000,
                 layer_group: int | None = LAYER_GROUP):
        """Args:
            layer_group: the geom group drawn as a cached layer while it stands still (see the module
                docstring); None draws every frame in one pass.
        """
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
        self._layer_ids = (np.flatnonzero(model.geom_group == layer_group) if layer_group is not None
                           else np.zeros(0, dtype=int))
        self._layered: tuple[mujoco.MjvOption, mujoco.MjvOption] | None = None
        """The options that draw the layer alone and the rest of the scene; None: one pass."""
        if self._layer_ids.size:
            layer, rest = mujoco.MjvOption(), mujoco.MjvOption()
            for g in range(len(self._option.geomgroup)):
                layer.geomgroup[g] = int(g == layer_group)
                rest.geomgroup[g] = int(self._option.geomgroup[g] and g != layer_group)
            self._layered = (layer, rest)
        self._layer_key: bytes | None = None
        """The layer's poses, colours and lights at the last render."""
        self._layer: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        """The layer alone, drawn for ``_layer_key``: the flat indices of the pixels it covers, their rgb
        and their window depth."""
        self.layer_hits = 0
        """Frames drawn from the cached layer (for tests and benchmarks)."""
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
            self._draw(data, extra)
            rgb = np.flipud(self._rgb).copy()
            z = np.flipud(self._zbuf).astype(np.float64)
        depth = self._near * self._far / (self._far - z * (self._far - self._near))
        depth[~np.isfinite(depth) | (depth >= 0.99 * self._far) | (depth <= 0)] = 0.0
        return rgb, depth.astype(np.float32)

    def _pass(self, data: mujoco.MjData, option: mujoco.MjvOption, extra: ExtraGeoms | None,
              opaque_only: bool = False) -> bool:
        """One GL pass into the read buffers (bottom row first). False, drawing nothing, when
        ``opaque_only`` and the scene holds a see-through geom (a depth-composited layer would not
        show through it as a single pass does)."""
        mujoco.mjv_updateScene(self._model, data, option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL,
                               self._scene)
        if extra is not None:
            extra(self._scene)
        if opaque_only and any(g.rgba[3] < 1.0 for g in self._scene.geoms[:self._scene.ngeom]):
            return False
        mujoco.mjr_render(self._rect, self._scene, self._context)
        mujoco.mjr_readPixels(self._rgb, self._zbuf, self._rect, self._context)
        return True

    def _key(self, data: mujoco.MjData) -> bytes:
        ids, cam = self._layer_ids, self._camera.fixedcamid
        return b"".join(np.ascontiguousarray(a).tobytes() for a in (
            data.geom_xpos[ids], data.geom_xmat[ids], self._model.geom_rgba[ids], data.light_xpos,
            data.light_xdir, data.cam_xpos[cam], data.cam_xmat[cam]))

    def _draw(self, data: mujoco.MjData, extra: ExtraGeoms | None) -> None:
        """The frame into the read buffers: one pass, or the rest of the scene over the cached layer
        (see the module docstring)."""
        if self._layered is None or not self._composite(data, extra, *self._layered):
            self._pass(data, self._option, extra)

    def _composite(self, data: mujoco.MjData, extra: ExtraGeoms | None, layer_option: mujoco.MjvOption,
                   rest_option: mujoco.MjvOption) -> bool:
        """Draw the rest of the scene over the cached layer into the read buffers; False when the
        layer moved since the last frame or a see-through geom rules the layer out."""
        key = self._key(data)
        still, self._layer_key = key == self._layer_key, key
        if not still:
            self._layer = None
            return False
        if self._layer is None:
            if not self._pass(data, layer_option, None, opaque_only=True):
                self._layered = None  # a see-through layer: one pass from now on
                return False
            z = self._zbuf.ravel()
            cover = np.flatnonzero(z < 1.0)  # the pixels the layer covers
            self._layer = (cover, self._rgb.reshape(-1, 3)[cover], z[cover])
            hit = False
        else:
            hit = True
        if not self._pass(data, rest_option, extra, opaque_only=True):
            return False
        self.layer_hits += hit
        cover, layer_rgb, layer_z = self._layer
        z, rgb = self._zbuf.reshape(-1), self._rgb.reshape(-1, 3)
        nearer = layer_z < z[cover]
        z[cover[nearer]] = layer_z[nearer]
        rgb[cover[nearer]] = layer_rgb[nearer]
        return True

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
