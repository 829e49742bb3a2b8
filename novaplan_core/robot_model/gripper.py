"""The parallel-jaw gripper's specification (a Robotiq 2F-85 on the FR3 flange)."""

from __future__ import annotations

GRIPPER_STROKE = 0.085
"""Robotiq 2F-85 stroke: distance between the pads when fully open, metres."""
GRIPPER_TCP_OFFSET = 0.13
"""Flange (attachment_site) to TCP (midpoint between the pad centres) along +Z, metres."""
