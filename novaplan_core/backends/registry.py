"""Per-role backend selection by name: "sim" (the embedded simulated world) or a real service."""

from __future__ import annotations

from typing import Any

from novaplan_core.config import GraspConfig
from novaplan_core.errors import ConfigError

ROLE_CHOICES: dict[str, dict[str, str]] = {
    "video": {
        "sim": "the embedded simulated video model (offline)",
        "novaplan": "NovaPlan's video service at $NOVAPLAN_VIDEO_SERVER_URL (default http://127.0.0.1:7000)",
        "openai": "an OpenAI Videos API server (vLLM-Omni, Wan 2.2) at $NOVAPLAN_VIDEOS_BASE_URL",
    },
    "depth": {
        "sim": "the simulated video model's own relative depth (only with --video sim)",
        "novaplan": "NovaPlan's object-flow service at $NOVAPLAN_OBJECT_FLOW_SERVER_URL (default :7001)",
    },
    "grasp": {
        "sim": "antipodal sampling on the object's point cloud (offline)",
        "graspgen": "GraspGen's ZMQ server at $NOVAPLAN_GRASPGEN_ENDPOINT (default tcp://127.0.0.1:5556)",
    },
}
"""Role -> backend name -> what it is, for ``--help`` and error messages."""


def _check(role: str, name: str) -> None:
    choices = ROLE_CHOICES.get(role)
    if choices is None:
        raise ConfigError(f"unknown role {role!r}; roles: {sorted(ROLE_CHOICES)}")
    if name not in choices:
        raise ConfigError(f"unknown {role} backend {name!r}; choose one of {sorted(choices)}")


def make_grasp_proposer(name: str, cfg: GraspConfig) -> Any:
    """A grasp proposer with ``propose(object_points, num_candidates=...) -> GraspSet``."""
    _check("grasp", name)
    if name == "graspgen":
        from novaplan_core.backends.graspgen_zmq import GraspGenZMQClient

        return GraspGenZMQClient(tcp_offset_m=cfg.tcp_offset_m, num_grasps=cfg.num_candidates)
    from novaplan_core.grasping.proposer import AntipodalGraspProposer

    return AntipodalGraspProposer.from_config(cfg)


def make_imaginer(video: str, depth: str, world: Any) -> Any:
    """Where the loop's rollouts come from: the simulated world, or a video service + depth service."""
    _check("video", video)
    _check("depth", depth)
    from novaplan_core.planning.imagination import ServiceImaginer, SimImaginer
    from novaplan_core.sim.video_model import SimVideoModel

    if video == "sim":
        if depth != "sim":
            raise ConfigError(f"--depth {depth} goes with a real video backend; the simulated video has its own depth")
        return SimImaginer(SimVideoModel(world))
    if depth == "sim":
        raise ConfigError(f"--video {video} needs a depth service for its frames: add --depth novaplan")
    from novaplan_core.backends.novaplan_services import NovaPlanObjectFlowClient

    if video == "novaplan":
        from novaplan_core.backends.novaplan_services import NovaPlanVideoClient

        model: Any = NovaPlanVideoClient()
    else:
        from novaplan_core.backends.openai_videos import OpenAIVideosClient

        model = OpenAIVideosClient()
    return ServiceImaginer(model, NovaPlanObjectFlowClient())


def help_text(role: str) -> str:
    """One line per backend of a role, for argparse help."""
    return "; ".join(f"{k}: {v}" for k, v in ROLE_CHOICES[role].items())
