"""The simulated video model as an ``Imaginer`` (``planning.imagination``): rollouts rendered from the scene state."""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from typing import Any

import mujoco
import numpy as np

from novaplan_core.errors import ConfigError, RenderError
from novaplan_core.sim.video_model import SimVideoModel
from novaplan_core.types import Rollout

SIM_DEFAULT_WORKERS = 1
"""Simulated rollouts in flight at once by default. Measured on the shared 2-core machine (8
rollouts x 41 frames at 640x480, 5 interleaved repeats, load average 3.4-5.3, the renderer
patched to release its GL context after each frame so two threads can share it): median
11.6 s with 1 worker, 12.2 s with 2 (2 workers / 1 = 1.05; CPU 7.8 s vs 8.1 s). Rendering,
56% of a rollout, is serialised by the GL lock and there is no idle core to overlap the
rest on. (``sim.render`` now releases its GL context after each frame, so any thread can render.)"""
IMAGINED_MEMORY = 256
"""Last frames the simulated imaginer remembers the scene state of (for first-last-frame recovery)."""


def last_frame_qpos(scene: Any, qpos: np.ndarray, rollout: Rollout) -> np.ndarray:
    """(nq,) the scene state a simulated rollout's last frame shows: ``qpos`` (its first frame's) with
    every moved object and drawer where the video model's own record leaves it."""
    side = rollout.sidecar or {}
    q = np.array(qpos, dtype=float)
    for name, poses in (side.get("object_poses_world") or {}).items():
        if name in scene.free_qpos_adr and poses:
            adr = scene.free_qpos_adr[name]
            q[adr:adr + 7] = poses[-1]
    for name, openings in (side.get("drawer_opening_m") or {}).items():
        if name in scene.slide_qpos_adr and openings:
            q[scene.slide_qpos_adr[name]] = openings[-1]
    return q


class SimImaginer:
    """The embedded simulated video model (it renders from the scene state).

    Thread-safe: each concurrent ``imagine`` call gets a ``SimVideoModel`` of its own (its
    own ``MjData``), made like ``video`` on first need and reused afterwards, so the pool
    grows to the largest number of calls in flight. Rendering itself is serialised by the
    renderer's GL lock.

    Args:
        video: the simulated video model; more like it are made for concurrent calls.
        workers: what ``max_workers`` reports, i.e. how many rollouts the loop generates at
            once by default (>= 1; default ``SIM_DEFAULT_WORKERS``).
    """

    def __init__(self, video: SimVideoModel, workers: int = SIM_DEFAULT_WORKERS):
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ConfigError(f"SimImaginer workers={workers!r} must be an int >= 1")
        self.video = video
        self.name = video.name
        self.workers = workers
        self._lock = threading.Lock()
        self._free: list[SimVideoModel] = [video]
        self._made = 1
        self._imagined: OrderedDict[bytes, np.ndarray] = OrderedDict()

    @staticmethod
    def _key(frame: np.ndarray) -> bytes:
        return hashlib.sha1(np.ascontiguousarray(frame).tobytes()).digest()

    def _remember(self, state: mujoco.MjData, rollout: Rollout) -> None:
        """The scene state the rollout's last frame shows (for first-last-frame conditioning on it)."""
        q = last_frame_qpos(self.video.world.scene, state.qpos, rollout)
        with self._lock:
            self._imagined[self._key(rollout.frames[-1])] = q
            while len(self._imagined) > IMAGINED_MEMORY:
                self._imagined.popitem(last=False)

    def target_state_for(self, goal_frame: np.ndarray) -> np.ndarray:
        """The scene state behind a goal frame this model imagined (a simulated model conditions on its own frames).

        Raises:
            ConfigError: the frame is not one of the last frames this imaginer rendered recently.
        """
        with self._lock:
            q = self._imagined.get(self._key(goal_frame))
        if q is None:
            raise ConfigError("the simulated video model can condition only on a last frame it imagined itself "
                              f"(it remembers the last {IMAGINED_MEMORY}); this goal frame is not one of them")
        return q.copy()

    @property
    def models_made(self) -> int:
        """How many ``SimVideoModel`` instances the pool holds (1 + the extra ones made)."""
        with self._lock:
            return self._made

    def max_workers(self) -> int:
        """Simulated rollouts to generate at once (the ``workers`` given)."""
        return self.workers

    def _checkout(self) -> SimVideoModel:
        with self._lock:
            if self._free:
                return self._free.pop()
            self._made += 1
        v = self.video
        return SimVideoModel(v.world, flaw_rates=v.flaws, resolution=v.resolution)

    def _checkin(self, video: SimVideoModel) -> None:
        with self._lock:
            self._free.append(video)

    def imagine(self, obs, state, proposal, seed, *, num_frames, fps, rollout_id, progress=None) -> Rollout:
        target = self.target_state_for(proposal.goal_frame) if proposal.goal_frame is not None else None
        video = self._checkout()
        try:
            r = video.generate(state, proposal, seed, num_frames=num_frames, rollout_id=rollout_id, fps=fps,
                               target_state=target)
            self._remember(state, r)
            return r
        except Exception as exc:
            if type(exc).__module__.startswith("OpenGL"):  # PyOpenGL's EGL/GL errors
                raise RenderError(
                    f"simulated rollout {rollout_id} could not render on thread "
                    f"{threading.current_thread().name!r} ({type(exc).__name__}): a GL context is current on "
                    "another thread (sim.render releases its own after each frame; something else left one "
                    "current); set max_concurrent_rollouts to None or 1 for the simulated video model"
                ) from exc
            raise
        finally:
            self._checkin(video)


__all__ = ["IMAGINED_MEMORY", "SIM_DEFAULT_WORKERS", "SimImaginer"]
