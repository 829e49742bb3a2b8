"""Where rollouts come from: the simulated video model, or a video service plus a depth service.

The loop asks an ``Imaginer`` for one rollout of a proposal from the live
observation; both kinds return the same ``Rollout`` (RGB frames + relative depth),
so everything downstream (calibration, tracking, scoring, grounding) is shared.
"""

from __future__ import annotations

from typing import Any, Protocol

import mujoco

from novaplan_core.backends.protocols import VideoModel, VideoRequest
from novaplan_core.errors import BackendPayloadError
from novaplan_core.sim.video_model import SimVideoModel
from novaplan_core.types import Observation, Proposal, Rollout


def video_prompt(proposal: Proposal) -> str:
    """The text a video model gets for a proposal (one right hand, fixed camera, clean exit)."""
    action = proposal.action.rstrip(". ")
    return (
        f"One right human hand performs this: {action}. The camera does not move. The hand keeps the "
        f"{proposal.track_object} in view as much as it can, lets go when done and leaves the frame; "
        f"nothing else in the scene moves and no new objects appear."
    )


class Imaginer(Protocol):
    """Produces one rollout of a proposal from the live observation."""

    name: str

    def imagine(
        self, obs: Observation, state: mujoco.MjData, proposal: Proposal, seed: int, *,
        num_frames: int, fps: int, rollout_id: int,
    ) -> Rollout: ...


class SimImaginer:
    """The embedded simulated video model (it renders from the scene state)."""

    def __init__(self, video: SimVideoModel):
        self.video = video
        self.name = video.name

    def imagine(self, obs, state, proposal, seed, *, num_frames, fps, rollout_id) -> Rollout:
        return self.video.generate(state, proposal, seed, num_frames=num_frames, rollout_id=rollout_id, fps=fps)


class ServiceImaginer:
    """A real video model (NovaPlan service, OpenAI Videos API) with a depth service for its frames.

    Args:
        video: any ``VideoModel``.
        depth: a service with ``estimate_depth(frames, depth_prior_m, intrinsics)`` (NovaPlan's
            object-flow service); its output is recalibrated against the sensor like any other.
    """

    def __init__(self, video: VideoModel, depth: Any):
        self.video = video
        self.depth = depth
        self.name = video.name

    def imagine(self, obs, state, proposal, seed, *, num_frames, fps, rollout_id) -> Rollout:
        K = obs.intrinsics
        request = VideoRequest(
            first_frame=obs.rgb, prompt=video_prompt(proposal), num_videos=1, seed=seed, num_frames=num_frames,
            fps=fps, width=K.width, height=K.height,
        )
        videos = self.video.generate(request)
        if not videos:
            raise BackendPayloadError(f"video backend {self.name!r} returned no video for seed {seed}")
        v = videos[0]
        frames = v.frames
        if frames.shape[1:3] != (K.height, K.width):
            raise BackendPayloadError(
                f"video backend {self.name!r} returned {frames.shape[2]}x{frames.shape[1]} frames; "
                f"expected the camera's {K.width}x{K.height}"
            )
        depth = v.depth if v.depth is not None else self.depth.estimate_depth(frames, obs.depth, K)
        return Rollout(
            rollout_id=rollout_id, proposal=proposal, seed=seed, frames=frames, depth=depth, fps=v.fps,
            backend=self.name, sidecar=None,
        )
