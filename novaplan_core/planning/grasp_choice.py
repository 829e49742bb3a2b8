"""Choosing the grasp for a step: propose, filter by the hand and the scene, keep what the arm reaches."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import ConfigError, GraspError, IKError
from novaplan_core.grasping.grasp_set import GraspSet
from novaplan_core.grasping.proposer import AntipodalGraspProposer
from novaplan_core.grasping.selection import GraspSelection, select_grasp
from novaplan_core.grasping.top_grasp import Grasp, top_down_grasp
from novaplan_core.perception.pointcloud import depth_to_points, transform_points
from novaplan_core.perception.scene_state import PerceivedObject
from novaplan_core.perception.segmentation import colour_mask, colour_of
from novaplan_core.robot.ik import solve_ik
from novaplan_core.robot.kinematics import Fr3Kinematics
from novaplan_core.types import Observation

SCENE_RADIUS_M = 0.25
"""Scene points farther than this from the object cannot touch the gripper; they are skipped, metres."""
REACH_TRIES = 12
"""Ranked candidates tried for reachability before giving up."""

_HALF_TURN = np.diag([-1.0, -1.0, 1.0, 1.0])


@dataclass(frozen=True)
class GraspChoice:
    """The grasp a step uses and the selection record behind it (for the console)."""

    grasp: Grasp
    candidates: GraspSet | None
    selection: GraspSelection | None
    method: str
    """"hand_guided", "proposer", "top_down_fallback" or "operator"."""
    index: int | None = None
    """Index of the chosen candidate in ``candidates`` (None for the top-down fallback)."""


def scene_points_without(obs: Observation, obj: PerceivedObject, stride: int = 2) -> np.ndarray:
    """(M, 3) world points of the observation near the object, minus the object's own pixels."""
    mask = ~colour_mask(obs.rgb, colour_of(obj.name))
    pts, _ = depth_to_points(obs.depth, obs.intrinsics, mask=mask, stride=stride)
    pts = transform_points(obs.T_world_cam, pts)
    return pts[np.linalg.norm(pts - obj.centroid, axis=1) < SCENE_RADIUS_M]


def _wrist_friendly(T: np.ndarray, x_ref: np.ndarray | None) -> np.ndarray:
    """A parallel jaw is symmetric under a half turn about its approach: keep the wrist near x_ref."""
    if x_ref is not None and float(T[:3, 0] @ x_ref) < 0.0:
        return T @ _HALF_TURN
    return T


def choose_grasp(
    obs: Observation, obj: PerceivedObject, cfg: NovaPlanConfig, kin: Fr3Kinematics, *,
    x_ref: np.ndarray | None = None, contact_points: np.ndarray | None = None, seed: int = 0,
    proposer: Any = None,
) -> GraspChoice:
    """Best reachable grasp: N candidates -> hand contact, collision and support filters -> IK check.

    Args:
        obs: the live observation (its cloud minus the object is the collision scene).
        obj: the perceived object to grasp.
        cfg: grasp and motion settings.
        kin: arm kinematics for the reachability check.
        x_ref: preferred closing axis (keeps the wrist mid-range).
        contact_points: (K, 3) human fingertip contacts, world frame (hand flow), or None.
        seed: sampling seed (the built-in proposer).
        proposer: any grasp proposer with ``propose(points, num_candidates=...)`` (e.g. the
            GraspGen client); default the built-in antipodal sampler.
    """
    if proposer is None:
        cands = AntipodalGraspProposer.from_config(cfg.grasp).propose(
            obj.points, num_candidates=cfg.grasp.num_candidates, rng=seed)
    else:
        cands = proposer.propose(obj.points, num_candidates=cfg.grasp.num_candidates)
    scene = scene_points_without(obs, obj)
    sel = select_grasp(cands, obj.points, scene, cfg.grasp, contact_points=contact_points)
    order = np.argsort(-sel.scores)
    lift = np.eye(4)
    lift[2, 3] = -cfg.motion.pregrasp_height_m
    for idx in order[:REACH_TRIES]:
        if sel.scores[idx] <= 0:
            break
        g = cands.grasp(int(idx))
        T = _wrist_friendly(g.T_world_tcp, x_ref)
        try:
            q = solve_ik(kin, T @ lift, obs.q, cfg.motion)  # pre-grasp, back along the approach
            solve_ik(kin, T, q, cfg.motion)
        except IKError:
            continue
        return GraspChoice(
            grasp=Grasp(T_world_tcp=T, width_m=g.width_m, confidence=float(sel.scores[idx])),
            candidates=cands, selection=sel, method="hand_guided" if contact_points is not None else "proposer",
            index=int(idx),
        )
    if contact_points is None:
        # Nothing the proposer offered is reachable: a plain top-down grasp on the cloud
        # (still subject to the motion's safety check like any other).
        g = top_down_grasp(obj.points, max_width_m=cfg.grasp.max_opening_m, x_ref=x_ref)
        return GraspChoice(grasp=g, candidates=cands, selection=sel, method="top_down_fallback")
    raise GraspError(
        f"none of the top {REACH_TRIES} of {len(cands)} grasp candidates is reachable "
        f"(filters: {sel.counts})"
    )


def operator_grasp(choice: GraspChoice, index: int, x_ref: np.ndarray | None = None) -> GraspChoice:
    """``choice`` with candidate ``index`` as the grasp (the operator picked it; the motion's checks still apply).

    Raises:
        ConfigError: no candidates, the index is out of range, or a filter removed that candidate.
    """
    cands, sel = choice.candidates, choice.selection
    if cands is None or sel is None:
        raise ConfigError("this grasp has no candidate set to pick from")
    if isinstance(index, bool) or not isinstance(index, int | np.integer) or not 0 <= int(index) < len(cands):
        raise ConfigError(f"grasp_index={index!r} is not a candidate; allowed: 0..{len(cands) - 1}")
    removed = sel.removed_by[int(index)]
    if removed is not None:
        raise ConfigError(f"grasp {index} was removed by the {removed} filter; pick one that passed the filters")
    g = cands.grasp(int(index))
    T = _wrist_friendly(g.T_world_tcp, x_ref)
    return GraspChoice(grasp=Grasp(T_world_tcp=T, width_m=g.width_m, confidence=float(sel.scores[int(index)])),
                       candidates=cands, selection=sel, method="operator", index=int(index))
