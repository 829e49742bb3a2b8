"""Parallel-jaw grasps of a known kit part (FMB-like U, bar, arch) from its perceived pose.

An antipodal sampler reads a part's cloud as one blob: the U's two arms and the dark gap
between them merge into one colour region, so a "face" sampled at the edge of what the camera
saw may be the inside of an arm, and a grasp across one arm puts the other pad on the second
arm. The kit's parts are known CAD (``priors.fmb_kit.PART_BOXES``, the model of the kit, not its
state) and the camera gives each part's top outline (``perception.fmb.perceive_part``: centre,
turn, top height). The grasps are built where a hand wraps the part (``PART_GRASP_FACE``: the U's
base, the bar's middle, the arch's beam): top-down, closing across the part's thin side, the
TCP at the face point's height, at ``OFFSETS_M`` along the part's long side; an offset whose open
jaw (``GraspConfig.max_opening_m``) would come down on the part's own CAD boxes at the perceived
pose (the U's arms, next to its base) is not offered.

These are candidates like any proposer's: the selector still applies the hand-contact,
collision, own-object and support filters, and the arm's reachability decides among survivors.
"""

from __future__ import annotations

import re

import numpy as np

from novaplan_core.config import GraspConfig
from novaplan_core.errors import GraspError
from novaplan_core.geometry.rotations import rot_z
from novaplan_core.grasping.grasp_set import GraspSet, frames_from_axes
from novaplan_core.grasping.gripper_model import collision_free
from novaplan_core.perception.fmb import PART_SHAPE_WORDS, PerceivedPart
from novaplan_core.priors.fmb_kit import PART_BOXES, PART_GRASP_FACE

OFFSETS_M = (0.0, -0.01, 0.01, -0.02, 0.02)
"""Grasp positions along the part's long side (its x) from the face point, metres; ranked in this
order (the middle first: the part balances in the jaw)."""
CONFIDENCE_DROP_PER_M = 10.0
"""S_conf falls linearly by this per metre off the middle (0.8 at 2 cm)."""
CAD_SAMPLE_M = 0.002
"""Spacing of the points filling the part's CAD boxes for the open-jaw check, metres."""


def part_shape_of(name: str) -> str | None:
    """The kit shape a track object's name refers to ("purple U-shaped part" -> "u"), or None."""
    low = name.lower()
    for shape, words in PART_SHAPE_WORDS.items():
        if re.search(rf"\b(?:{words})\b", low):
            return shape
    return None


def _top_above_centre(shape: str) -> float:
    """Height of the part's top above its bounding-box centre (the body frame origin), metres."""
    return max(c[2] + h[2] for c, h in PART_BOXES[shape])


def cad_points(shape: str, origin: np.ndarray, yaw_rad: float, step_m: float = CAD_SAMPLE_M) -> np.ndarray:
    """(N, 3) points filling the kit part's CAD boxes with its body frame at ``origin`` turned by ``yaw_rad``, metres."""
    R = rot_z(yaw_rad)
    out = []
    for centre, half in PART_BOXES[shape]:
        axes = [np.arange(centre[i] - half[i], centre[i] + half[i] + 1e-9, step_m) for i in range(3)]
        out.append(np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3))
    return np.vstack(out) @ R.T + origin


def propose_part_grasps(part: PerceivedPart, cfg: GraspConfig) -> GraspSet:
    """Top-down grasps across ``part`` where a hand wraps it, world frame.

    Args:
        part: the part as the camera sees it (centre of its top outline, turn, top height).
        cfg: ``max_opening_m`` bounds the width.

    Returns:
        The grasps whose open jaw clears the part's CAD at the perceived pose (the middle one always does).

    Raises:
        GraspError: an unknown shape, or a part thicker than the gripper opens.
    """
    if part.shape not in PART_GRASP_FACE:
        raise GraspError(f"no grasp face for part shape {part.shape!r}; known: {sorted(PART_GRASP_FACE)}")
    (fx, fy, fz), half = PART_GRASP_FACE[part.shape]
    width = 2.0 * half
    if width > cfg.max_opening_m:
        raise GraspError(f"the {part.shape} is {width} m thick there; the gripper opens to {cfg.max_opening_m} m")
    c, s = np.cos(part.yaw_rad), np.sin(part.yaw_rad)
    x_axis, y_axis = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
    # the body frame origin sits at the part's half height below its top
    origin_z = part.top_z - _top_above_centre(part.shape)
    offsets = np.asarray(OFFSETS_M)
    local = np.stack([fx + offsets, np.full_like(offsets, fy + half), np.full_like(offsets, fz)], axis=1)
    tcp = (part.centre[None, :2] + local[:, :1] * x_axis[None, :2] + local[:, 1:2] * y_axis[None, :2])
    tcp = np.column_stack([tcp, origin_z + local[:, 2]])
    n = len(offsets)
    Ts = frames_from_axes(np.tile(y_axis, (n, 1)), np.tile([0.0, 0.0, -1.0], (n, 1)), tcp)
    conf = np.clip(1.0 - CONFIDENCE_DROP_PER_M * np.abs(offsets), 0.05, 1.0)
    cad = cad_points(part.shape, np.array([part.centre[0], part.centre[1], origin_z]), part.yaw_rad)
    clear = collision_free(Ts, np.full(n, cfg.max_opening_m), cad, 0.0)
    return GraspSet(Ts[clear], np.full(int(clear.sum()), width), conf[clear])


__all__ = ["OFFSETS_M", "cad_points", "part_shape_of", "propose_part_grasps"]
