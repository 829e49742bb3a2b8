"""Hand-guided grasp selection: contact filter, collision filter, support scoring.

The candidates (any ``GraspSet``, e.g. from ``AntipodalGraspProposer`` or GraspGen) use
GraspGen's gripper frame: TCP origin between the pads, +Z approach, +X closing, the TCP
0.13 m along +Z from the flange. The pipeline, per candidate g:

1. contact: drop g when its palm line (the segment between the finger roots, see
   ``gripper_model.palm_lines``) is farther than ``contact_max_dist_m`` from any of the
   human fingertip contact points (skipped without contact points);
2. collision: drop g when a scene point (the scene without the object) is within
   ``collision_threshold_m`` of the gripper boxes;
3. object collision: drop g when a point of the object itself is within ``collision_threshold_m``
   of the gripper boxes at the approach opening: a pad or finger that would come down on the
   object (one arm of a U grasped with the other pad on the second arm) never reaches its pose;
4. support: S_support = fraction of object points within ``support_radius_m`` of the
   closing region between the pads; g with S_support = 0 is dropped.

Survivors are ranked by S_total = S_conf * S_support * S_clear, S_clear = 1 when they also keep
``PREFERRED_CLEARANCE_M`` from the scene and ``TIGHT_FACTOR`` otherwise; the best is returned.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from novaplan_core.config import GraspConfig
from novaplan_core.errors import GraspError
from novaplan_core.grasping.grasp_set import GraspSet
from novaplan_core.grasping.gripper_model import collision_free, palm_lines, support_fraction
from novaplan_core.grasping.top_grasp import Grasp

PREFERRED_CLEARANCE_M = 0.005
"""Survivors that keep every scene point this far from the gripper boxes rank ahead of tighter ones,
metres: a visible-surface cloud misses the edges it sees at a grazing angle, so a grasp that passes
the collision filter by a millimetre may still graze them."""
TIGHT_FACTOR = 0.5
"""S_total of a survivor that is collision free but not by ``PREFERRED_CLEARANCE_M`` is scaled by this."""
REMOVED_CONTACT = "contact"
REMOVED_COLLISION = "collision"
REMOVED_OBJECT_COLLISION = "object_collision"
REMOVED_NO_SUPPORT = "no_support"


@dataclass(frozen=True)
class GraspSelection:
    """The chosen grasp and what happened to every candidate."""

    best: Grasp
    """The top-ranked candidate; its ``confidence`` is its S_total."""
    best_index: int
    """Index of ``best`` in the candidate set."""
    scores: np.ndarray
    """(G,) S_total = S_conf * S_support * S_clear; 0 for filtered candidates."""
    support: np.ndarray
    """(G,) S_support; 0 where a candidate was filtered before scoring."""
    removed_by: tuple[str | None, ...]
    """(G,) the filter that dropped each candidate ("contact", "collision", "object_collision",
    "no_support") or None if kept."""
    num_candidates: int
    num_removed_contact: int
    num_removed_collision: int
    num_removed_no_support: int
    num_kept: int
    num_removed_object_collision: int = 0

    @property
    def counts(self) -> dict[str, int]:
        """Candidates in, removed per filter, and kept."""
        return {
            "candidates": self.num_candidates, REMOVED_CONTACT: self.num_removed_contact,
            REMOVED_COLLISION: self.num_removed_collision,
            REMOVED_OBJECT_COLLISION: self.num_removed_object_collision,
            REMOVED_NO_SUPPORT: self.num_removed_no_support,
            "kept": self.num_kept,
        }


def palm_line_distances(grasps: GraspSet, contact_points: np.ndarray) -> np.ndarray:
    """Distance from each contact point to each grasp's palm line.

    Args:
        grasps: G candidates.
        contact_points: (K, 3) fingertip contact points, world frame, metres.

    Returns:
        (G, K) point-to-segment distances, metres.
    """
    c = np.asarray(contact_points, dtype=float)
    if c.ndim != 2 or c.shape[1] != 3 or len(c) == 0:
        raise GraspError(f"contact_points have shape {c.shape}; expected (K, 3) with K >= 1")
    seg = palm_lines(grasps.Ts_world_tcp, grasps.widths_m)
    a, ab = seg[:, 0], seg[:, 1] - seg[:, 0]
    rel = c[None, :, :] - a[:, None, :]  # (G, K, 3)
    t = np.einsum("gkj,gj->gk", rel, ab) / np.maximum(np.sum(ab * ab, axis=1), 1e-18)[:, None]
    closest = a[:, None, :] + np.clip(t, 0.0, 1.0)[:, :, None] * ab[:, None, :]
    return np.linalg.norm(c[None] - closest, axis=2)


def select_grasp(
    grasps: GraspSet, object_points: np.ndarray, scene_points_without_object: np.ndarray, cfg: GraspConfig,
    *, contact_points: np.ndarray | None = None, collision_opening_m: float | None = None,
) -> GraspSelection:
    """Filter and rank grasp candidates with the human's contacts, the scene and the object.

    Args:
        grasps: G candidates, world frame.
        object_points: (N, 3) points of the object to grasp, world frame, metres.
        scene_points_without_object: (M, 3) all other scene points (table, other objects),
            world frame, metres; M may be 0.
        cfg: thresholds (``contact_max_dist_m``, ``collision_threshold_m``, ``support_radius_m``,
            ``max_opening_m``).
        contact_points: optional (K, 3) fingertip contacts from the human video, world frame,
            metres; None skips the contact filter.
        collision_opening_m: pad opening at which the gripper is collision-tested, metres;
            None means ``cfg.max_opening_m`` (the gripper approaches fully open). A candidate
            is never tested narrower than its own width; 0 tests every candidate at its width.

    Returns:
        GraspSelection with the best candidate and the per-candidate record.

    Raises:
        GraspError: no candidates, bad shapes, or no candidate survives the filters (the
            message gives the per-filter counts).
    """
    G = len(grasps)
    if G == 0:
        raise GraspError("no grasp candidates to select from; need >= 1")
    obj = np.asarray(object_points, dtype=float)
    scene = np.asarray(scene_points_without_object, dtype=float)
    if scene.size == 0:
        scene = scene.reshape(0, 3)
    if scene.ndim != 2 or scene.shape[1] != 3:
        raise GraspError(f"scene_points_without_object have shape {scene.shape}; expected (M, 3)")
    if obj.ndim != 2 or obj.shape[1] != 3 or len(obj) == 0:
        raise GraspError(f"object_points have shape {obj.shape}; expected (N, 3) with N >= 1")
    opening = cfg.max_opening_m if collision_opening_m is None else collision_opening_m
    if not 0.0 <= opening <= cfg.max_opening_m:
        raise GraspError(f"collision_opening_m={opening}; allowed: [0, {cfg.max_opening_m}] m")
    if grasps.widths_m.max() > cfg.max_opening_m + 1e-9:
        raise GraspError(
            f"a candidate is {grasps.widths_m.max():.4f} m wide; the gripper opens to {cfg.max_opening_m} m"
        )

    removed = np.full(G, None, dtype=object)
    alive = np.ones(G, dtype=bool)
    tree: cKDTree | None = None
    if contact_points is not None:
        far = palm_line_distances(grasps, contact_points).max(axis=1) > cfg.contact_max_dist_m
        removed[far] = REMOVED_CONTACT
        alive &= ~far

    idx = np.flatnonzero(alive)
    if len(idx) and len(scene):
        sub = grasps.subset(idx)
        widths = np.maximum(sub.widths_m, opening)
        tree = cKDTree(scene)
        free = collision_free(sub.Ts_world_tcp, widths, scene, cfg.collision_threshold_m, tree=tree)
        removed[idx[~free]] = REMOVED_COLLISION
        alive[idx[~free]] = False

    idx = np.flatnonzero(alive)
    if len(idx):
        sub = grasps.subset(idx)
        # at the approach opening the pads stand clear of what they will close on; an object point
        # inside a pad, finger or the housing there is part of the object the gripper lands on
        free = collision_free(sub.Ts_world_tcp, np.maximum(sub.widths_m, opening), obj,
                              cfg.collision_threshold_m, tree=cKDTree(obj))
        removed[idx[~free]] = REMOVED_OBJECT_COLLISION
        alive[idx[~free]] = False

    support = np.zeros(G)
    idx = np.flatnonzero(alive)
    if len(idx):
        support[idx] = support_fraction(
            grasps.Ts_world_tcp[idx], grasps.widths_m[idx], obj, cfg.support_radius_m,
        )
        bare = idx[support[idx] <= 0.0]
        removed[bare] = REMOVED_NO_SUPPORT
        alive[bare] = False

    clear = np.zeros(G)
    idx = np.flatnonzero(alive)
    if len(idx):
        clear[idx] = 1.0
        if len(scene) and PREFERRED_CLEARANCE_M > cfg.collision_threshold_m:
            sub = grasps.subset(idx)
            roomy = collision_free(sub.Ts_world_tcp, np.maximum(sub.widths_m, opening), scene,
                                   PREFERRED_CLEARANCE_M, tree=tree if tree is not None else cKDTree(scene))
            clear[idx[~roomy]] = TIGHT_FACTOR
    scores = np.where(alive, grasps.confidence * support * clear, 0.0)
    counts = {k: int(np.sum(removed == k))
              for k in (REMOVED_CONTACT, REMOVED_COLLISION, REMOVED_OBJECT_COLLISION, REMOVED_NO_SUPPORT)}
    if not alive.any():
        raise GraspError(
            f"no grasp survived selection: {G} candidates, removed {counts[REMOVED_CONTACT]} by contact "
            f"(palm line > {cfg.contact_max_dist_m} m from the contacts), {counts[REMOVED_COLLISION]} by "
            f"collision (< {cfg.collision_threshold_m} m), {counts[REMOVED_OBJECT_COLLISION]} landing on the "
            f"object itself, {counts[REMOVED_NO_SUPPORT]} with no support "
            f"within {cfg.support_radius_m} m"
        )
    best_index = int(np.argmax(scores))
    g = grasps.grasp(best_index)
    best = Grasp(T_world_tcp=g.T_world_tcp, width_m=g.width_m, confidence=float(scores[best_index]))
    return GraspSelection(
        best=best, best_index=best_index, scores=scores, support=support, removed_by=tuple(removed.tolist()),
        num_candidates=G, num_removed_contact=counts[REMOVED_CONTACT],
        num_removed_collision=counts[REMOVED_COLLISION], num_removed_no_support=counts[REMOVED_NO_SUPPORT],
        num_removed_object_collision=counts[REMOVED_OBJECT_COLLISION],
        num_kept=int(alive.sum()),
    )
