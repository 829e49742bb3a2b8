"""Where ``novaplan sim serve`` listens by default: the ports the real services' clients default to."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ServePorts:
    """Where each service listens (127.0.0.1); 0 picks a free port (tests)."""

    video: int = 7000
    """NovaPlan's video service (``NOVAPLAN_VIDEO_SERVER_URL``)."""
    flow: int = 7001
    """Its object-flow / depth service (``NOVAPLAN_OBJECT_FLOW_SERVER_URL``)."""
    hand: int = 8080
    """Its hand-flow service, ``/predict`` (``NOVAPLAN_HAND_FLOW_SERVER_URL``)."""
    graspgen: int = 5556
    """GraspGen's ZMQ server (``NOVAPLAN_GRASPGEN_ENDPOINT``)."""
