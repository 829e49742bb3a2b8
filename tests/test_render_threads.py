"""``sim.render.RGBDCamera`` across threads: a camera freed or drawn on another thread leaves the others intact.

An EGL context left current stays bound to the thread that drew with it last, even after that thread
exits. A camera whose context was bound elsewhere could not be freed in its own context when the
cyclic GC collected it on the episode thread, and the ``MjrContext``'s destructor then freed the
live camera's offscreen framebuffer instead: every later render returned the last image drawn (a
console test run after two others imagined 41 identical frames per rollout and aborted).
"""

from __future__ import annotations

import gc
import threading
from collections.abc import Callable

import mujoco
import numpy as np
import pytest

from novaplan_core.errors import RenderError
from novaplan_core.sim.render import RGBDCamera
from novaplan_core.sim.world import SimWorld

WIDTH, HEIGHT = 160, 120
"""Small frames: the tests compare images, they do not need the camera's 640x480."""
LIFT_M = 0.05
"""The blue block is raised this much in the second state, metres."""


@pytest.fixture(scope="module")
def world() -> SimWorld:
    return SimWorld(0)


def _states(world: SimWorld) -> tuple[mujoco.MjData, mujoco.MjData]:
    """The world at rest, and the same with the blue block lifted by LIFT_M (kinematics current)."""
    rest, lifted = world.copy_data(), world.copy_data()
    lifted.qpos[world.scene.block_qpos_adr["block_blue"] + 2] += LIFT_M
    mujoco.mj_forward(world.model, lifted)
    return rest, lifted


class _Parked:
    """A thread that runs ``fn`` and then stays alive until ``release`` (as a thread pool's worker would)."""

    def __init__(self, fn: Callable[[], object]):
        self.result: list[object] = []
        self._done, self._release = threading.Event(), threading.Event()
        self._thread = threading.Thread(target=self._run, args=(fn,), name="parked", daemon=True)
        self._thread.start()
        if not self._done.wait(60.0):
            raise RuntimeError("the parked thread did not finish its work in 60 s")

    def _run(self, fn: Callable[[], object]) -> None:
        try:
            self.result.append(fn())
        except Exception as exc:  # handed to the test
            self.result.append(exc)
        self._done.set()
        self._release.wait(60.0)

    def release(self) -> None:
        self._release.set()
        self._thread.join(60.0)


def _new_camera(world: SimWorld) -> RGBDCamera:
    return RGBDCamera(world.model, world.scene.camera_id, WIDTH, HEIGHT)


def test_a_camera_freed_here_after_drawing_on_another_thread_leaves_this_threads_camera_intact(world) -> None:
    rest, lifted = _states(world)
    live = _new_camera(world)
    rgb_rest, depth_rest = live.render(rest)

    def draw_elsewhere() -> RGBDCamera:
        cam = _new_camera(world)
        cam.render(rest)
        return cam

    parked = _Parked(draw_elsewhere)
    try:
        other = parked.result[0]
        assert isinstance(other, RGBDCamera)
        rgb_lifted, depth_lifted = live.render(lifted)  # the last image drawn before the other camera goes
        assert np.abs(rgb_lifted.astype(int) - rgb_rest).mean() > 0.2  # the lifted block shows
        parked.result.clear()
        del other
        gc.collect()  # the other camera is freed on this thread
        again_rgb, again_depth = live.render(rest)
    finally:
        parked.release()
    # the live camera draws what it is given (not the last image it drew): pixel for pixel its first render
    assert np.array_equal(again_rgb, rgb_rest)
    assert np.array_equal(again_depth, depth_rest)
    assert not np.array_equal(again_rgb, rgb_lifted)
    assert np.count_nonzero(again_depth) == np.count_nonzero(depth_rest) > 0.5 * WIDTH * HEIGHT
    live.close()


def test_a_camera_draws_on_this_thread_after_another_thread_drew_with_it(world) -> None:
    rest, lifted = _states(world)
    cam = _new_camera(world)
    parked = _Parked(lambda: cam.render(lifted))
    try:
        there = parked.result[0]
        assert isinstance(there, tuple), f"rendering on the parked thread failed: {there!r}"
        here_rgb, here_depth = cam.render(lifted)  # while that thread is still alive
    finally:
        parked.release()
    assert np.array_equal(here_rgb, there[0])
    assert np.array_equal(here_depth, there[1])
    rgb_rest, _ = cam.render(rest)
    assert np.abs(rgb_rest.astype(int) - here_rgb).mean() > 0.2
    cam.close()


def test_a_camera_whose_context_is_held_by_another_thread_refuses_to_free_and_harms_no_other(world) -> None:
    rest, lifted = _states(world)
    live = _new_camera(world)
    rgb_rest, _ = live.render(rest)
    held = _new_camera(world)
    held_gl = held._gl

    def hold() -> bool:
        held_gl.make_current()  # left current there, as the renderer used to leave every context
        return True

    parked = _Parked(hold)
    try:
        assert parked.result == [True]
        live.render(lifted)
        with pytest.raises(RenderError, match="current on another thread"):
            held.close()
        del held
        gc.collect()
        again, _ = live.render(rest)
    finally:
        parked.release()
    assert np.array_equal(again, rgb_rest)
    live.close()


def test_a_closed_camera_says_so(world) -> None:
    cam = _new_camera(world)
    cam.close()
    with pytest.raises(RenderError, match="closed"):
        cam.render(world.copy_data())
