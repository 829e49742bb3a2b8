"""Choosing the grasp for a step: propose, filter by the hand and the scene, keep what the arm reaches."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import ConfigError, GraspError, IKError
from novaplan_core.grasping.grasp_set import GraspSet
from novaplan_core.grasping.handle_grasp import propose_handle_grasps
from novaplan_core.grasping.part_grasp import part_shape_of, propose_part_grasps
from novaplan_core.grasping.proposer import AntipodalGraspProposer
from novaplan_core.grasping.selection import GraspSelection, select_grasp
from novaplan_core.grasping.top_grasp import Grasp, top_down_grasp
from novaplan_core.perception.can import is_can
from novaplan_core.perception.fmb import FLAT_SPREAD_M, perceive_part
from novaplan_core.perception.observation_pass import observed_colour_mask
from novaplan_core.perception.pointcloud import depth_to_points, transform_points
from novaplan_core.perception.scene_state import PerceivedObject
from novaplan_core.perception.segmentation import colour_of
from novaplan_core.planning.grounding import GRIPPER_OPEN
from novaplan_core.robot.kinematics import Fr3Kinematics
from novaplan_core.robot.trajectory import check_ik_path
from novaplan_core.types import Observation

SCENE_RADIUS_M = 0.25
"""Scene points farther than this from the object cannot touch the gripper; they are skipped, metres."""
REACH_TRIES = 12
"""Ranked candidates tried for reachability before giving up (per source when handle grasps are offered)."""
STROKE_MARGIN_M = 0.005
"""A can's body grasp this close to the stroke is not tried: the camera sees the front half of a
round body, so the cloud's width across it (8.3-8.5 cm) falls short of the true one (9 cm), metres."""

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
    mask = ~observed_colour_mask(obs, colour_of(obj.name))
    pts, _ = depth_to_points(obs.depth, obs.intrinsics, mask=mask, stride=stride)
    pts = transform_points(obs.T_world_cam, pts)
    return pts[np.linalg.norm(pts - obj.centroid, axis=1) < SCENE_RADIUS_M]


def _wrist_friendly(T: np.ndarray, x_ref: np.ndarray | None) -> np.ndarray:
    """A parallel jaw is symmetric under a half turn about its approach: keep the wrist near x_ref."""
    if x_ref is not None and float(T[:3, 0] @ x_ref) < 0.0:
        return T @ _HALF_TURN
    return T


def _path_reachable(kin: Fr3Kinematics, T: np.ndarray, lift: np.ndarray, q0: np.ndarray,
                    cfg: NovaPlanConfig) -> np.ndarray | None:
    """``T`` or its half turn about the approach, whichever the arm reaches from ``q0`` without a wrist flip.

    The planner refuses a path on which a joint jumps more than 0.5 rad between samples (a side
    approach to a handle, a tilted grasp near the base), so the approach and the straight descent
    are planned here, as the motion planner will: the approach straight, else in joint space. Only the
    plan's IK walk runs (``check_ik_path``: the part that can fail); the step's timed plan is made once,
    for the grasp chosen.
    """
    for T_try in (T, T @ _HALF_TURN):
        for joint_approach in (False, True):
            try:
                check_ik_path(kin, np.array([T_try @ lift, T_try]), np.full(2, GRIPPER_OPEN), q0, cfg.motion,
                              approach_in_joint_space=joint_approach)
            except IKError:
                continue
            return T_try
    return None


def _try_order(sel: GraspSelection, handle_count: int, widths: np.ndarray, stroke_limit: float | None) -> list[int]:
    """Candidate indices to try for reachability, best first.

    Without handle candidates (``handle_count`` = 0): the top ``REACH_TRIES`` by S_total. With them
    (the first ``handle_count`` of the set), the surviving handle grasps come first: the human held the
    object there, and a body grasp near the stroke limit (``stroke_limit``) is dropped.
    """
    ranked = np.argsort(-sel.scores)
    ranked = ranked[sel.scores[ranked] > 0]
    if handle_count == 0:
        return ranked[:REACH_TRIES].tolist()
    handle = ranked[ranked < handle_count]
    other = ranked[ranked >= handle_count]
    if stroke_limit is not None:
        other = other[widths[other] <= stroke_limit]
    return [*handle[:REACH_TRIES].tolist(), *other[:REACH_TRIES].tolist()]


def choose_grasp(
    obs: Observation, obj: PerceivedObject, cfg: NovaPlanConfig, kin: Fr3Kinematics, *,
    x_ref: np.ndarray | None = None, contact_points: np.ndarray | None = None, seed: int = 0,
    proposer: Any = None, extra_candidates: GraspSet | None = None,
) -> GraspChoice:
    """Best reachable grasp: N candidates -> hand contact, collision and support filters -> IK check.

    Args:
        obs: the live observation (its cloud minus the object is the collision scene).
        obj: the perceived object to grasp.
        cfg: grasp and motion settings.
        kin: arm kinematics for the reachability check.
        x_ref: preferred closing axis (keeps the wrist mid-range).
        contact_points: (K, 3) human fingertip contacts, world frame (hand flow), or None.
        seed: sampling seed (the built-in proposer and the handle fit).
        proposer: any grasp proposer with ``propose(points, num_candidates=...)`` (e.g. the
            GraspGen client); default the built-in antipodal sampler.
        extra_candidates: grasps of a task-specific source tried ahead of the proposer's when they
            survive the filters. None: for a watering can with contact points, the grasps across
            the handle bar the contacts hold (``grasping.handle_grasp``); for a kit part (U, bar,
            arch), the grasps where a hand wraps it from its perceived pose (``grasping.part_grasp``);
            otherwise none.
    """
    if proposer is None:
        cands = AntipodalGraspProposer.from_config(cfg.grasp).propose(
            obj.points, num_candidates=cfg.grasp.num_candidates, rng=seed)
    else:
        cands = proposer.propose(obj.points, num_candidates=cfg.grasp.num_candidates)
    can = is_can(obj.name)
    if extra_candidates is None and can and contact_points is not None:
        _, extra_candidates = propose_handle_grasps(obj.points, contact_points, cfg.grasp, rng=seed)
    shape = part_shape_of(obj.name)
    if extra_candidates is None and shape is not None:
        part = perceive_part(obs, shape, colour_of(obj.name))
        # the kit's pose of a part lying flat, whose turn is known (not a U seen as a strip of top)
        if part is not None and part.tilt_spread_m < FLAT_SPREAD_M and not part.yaw_ambiguous:
            extra_candidates = propose_part_grasps(part, cfg.grasp)
    handle_count = 0 if extra_candidates is None else len(extra_candidates)
    if extra_candidates is not None and handle_count:
        cands = GraspSet.concatenate([extra_candidates, cands])
    scene = scene_points_without(obs, obj)
    sel = select_grasp(cands, obj.points, scene, cfg.grasp, contact_points=contact_points)
    stroke_limit = cfg.grasp.max_opening_m - STROKE_MARGIN_M if can else None
    lift = np.eye(4)
    lift[2, 3] = -cfg.motion.pregrasp_height_m
    for idx in _try_order(sel, handle_count, cands.widths_m, stroke_limit):
        g = cands.grasp(int(idx))
        T = _wrist_friendly(g.T_world_tcp, x_ref)
        reached = _path_reachable(kin, T, lift, obs.q, cfg)
        if reached is None:
            continue
        T = reached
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
        f"({handle_count} on a handle; filters: {sel.counts})"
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
