"""The simulated world behind the services: one MuJoCo world, its video model, depth and hands.

``sim serve`` runs one ``SimServices``: the world the simulated FR3 controller moves
(the "real" scene of a services episode), the simulated video model that imagines
from that world's state, the simulated monocular depth and HaMeR-like hand
estimators, and the memory of what was rendered (``memory.RolloutMemory``). All
rendering happens on one worker thread, which owns the GL context; the HTTP handlers
only queue jobs and read results.

The simulated models know the scene because they are part of the simulator, as a
real video model "knows" the world it saw in the first frame. What crosses the
wire is the real contracts' data: MP4 videos, PNG flow images, depth arrays and
hand meshes; no ground truth leaves these services.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from novaplan_core.config import DepthCalibrationConfig, NovaPlanConfig
from novaplan_core.errors import ConfigError
from novaplan_core.perception.depth_calibration import calibrate_depth
from novaplan_core.perception.object_flow import object_flow
from novaplan_core.perception.segmentation import masks_video
from novaplan_core.planning.images import flow_image as draw_flow_image
from novaplan_core.sim.action_text import find_objects
from novaplan_core.sim.hand_estimator import SimHandEstimator
from novaplan_core.sim.imaginer import last_frame_qpos
from novaplan_core.sim.serve.memory import Remembered, RolloutMemory
from novaplan_core.sim.video_model import FlawRates, SimVideoModel
from novaplan_core.sim.world import SimWorld
from novaplan_core.types import Proposal, Rollout

JOB_QUEUE_MAX = 64
"""Jobs waiting for the render thread at most; a full queue answers 503."""


@dataclass(frozen=True)
class VideoJob:
    """One video to imagine: the contract's request fields the simulated model uses."""

    prompt: str
    seed: int
    num_frames: int
    fps: int
    width: int
    height: int
    first_frame: np.ndarray
    """(H, W, 3) uint8 RGB: read for a red contact star (a push recovery)."""
    last_frame: np.ndarray | None = None
    """(H, W, 3) uint8 RGB goal frame (first-last-frame mode), or None."""
    mask_prompt: str | None = None


def object_text(obj: str, kinds: dict[str, str], colors: dict[str, str]) -> str:
    """The words an operator uses for a scene object ("blue block", "white cup")."""
    colour, kind = colors.get(obj, ""), kinds.get(obj, "object")
    return f"{colour} {kind}".strip()


