"""Where rollouts come from: a video model behind the ``Imaginer`` protocol.

The loop asks an ``Imaginer`` for one rollout of a proposal from the live
observation; both kinds return the same ``Rollout`` (RGB frames + relative depth),
so everything downstream (calibration, tracking, scoring, grounding) is shared.
``ServiceImaginer`` is a video service plus a depth service; the simulated video model's
imaginer is ``sim.imaginer.SimImaginer``.
``planning.rollout_pool`` calls ``imagine`` from several threads at once, up to
what the imaginer's optional ``max_workers()`` reports.
"""

from __future__ import annotations

from typing import Any, Protocol

from novaplan_core.backends.protocols import ProgressCallback, VideoModel, VideoRequest
from novaplan_core.errors import BackendPayloadError
from novaplan_core.types import Observation, Proposal, Rollout

VIDEO_SHARE = 0.9
"""Part of a service rollout's progress fraction given to the video; the depth estimate is the rest."""


def video_prompt(proposal: Proposal) -> str:
    """The text a video model gets for a proposal (one right hand, fixed camera, clean exit)."""
    action = proposal.action.rstrip(". ")
    return (
        f"One right human hand performs this: {action}. The camera does not move. The hand keeps the "
        f"{proposal.track_object} in view as much as it can, lets go when done and leaves the frame; "
        f"nothing else in the scene moves and no new objects appear."
    )


class Imaginer(Protocol):
    """Produces one rollout of a proposal from the live observation.

    ``state`` is the cell's opaque state snapshot (``Cell.copy_data``): a simulated video model
    renders from it, a video service ignores it.

    Imaginers may also have ``max_workers() -> int | None``: how many ``imagine`` calls
    they serve at once (None: no opinion); ``planning.rollout_pool`` reads it.
    """

    name: str

    def imagine(
        self, obs: Observation, state: Any, proposal: Proposal, seed: int, *,
        num_frames: int, fps: int, rollout_id: int, progress: ProgressCallback | None = None,
    ) -> Rollout: ...


class ServiceImaginer:
    """A real video model (NovaPlan service, OpenAI Videos API) with a depth service for its frames.

    Thread-safe when its video and depth clients are (the NovaPlan and OpenAI clients
    open one HTTP connection per call).

    Args:
        video: any ``VideoModel``; if it has ``worker_count() -> int | None`` (the NovaPlan
            video client reads it from /health), that is what ``max_workers`` reports.
        depth: a service with ``estimate_depth(frames, depth_prior_m, intrinsics)`` (NovaPlan's
            object-flow service); its output is recalibrated against the sensor like any other.
    """

    def __init__(self, video: VideoModel, depth: Any):
        self.video = video
        self.depth = depth
        self.name = video.name

    def max_workers(self) -> int | None:
        """The video backend's reported worker count, or None if it reports none."""
        ask = getattr(self.video, "worker_count", None)
        return ask() if callable(ask) else None

    def imagine(self, obs, state, proposal, seed, *, num_frames, fps, rollout_id, progress=None) -> Rollout:
        K = obs.intrinsics
        request = VideoRequest(
            first_frame=proposal.first_frame if proposal.first_frame is not None else obs.rgb,
            prompt=proposal.video_prompt or video_prompt(proposal), num_videos=1, seed=seed,
            num_frames=num_frames, fps=fps, width=K.width, height=K.height, last_frame=proposal.goal_frame,
        )
        def video_progress(stage: str, fraction: float) -> None:
            if progress is not None:
                progress(stage, VIDEO_SHARE * fraction)

        videos = self.video.generate(request, video_progress)
        if not videos:
            raise BackendPayloadError(f"video backend {self.name!r} returned no video for seed {seed}")
        v = videos[0]
        frames = v.frames
        if frames.shape[1:3] != (K.height, K.width):
            raise BackendPayloadError(
                f"video backend {self.name!r} returned {frames.shape[2]}x{frames.shape[1]} frames; "
                f"expected the camera's {K.width}x{K.height}"
            )
        if v.depth is None and progress is not None:
            progress("depth", VIDEO_SHARE)
        depth = v.depth if v.depth is not None else self.depth.estimate_depth(frames, obs.depth, K)
        return Rollout(
            rollout_id=rollout_id, proposal=proposal, seed=seed, frames=frames, depth=depth, fps=v.fps,
            backend=self.name, sidecar=None,
        )