class SimServices:
    """The simulated world and models the servers share.

    Args:
        world: the world the controller moves and the models imagine from.
        flaws: the simulated video model's failure mix.
    """

    def __init__(self, world: SimWorld, flaws: FlawRates | None = None):
        self.world = world
        self.video = SimVideoModel(world, flaw_rates=flaws) if flaws is not None else SimVideoModel(world)
        self._rollout_ids = 0
        self.hands = SimHandEstimator()
        self.memory = RolloutMemory()
        self._jobs: queue.Queue[tuple[Callable[[], Any], Callable[[Any, BaseException | None], None]] | None] = (
            queue.Queue(maxsize=JOB_QUEUE_MAX))
        self._thread = threading.Thread(target=self._work, name="sim-render", daemon=True)
        self._thread.start()

    def observe(self) -> Any:
        """A camera observation of the world, rendered on the render thread (its GL context lives there)."""
        return self.run_sync(self.world.observe)

    def use_world(self, world: SimWorld) -> None:
        """Imagine from ``world`` from now on (the controller built it for a new episode)."""
        flaws = self.video.flaws
        self.world = world
        self.video = SimVideoModel(world, flaw_rates=flaws)

    # -- the render thread -------------------------------------------------------------------
    def submit(self, work: Callable[[], Any], done: Callable[[Any, BaseException | None], None]) -> None:
        """Run ``work`` on the render thread, then ``done(result, error)``.

        Raises:
            queue.Full: more than ``JOB_QUEUE_MAX`` jobs are waiting.
        """
        self._jobs.put_nowait((work, done))

    def run_sync(self, work: Callable[[], Any], timeout_s: float = 600.0) -> Any:
        """Run ``work`` on the render thread and wait for its result (re-raising its error)."""
        box: dict[str, Any] = {}
        ready = threading.Event()

        def done(result: Any, error: BaseException | None) -> None:
            box["result"], box["error"] = result, error
            ready.set()

        self._jobs.put((work, done), timeout=timeout_s)
        if not ready.wait(timeout_s):
            raise TimeoutError(f"the simulator's render thread did not finish a job within {timeout_s} s")
        if box["error"] is not None:
            raise box["error"]
        return box["result"]

    def _work(self) -> None:
        while True:
            item = self._jobs.get()
            if item is None:
                return
            work, done = item
            try:
                result = work()
            except BaseException as exc:  # noqa: BLE001 - handed to the job's owner, never lost
                done(None, exc)
            else:
                done(result, None)

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop the render thread after the jobs already queued."""
        self._jobs.put(None)
        self._thread.join(timeout=timeout_s)

    # -- what the services compute -----------------------------------------------------------
    def imagine(self, job: VideoJob) -> Rollout:
        """One rollout of ``job`` from the world's current state (render thread only)."""
        scene = self.world.scene
        target = None
        if job.last_frame is not None:
            found = self.memory.find_last_frame(job.last_frame)
            if found is None:
                raise ConfigError("last_frame_base64 is not the last frame of a video this simulator rendered; "
                                  "the simulated video model conditions only on frames it imagined itself")
            target = found.last_qpos
        tracked = None
        if job.mask_prompt and job.mask_prompt.strip().lower() != "object":
            tracked = find_objects(job.mask_prompt, scene.object_kinds, scene.object_colors)[:1]
        if not tracked:
            tracked = find_objects(job.prompt, scene.object_kinds, scene.object_colors)[:1]
        if not tracked and target is None:
            raise ConfigError(f"the prompt names no object of the simulated scene; objects: "
                              f"{sorted(object_text(o, scene.object_kinds, scene.object_colors) for o in scene.object_kinds)}")
        track_text = object_text(tracked[0], scene.object_kinds, scene.object_colors) if tracked else "object"
        proposal = Proposal(action=job.prompt, track_object=track_text, first_frame=job.first_frame)
        state = self.world.copy_data()
        self._rollout_ids += 1
        rollout = self.video.generate(state, proposal, job.seed, num_frames=job.num_frames,
                                      rollout_id=self._rollout_ids, fps=job.fps, target_state=target)
        self.memory.add(rollout, last_frame_qpos(self.world.scene, state.qpos, rollout))
        return rollout

    def find(self, frames: np.ndarray, what: str) -> Remembered:
        """The rendered rollout behind ``frames``.

        Raises:
            ConfigError: no rollout this simulator rendered looks like ``frames``.
        """
        found = self.memory.find_video(frames)
        if found is None:
            raise ConfigError(f"{what}: this video is not one the simulated video model rendered; the simulated "
                              "estimators can only read the simulator's own videos")
        return found

    def metric_depth(self, frames: np.ndarray, prior_m: np.ndarray, cfg: DepthCalibrationConfig) -> np.ndarray:
        """(T, H, W) float32 metres: the rollout's relative depth, one affine fit on frame 0 against the prior.

        As the reference service does (contract section 2): the fit is made on frame 0 only and the
        same (s, t) applied to every frame; holes stay NaN.
        """
        found = self.find(frames, "depth_estimation")
        rel = np.asarray(found.rollout.depth, dtype=np.float32)
        if rel.shape[1:] != prior_m.shape:
            raise ConfigError(f"depth_prior is {prior_m.shape}; the video's frames are {rel.shape[1:]}")
        return calibrate_depth(rel[0], prior_m, cfg).apply(rel).astype(np.float32)

    def flow_image(self, rollout: Rollout, cfg: NovaPlanConfig) -> np.ndarray:
        """(H, W, 3) uint8 RGB: the tracked object's 2D tracks over the first frame (the inline flow).

        The reference service draws SAM3 + CoTracker3 tracks; here the core's own colour masks and
        Lucas-Kanade tracks on depth calibrated against the world's sensor.
        """
        sensor = self.world.observe()  # the render thread's own call
        depth = calibrate_depth(rollout.depth[0], sensor.depth, cfg.depth).apply(rollout.depth)
        masks = masks_video(rollout.frames, rollout.proposal.track_object)
        flow = object_flow(rollout.frames, depth, masks, sensor.intrinsics, cfg.object_flow)
        return draw_flow_image(rollout.frames[0], flow.tracks)

    def hands_of(self, frames_rgb: np.ndarray, K: Any) -> Any:
        """The HaMeR-like hand estimate of a rendered video (a ``HandEstimate``)."""
        found = self.find(frames_rgb, "predict")
        return self.hands.estimate(found.rollout, self.world.scene.T_world_cam, seed=found.rollout.seed,
                                   intrinsics=K)
