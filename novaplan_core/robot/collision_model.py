"""What the safety check collides a trajectory against: the ``CollisionModel`` protocol and its models.

``PerceivedCollisionModel`` is the one the loop uses. Its world is

- the **static cell** declared in ``SafetyConfig``: the table top (a half-space over its xy extent)
  and fixture boxes (sampled on their faces, 5 mm apart);
- the **perceived points** of the current observation (depth at ``cloud_stride_px``, world frame),
  minus the table band, minus what lies within ``robot_filter_m`` of the robot's own geometry at the
  observed joint angles, minus what lies within ``grasped_exclusion_m`` of the grasped object's
  points or of their convex hull (what its mask missed, a strut or an edge, is still the object), and
  of its ``attached_points`` (parts of another colour that join it, a watering can's spout: excluded,
  so the object does not meet itself where it stood, but not carried: the check does not cover
  them while held). Points of the support (what the object is set on: a block, a cup, a slot, a board) are
  kept apart: they may lie up to ``support_margin_m`` inside the robot's geometry (placing presses
  the jaws onto the support), and the held object may touch them (that contact is the goal). The
  support is the named target's points and whatever lies within ``support_contact_m`` of the
  carried object where the jaws open (a socket's walls when the target is only a seat).
- the **held object**: its perceived points, carried with the grasp (``T_tcp_obj`` from the grasp
  pose), present while the jaws are closed. Each must keep ``held_clearance_m`` from every other
  perceived point and stay above the table top (less the depth it rested at, plus
  ``held_table_tolerance_m``).

The robot is its collision geoms (meshes, boxes, cylinders) as convex polytopes in their geom
frames (``RobotGeometry``). The signed distance of a point to a polytope is bounded below by the
largest of its face-plane distances (exact inside and in front of a face, smaller elsewhere), so the
check is conservative.

Between samples (soundness). The controller interpolates q linearly between samples. Along
q(s) = q_k + s dq a point on link i at most distance R_j from joint j's axis moves at most
sum_j |dq_j| R_j, with R_j bounded by the rigid chain lengths from joint j to the link plus the
geom's bounding radius (``RobotGeometry.motion_bound``). Every margin used here (signed distance
minus the allowed value) is 1-Lipschitz in that motion, so an interval whose end margins m_k,
m_k+1 satisfy (m_k + m_k+1 - delta) / 2 >= 0 is collision-free over its whole length. An interval
that does not is halved (at most ``max_subdivisions`` times, the midpoints checked like samples);
one still uncertified is refused.

Limits, stated rather than hidden: what is not seen (the far side of an object) is not in the world;
the perceived points are a surface, so how deep they lie inside a robot part is at most that part's
half thickness (a thin finger pushed into the support is not bounded by ``support_margin_m``, the
housing is); a held object's penetration into the support is not measured at all.

``MjSceneCollisionModel`` checks against a compiled MuJoCo scene with every object where a state
says it is: a model of the cell as a simulator knows it, for tests and evaluators, never for a
decision of the loop.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import mujoco
import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from novaplan_core.config import SafetyConfig
from novaplan_core.errors import ConfigError
from novaplan_core.robot.kinematics import LINK_NAMES, Fr3Kinematics
from novaplan_core.robot.trajectory import GRIPPER_MAX, JointTrajectory

ROBOT_BODIES: tuple[str, ...] = LINK_NAMES + ("gripper", "finger_left_body", "finger_right_body")
"""Bodies whose collision geoms count as the robot (the base and link 0 do not move)."""
ARM_JOINT_NAMES: tuple[str, ...] = tuple(f"fr3_joint{i}" for i in range(1, 8))
"""Arm joints, base to flange."""
FINGER_JOINT_NAMES: tuple[str, ...] = ("finger_left", "finger_right")
"""Slide joints of the jaws (each at the gripper's half-opening, metres)."""
QUERY_MARGIN_M = 0.05
"""Points farther than this from a part's bounding sphere are not resolved (margins saturate here), m."""
FIXTURE_SPACING_M = 0.005
"""Spacing of the points sampled on a fixture box's faces, metres."""
CYLINDER_SIDES = 16
"""A cylinder (or capsule) is bounded by the circumscribed prism with this many sides."""
WORLD_PARTS: tuple[str, ...] = ("perceived points", "table", "support points")
"""What a margin of ``PerceivedCollisionModel`` is limited by (violations name it)."""


@dataclass(frozen=True)
class Contact:
    """One place where a trajectory is not clear of the world."""

    sample: int
    """Index of the trajectory sample where the pair is deepest (between samples: the interval's first)."""
    time_s: float
    """Time of that sample, s."""
    part: str
    """The robot body, or ``held object``."""
    other: str
    """What it meets: ``table``, ``perceived points``, ``support points``, a body or geom name."""
    depth_m: float
    """Penetration (or shortfall of clearance), metres: for perceived points, how deep the deepest one
    lies inside the robot's geometry (at most the part's half thickness: the points are a surface)."""
    allowed_m: float
    """Penetration that would have been accepted, metres."""
    between_samples: bool = False
    """True if the samples are clear but the interval after ``sample`` could not be certified."""
    halvings: int = 0
    """For ``between_samples``: how often the interval was halved before giving up."""

    def message(self) -> str:
        where = f"t={self.time_s:.3f}s (sample {self.sample})"
        if self.between_samples:
            return (f"{where}: {self.part} <-> {self.other}: clearance between this sample and the next is not "
                    f"certified (margin {-self.depth_m * 1e3:.1f} mm after {self.halvings} halvings)")
        if self.allowed_m < 0.0:  # a clearance is required (held object vs other points)
            return (f"{where}: collision {self.part} <-> {self.other} "
                    f"(clearance {-self.depth_m * 1e3:.1f} mm; required {-self.allowed_m * 1e3:.1f} mm)")
        return (f"{where}: collision {self.part} <-> {self.other} "
                f"(penetration {self.depth_m * 1e3:.1f} mm; allowed {self.allowed_m * 1e3 + 0.0:.1f} mm)")


@dataclass(frozen=True)
class CollisionReport:
    """What a ``CollisionModel`` found along a trajectory."""

    contacts: tuple[Contact, ...]
    min_clearance_m: float
    """Smallest robot-to-world margin over the samples, metres (saturates at ``QUERY_MARGIN_M``)."""
    samples_checked: int
    intervals_subdivided: int = 0
    """Sample intervals that needed halving before they were certified (or refused)."""


class CollisionModel(Protocol):
    """The world a trajectory is checked against, before it reaches the robot."""

    def check(self, kin: Fr3Kinematics, traj: JointTrajectory) -> CollisionReport:
        """Every sample of ``traj`` (poses from FK of ``traj.q``) and the motion between samples."""
        ...


# --- the robot's geometry -------------------------------------------------------------------

def _geom_vertices(model: mujoco.MjModel, g: int) -> np.ndarray:
    """(V, 3) vertices, geom frame, metres, of a convex polytope containing geom ``g``."""
    t, size = int(model.geom_type[g]), model.geom_size[g]
    if t == mujoco.mjtGeom.mjGEOM_MESH:
        m = int(model.geom_dataid[g])
        a = int(model.mesh_vertadr[m])
        return np.asarray(model.mesh_vert[a:a + int(model.mesh_vertnum[m])], dtype=float)
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        return np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * size
    if t in (mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_CAPSULE):
        r, h = float(size[0]), float(size[1]) + (float(size[0]) if t == mujoco.mjtGeom.mjGEOM_CAPSULE else 0.0)
        ang = np.linspace(0.0, 2.0 * np.pi, CYLINDER_SIDES, endpoint=False)
        rc = r / np.cos(np.pi / CYLINDER_SIDES)
        ring = np.stack([rc * np.cos(ang), rc * np.sin(ang)], axis=1)
        return np.concatenate([np.c_[ring, np.full(len(ang), -h)], np.c_[ring, np.full(len(ang), h)]])
    if t == mujoco.mjtGeom.mjGEOM_SPHERE:
        return np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * float(size[0])
    raise ConfigError(f"robot geom {model.geom(g).name!r} has type {t}; supported: mesh, box, cylinder, capsule, sphere")


@dataclass(frozen=True)
class ConvexPart:
    """One robot collision geom as a convex polytope in its geom frame."""

    name: str
    """Body name (what a violation names)."""
    geom: int
    vertices: np.ndarray
    """(V, 3) metres, geom frame."""
    planes: np.ndarray
    """(F, 4) outward unit normals n and offsets c: n . x + c <= 0 inside, geom frame."""
    radius: float
    """Largest vertex distance from the geom origin, metres."""
    reach: np.ndarray
    """(7,) bound on the distance of any point of the part (or within QUERY_MARGIN_M of it) from each
    joint's axis, over every configuration, metres (0 for joints that do not move it)."""
    finger: bool = False
    """Moves with the jaws (its displacement also grows with the change of opening)."""

    def signed_distance(self, points_local: np.ndarray) -> np.ndarray:
        """(K,) lower bounds of the signed distance (negative inside) of (K, 3) geom-frame points, m."""
        return np.max(points_local @ self.planes[:, :3].T + self.planes[:, 3], axis=1)


class RobotGeometry:
    """The FR3 + gripper collision geoms of an ``MjModel``, posed by joint angles and jaw opening."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self._data = mujoco.MjData(model)
        jid = []
        for n in ARM_JOINT_NAMES + FINGER_JOINT_NAMES:
            j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)
            if j < 0:
                raise ConfigError(f"joint {n!r} not in the model; the robot needs {ARM_JOINT_NAMES + FINGER_JOINT_NAMES}")
            jid.append(j)
        self._arm_adr = np.array([model.jnt_qposadr[j] for j in jid[:7]])
        self._finger_adr = np.array([model.jnt_qposadr[j] for j in jid[7:]])
        bodies = {}
        for n in ROBOT_BODIES:
            b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n)
            if b < 0:
                raise ConfigError(f"body {n!r} not in the model; the robot needs {ROBOT_BODIES}")
            bodies[b] = n
        self.body_ids = frozenset(bodies)
        mujoco.mj_kinematics(model, self._data)
        anchors = np.array([self._data.xanchor[j] for j in jid[:7]])
        chain = np.linalg.norm(np.diff(anchors, axis=0), axis=1)  # rigid: a_j+1 is fixed on link j
        link_of = {b: (ROBOT_BODIES.index(n) if n in LINK_NAMES else 6) for b, n in bodies.items()}
        parts = []
        for g in range(model.ngeom):
            b = int(model.geom_bodyid[g])
            if b not in bodies or (model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0):
                continue
            v = _geom_vertices(model, g)
            hull = ConvexHull(v)
            radius = float(np.linalg.norm(v, axis=1).max())
            i = link_of[b]
            finger = bodies[b].startswith("finger")
            to_anchor = float(np.linalg.norm(self._data.geom_xpos[g] - anchors[i])) + (GRIPPER_MAX if finger else 0.0)
            reach = np.zeros(7)
            for j in range(i + 1):
                reach[j] = float(chain[j:i].sum()) + to_anchor + radius + QUERY_MARGIN_M
            parts.append(ConvexPart(name=bodies[b], geom=g, vertices=v, planes=np.asarray(hull.equations),
                                    radius=radius, reach=reach, finger=finger))
        self.parts: tuple[ConvexPart, ...] = tuple(parts)
        self._tcp_reach = np.array([float(chain[j:6].sum()) for j in range(7)])
        self._tcp_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tcp")
        self._anchor7 = anchors[6]

    def tcp_reach(self, radius: float) -> np.ndarray:
        """(7,) the ``reach`` bound for a body of ``radius`` around a centre ``radius`` from the TCP, m."""
        mujoco.mj_kinematics(self.model, self._data)
        d = float(np.linalg.norm(self._data.site_xpos[self._tcp_site] - self._anchor7))
        return self._tcp_reach + d + radius

    def poses(self, q: np.ndarray, gripper: float) -> tuple[np.ndarray, np.ndarray]:
        """World poses of every part at (q (7,) rad, gripper half-opening m): R (P, 3, 3), t (P, 3)."""
        self._data.qpos[self._arm_adr] = q
        self._data.qpos[self._finger_adr] = gripper
        mujoco.mj_kinematics(self.model, self._data)
        idx = [p.geom for p in self.parts]
        return self._data.geom_xmat[idx].reshape(-1, 3, 3).copy(), self._data.geom_xpos[idx].copy()

    def motion_bound(self, dq: np.ndarray, dgripper: float) -> np.ndarray:
        """(P,) how far any point of each part (or near it) moves along a linear joint step ``dq``, m."""
        out = np.array([float(np.abs(dq) @ p.reach) for p in self.parts])
        return out + np.array([abs(dgripper) if p.finger else 0.0 for p in self.parts])


# --- the perceived world ----------------------------------------------------------------------

@dataclass(frozen=True)
class HeldObject:
    """An object in the jaws: its perceived points carried with the grasp."""

    points_tcp: np.ndarray
    """(K, 3) the object's perceived points in the TCP frame, metres."""
    table_allowance_m: float = 0.0
    """How far below the table top its lowest point already was where it rested, metres."""
    point_allowance_m: float = 0.0
    """How far inside the clearance of other points it already was where it rested, metres."""


def _voxel_subsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """One point per occupied voxel of edge ``voxel_m`` (the first seen)."""
    if len(points) == 0:
        return points
    keys = np.floor(points / voxel_m).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(first)]


def _inside_hull(points: np.ndarray, query: np.ndarray, grow_m: float) -> np.ndarray:
    """(Q,) whether each query point lies within ``grow_m`` of the convex hull of ``points`` (N, 3), m;
    all False when the points span no volume."""
    if len(points) < 4 or len(query) == 0:
        return np.zeros(len(query), bool)
    try:
        eq = ConvexHull(points).equations
    except QhullError:
        return np.zeros(len(query), bool)
    return np.max(query @ eq[:, :3].T + eq[:, 3], axis=1) < grow_m


def _box_surface_points(box: Sequence[float]) -> np.ndarray:
    """(K, 3) points on the faces of an axis-aligned box (cx, cy, cz, hx, hy, hz), FIXTURE_SPACING_M apart."""
    c, h = np.asarray(box[:3], float), np.asarray(box[3:], float)
    axes = [np.linspace(-hk, hk, max(2, int(np.ceil(2 * hk / FIXTURE_SPACING_M)) + 1)) for hk in h]
    out = []
    for k in range(3):
        a, b = [axes[m] for m in range(3) if m != k]
        A, B = np.meshgrid(a, b, indexing="ij")
        for s in (-1.0, 1.0):
            P = np.zeros((A.size, 3))
            P[:, [m for m in range(3) if m != k]] = np.c_[A.ravel(), B.ravel()]
            P[:, k] = s * h[k]
            out.append(P)
    return np.concatenate(out) + c


@dataclass
class PerceivedCollisionModel:
    """Static cell + perceived points + the held object's perceived points (see the module docstring)."""

    robot: RobotGeometry
    cfg: SafetyConfig
    points: np.ndarray
    """(M, 3) perceived (and fixture) points the robot and the held object must keep clear of, world, m."""
    support_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """(S, 3) perceived points of the support, world, m."""
    held: HeldObject | None = None

    def __post_init__(self) -> None:
        self._tree = cKDTree(self.points) if len(self.points) else None
        self._support_tree = cKDTree(self.support_points) if len(self.support_points) else None
        if self.held is not None:
            pts = self.held.points_tcp
            self._held_radius = float(np.linalg.norm(pts, axis=1).max()) if len(pts) else 0.0
            self._held_reach = self.robot.tcp_reach(self._held_radius)

    @classmethod
    def from_observation(
        cls, robot: RobotGeometry, cfg: SafetyConfig, points_world: np.ndarray, q_observed: np.ndarray,
        gripper_observed: float, *, grasped_points: np.ndarray | None = None,
        support_points: np.ndarray | None = None, T_world_tcp_grasp: np.ndarray | None = None,
        T_world_tcp_release: np.ndarray | None = None, attached_points: np.ndarray | None = None,
    ) -> PerceivedCollisionModel:
        """Build the world from one observation's points.

        Args:
            robot: the robot's collision geometry.
            cfg: the static cell and the margins.
            points_world: (N, 3) the observation's depth points, world frame, metres (any density; they
                are thinned to one per 3 mm voxel).
            q_observed: (7,) joint angles at capture, rad (the arm's own points are removed there).
            gripper_observed: jaw half-opening at capture, metres.
            grasped_points: (G, 3) perceived points of the object to be grasped, world frame: excluded
                from the world and, with ``T_world_tcp_grasp``, carried while the jaws are closed.
            support_points: (S, 3) perceived points of what the object is set on, world frame.
            T_world_tcp_grasp: (4, 4) the grasp pose; None = nothing is carried (a push, a drawer pull).
            T_world_tcp_release: (4, 4) where the jaws open again: the perceived points within
                ``support_contact_m`` of the carried object there are the support too (a socket's walls,
                a board no name points to).
            attached_points: (A, 3) perceived points of parts of the grasped object its points leave out
                (``perception.can.can_attachment_points``: a can's spout), world frame: excluded from the
                world like ``grasped_points``, not carried.
        """
        P = np.asarray(points_world, float).reshape(-1, 3)
        P = P[np.all(np.isfinite(P), axis=1)]
        P = P[P[:, 2] > cfg.table_top_z_m + cfg.table_band_m]
        P = _voxel_subsample(P, 0.003)
        if len(P):
            R, t = robot.poses(np.asarray(q_observed, float), float(gripper_observed))
            keep = np.ones(len(P), bool)
            tree = cKDTree(P)
            for part, Rp, tp in zip(robot.parts, R, t):
                near = tree.query_ball_point(tp, part.radius + cfg.robot_filter_m)
                if near:
                    local = (P[near] - tp) @ Rp
                    keep[np.asarray(near)[part.signed_distance(local) < cfg.robot_filter_m]] = False
            P = P[keep]
        G = np.zeros((0, 3)) if grasped_points is None else np.asarray(grasped_points, float).reshape(-1, 3)
        if len(G) and len(P):
            d, _ = cKDTree(G).query(P, distance_upper_bound=cfg.grasped_exclusion_m)
            P = P[~np.isfinite(d)]
            P = P[~_inside_hull(G, P, cfg.grasped_exclusion_m)]  # parts of it its mask missed (a strut, an edge)
        A = np.zeros((0, 3)) if attached_points is None else np.asarray(attached_points, float).reshape(-1, 3)
        A = A[np.all(np.isfinite(A), axis=1)]
        if len(A) and len(P):  # the object's own parts of another colour, not an obstacle where it stood
            d, _ = cKDTree(A).query(P, distance_upper_bound=cfg.grasped_exclusion_m)
            P = P[~np.isfinite(d)]
        S = np.zeros((0, 3)) if support_points is None else np.asarray(support_points, float).reshape(-1, 3)
        S = S[np.all(np.isfinite(S), axis=1)]
        if T_world_tcp_release is not None and T_world_tcp_grasp is not None and len(G) and len(P):
            T_rel = np.asarray(T_world_tcp_release, float) @ np.linalg.inv(np.asarray(T_world_tcp_grasp, float))
            at_release = G @ T_rel[:3, :3].T + T_rel[:3, 3]
            d, _ = cKDTree(at_release).query(P, distance_upper_bound=cfg.support_contact_m)
            S = np.concatenate([S, P[np.isfinite(d)]])
            P = P[~np.isfinite(d)]
        if len(S) and len(P):
            d, _ = cKDTree(S).query(P, distance_upper_bound=0.004)
            S = np.concatenate([S, P[np.isfinite(d)]])
            P = P[~np.isfinite(d)]
        S = _voxel_subsample(S, 0.003)
        for box in cfg.fixtures:
            P = np.concatenate([P, _box_surface_points(box)])
        held = None
        if T_world_tcp_grasp is not None and len(G):
            Gs = _voxel_subsample(G[np.all(np.isfinite(G), axis=1)], 0.005)
            T_tcp_world = np.linalg.inv(np.asarray(T_world_tcp_grasp, float))
            pts_tcp = Gs @ T_tcp_world[:3, :3].T + T_tcp_world[:3, 3]
            table_allow = max(0.0, cfg.table_top_z_m - float(Gs[:, 2].min())) if len(Gs) else 0.0
            point_allow = 0.0
            if len(P) and len(Gs):
                d, _ = cKDTree(P).query(Gs, distance_upper_bound=cfg.held_clearance_m)
                point_allow = max(0.0, cfg.held_clearance_m - float(d.min())) if np.isfinite(d).any() else 0.0
            held = HeldObject(points_tcp=pts_tcp, table_allowance_m=table_allow, point_allowance_m=point_allow)
        return cls(robot=robot, cfg=cfg, points=P, support_points=S, held=held)

    # margins: signed distance minus what is required; >= 0 is clear

    def _margins(self, kin: Fr3Kinematics, Q: np.ndarray, G: np.ndarray, holding: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Margins at configurations (Q (N, 7) rad, G (N,) m; ``holding`` (N,) bool): (N, P + 1), the
        last column the held object's, and what limits each (an index into ``WORLD_PARTS``)."""
        cfg = self.cfg
        n, parts = len(Q), self.robot.parts
        out = np.full((n, len(parts) + 1), QUERY_MARGIN_M)
        what = np.zeros(out.shape, dtype=np.int64)
        poses = [self.robot.poses(Q[k], float(G[k])) for k in range(n)]
        Rs = np.stack([p[0] for p in poses])  # (N, P, 3, 3)
        ts = np.stack([p[1] for p in poses])  # (N, P, 3)
        (x0, y0), (x1, y1) = cfg.table_min_xy, cfg.table_max_xy

        def lower(col: int, m: np.ndarray, code: int, rows: np.ndarray | None = None) -> None:
            rows = np.arange(n) if rows is None else rows
            better = m < out[rows, col]
            out[rows[better], col] = m[better]
            what[rows[better], col] = code

        for i, part in enumerate(parts):
            c = ts[:, i]
            inside = ((c[:, 0] >= x0 + part.radius) & (c[:, 0] <= x1 - part.radius)
                      & (c[:, 1] >= y0 + part.radius) & (c[:, 1] <= y1 - part.radius))
            z = (Rs[:, i, 2, :] @ part.vertices.T).min(axis=1) + c[:, 2]  # every vertex over the table top
            for kk in np.flatnonzero(~inside):  # near the table's edge: only the vertices over it
                V = part.vertices @ Rs[kk, i].T + c[kk]
                over = (V[:, 0] >= x0) & (V[:, 0] <= x1) & (V[:, 1] >= y0) & (V[:, 1] <= y1)
                z[kk] = float(V[over, 2].min()) if over.any() else np.inf
            lower(i, z - cfg.table_top_z_m - cfg.clearance_m, 1)
            for tree, pts, req, code in ((self._tree, self.points, cfg.clearance_m, 0),
                                         (self._support_tree, self.support_points, -cfg.support_margin_m, 2)):
                if tree is None:
                    continue
                r = part.radius + QUERY_MARGIN_M
                d, _ = tree.query(c, distance_upper_bound=r)
                rows = np.flatnonzero(np.isfinite(d))
                if len(rows):
                    m = np.array([float(part.signed_distance((pts[near] - c[kk]) @ Rs[kk, i]).min())
                                  for kk, near in zip(rows, tree.query_ball_point(c[rows], r))]) - req
                    lower(i, m, code, rows)
        if self.held is not None and holding.any():
            ks = np.flatnonzero(holding)
            Ts = np.stack([kin.fk(Q[k]) for k in ks])
            W = np.matmul(self.held.points_tcp[None], np.transpose(Ts[:, :3, :3], (0, 2, 1))) + Ts[:, None, :3, 3]
            over = (W[..., 0] >= x0) & (W[..., 0] <= x1) & (W[..., 1] >= y0) & (W[..., 1] <= y1)
            lower(-1, np.where(over, W[..., 2], np.inf).min(axis=1) - cfg.table_top_z_m + cfg.held_table_tolerance_m
                  + self.held.table_allowance_m, 1, ks)
            if self._tree is not None:
                d, _ = self._tree.query(W.reshape(-1, 3), distance_upper_bound=QUERY_MARGIN_M + cfg.held_clearance_m)
                lower(-1, d.reshape(len(ks), -1).min(axis=1) - cfg.held_clearance_m + self.held.point_allowance_m,
                      0, ks)
        return out, what

    def _state(self, kin: Fr3Kinematics, q: np.ndarray, g: float, holding: bool) -> tuple[np.ndarray, np.ndarray]:
        m, w = self._margins(kin, q[None, :], np.array([g]), np.array([holding]))
        return m[0], w[0]

    def check(self, kin: Fr3Kinematics, traj: JointTrajectory) -> CollisionReport:
        cfg = self.cfg
        n = len(traj.times)
        holding = (traj.gripper < 0.5 * float(np.max(traj.gripper))) if self.held is not None else np.zeros(n, bool)
        names = [p.name for p in self.robot.parts] + ["held object"]
        contacts: dict[tuple[str, str], Contact] = {}
        margins, whats = self._margins(kin, traj.q, traj.gripper, holding)
        for k, i in zip(*np.nonzero(margins < 0.0)):
            k, i = int(k), int(i)
            other = WORLD_PARTS[whats[k, i]]
            allowed = self._allowed(names[i], other)
            depth = float(-margins[k, i] + allowed)
            seen = contacts.get((names[i], other))
            if seen is None or depth > seen.depth_m:  # each pair reported where it is deepest
                contacts[(names[i], other)] = Contact(sample=k, time_s=float(traj.times[k]), part=names[i],
                                                      other=other, depth_m=depth, allowed_m=allowed)
        subdivided = 0
        dQ, dG = np.abs(np.diff(traj.q, axis=0)), np.abs(np.diff(traj.gripper))
        fingers = np.array([p.finger for p in self.robot.parts])
        deltas = np.concatenate([dQ @ np.stack([p.reach for p in self.robot.parts]).T + dG[:, None] * fingers,
                                 (dQ @ self._held_reach)[:, None] if self.held is not None
                                 else np.zeros((n - 1, 1))], axis=1)  # (N-1, P+1) motion bounds, m
        clear = np.all(0.5 * (margins[:-1] + margins[1:] - deltas) >= 0.0, axis=1)
        for k in np.flatnonzero(~clear):
            k = int(k)
            hold_k = bool(holding[k] or holding[k + 1])
            delta = deltas[k] if hold_k else np.append(deltas[k, :-1], 0.0)
            if np.all(0.5 * (margins[k] + margins[k + 1] - delta) >= 0.0):
                continue
            if np.any(margins[k] < 0.0) or np.any(margins[k + 1] < 0.0):
                continue  # already refused at a sample
            subdivided += 1
            bad = self._certify(kin, traj.q[k], traj.q[k + 1], float(traj.gripper[k]), float(traj.gripper[k + 1]),
                                hold_k, margins[k], margins[k + 1], delta, cfg.max_subdivisions)
            if bad is not None:
                ib, m_bad, collides, other = bad
                key = (names[ib], other if collides else "between samples")
                if key not in contacts:
                    allowed = self._allowed(names[ib], other) if collides else 0.0
                    contacts[key] = Contact(sample=k, time_s=float(traj.times[k]), part=names[ib],
                                            other=other or "the world", depth_m=float(-m_bad + allowed),
                                            allowed_m=allowed, between_samples=not collides,
                                            halvings=cfg.max_subdivisions)
        return CollisionReport(contacts=tuple(contacts.values()), min_clearance_m=float(margins[:, :-1].min()),
                               samples_checked=n, intervals_subdivided=subdivided)

    def _allowed(self, part: str, other: str) -> float:
        cfg = self.cfg
        if other == "support points":
            return cfg.support_margin_m
        if part == "held object" and self.held is not None:
            return (cfg.held_table_tolerance_m + self.held.table_allowance_m if other == "table"
                    else self.held.point_allowance_m - cfg.held_clearance_m)
        return -cfg.clearance_m

    def _certify(self, kin: Fr3Kinematics, qa: np.ndarray, qb: np.ndarray, ga: float, gb: float, holding: bool,
                 ma: np.ndarray, mb: np.ndarray, delta: np.ndarray, depth: int
                 ) -> tuple[int, float, bool, str] | None:
        """None if the interval is clear; else (part index, margin, whether a midpoint collides, with what)."""
        if np.all(0.5 * (ma + mb - delta) >= 0.0):
            return None
        if depth == 0:
            i = int(np.argmin(0.5 * (ma + mb - delta)))
            return i, float(0.5 * (ma[i] + mb[i] - delta[i])), False, "between samples"
        qm, gm = 0.5 * (qa + qb), 0.5 * (ga + gb)
        mm, what = self._state(kin, qm, gm, holding)
        if np.any(mm < 0.0):
            i = int(np.argmin(mm))
            return i, float(mm[i]), True, WORLD_PARTS[int(what[i])]
        half = 0.5 * delta
        return (self._certify(kin, qa, qm, ga, gm, holding, ma, mm, half, depth - 1)
                or self._certify(kin, qm, qb, gm, gb, holding, mm, mb, half, depth - 1))


# --- the simulated cell's model (tests and evaluators) ---------------------------------------------

class MjScene(Protocol):
    """What ``MjSceneCollisionModel`` reads of a compiled scene (``sim.scene.SceneModel`` has it)."""

    model: mujoco.MjModel
    arm_qpos_adr: np.ndarray
    finger_qpos_adr: np.ndarray


@dataclass(frozen=True)
class CarriedObject:
    """An object held in the gripper while the jaws are closed; checked as part of the robot."""

    body: str
    """Body name of the object (a free body)."""
    T_tcp_obj: np.ndarray
    """(4, 4) object pose in the TCP frame while held."""
    tolerance_m: float = 0.001
    """Penetration of the carried object up to this is accepted (resting contact), metres."""
    support: str | None = None
    """Body the object is set down on: contact with it is the goal, so only deep penetration counts."""
    support_tolerance_m: float = 0.008
    """Penetration into the support accepted while setting down (perception error), metres."""


def _body_ids(model: mujoco.MjModel, names: Sequence[str], *, required: bool) -> set[int]:
    ids = set()
    for n in names:
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n)
        if b < 0:
            if required:
                raise ConfigError(f"body {n!r} not in the scene model")
            continue
        ids.add(b)
    return ids


def _resting_depths(model: mujoco.MjModel, data: mujoco.MjData, body: int) -> dict[int, float]:
    """Per other geom, the deepest penetration (m) of ``body`` in the state ``data`` as it stands."""
    mujoco.mj_forward(model, data)
    out: dict[int, float] = {}
    for c in data.contact[: data.ncon]:
        b1, b2 = int(model.geom_bodyid[c.geom1]), int(model.geom_bodyid[c.geom2])
        if body in (b1, b2) and c.dist < 0.0:
            og = int(c.geom2 if b1 == body else c.geom1)
            out[og] = max(out.get(og, 0.0), float(-c.dist))
    return out


class MjSceneCollisionModel:
    """Contacts in a compiled MuJoCo scene at every sample, objects where ``base_data`` has them.

    The robot (``ROBOT_BODIES``) against the table and every object body not in ``ignore_bodies``;
    a ``carried`` object posed from FK of q while the jaws are closed. Objects do not move with the
    arm here. The clearance figure is sampled every ``CLEARANCE_STRIDE``-th sample (distance queries
    are costly); contacts are looked for at every sample.
    """

    CLEARANCE_STRIDE = 10

    def __init__(self, scene: MjScene, *, ignore_bodies: Sequence[str] = (), base_data: mujoco.MjData | None = None,
                 carried: CarriedObject | None = None) -> None:
        self.scene = scene
        model = scene.model
        self.robot = _body_ids(model, ROBOT_BODIES, required=True)
        self.ignored = _body_ids(model, ignore_bodies, required=True)
        self.carried = carried
        self.held = next(iter(_body_ids(model, [carried.body], required=True))) if carried else None
        self.support = (next(iter(_body_ids(model, [carried.support], required=True)))
                        if carried is not None and carried.support else None)
        self.base_data = base_data
        static_robot = _body_ids(model, ("base", "fr3_link0"), required=False)
        self.env = [g for g in range(model.ngeom)
                    if int(model.geom_bodyid[g]) not in self.robot | self.ignored | static_robot
                    and (model.geom_contype[g] or model.geom_conaffinity[g])]
        self.robot_geoms = [g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in self.robot
                            and (model.geom_contype[g] or model.geom_conaffinity[g])]

    def check(self, kin: Fr3Kinematics, traj: JointTrajectory) -> CollisionReport:
        model, scene = self.scene.model, self.scene
        held, carried = self.held, self.carried
        held_adr = int(model.jnt_qposadr[model.body_jntadr[held]]) if held is not None else None
        n = len(traj.times)
        closed = traj.gripper < 0.5 * float(np.max(traj.gripper)) if carried else np.zeros(n, bool)
        scratch = mujoco.MjData(model)
        if self.base_data is not None:
            scratch.qpos[:] = self.base_data.qpos
        scratch.qvel[:] = 0.0
        resting = _resting_depths(model, scratch, held) if held is not None and self.base_data is not None else {}
        env_set = set(self.env)
        contacts: dict[tuple, Contact] = {}
        fromto = np.zeros(6)
        min_clear = QUERY_MARGIN_M * 10.0
        for k in range(n):
            scratch.qpos[scene.arm_qpos_adr] = traj.q[k]
            scratch.qpos[scene.finger_qpos_adr] = traj.gripper[k]
            holding = carried is not None and held_adr is not None and bool(closed[k])
            if carried is not None and held_adr is not None and holding:
                T_obj = kin.fk(traj.q[k]) @ carried.T_tcp_obj
                quat = np.zeros(4)
                mujoco.mju_mat2Quat(quat, T_obj[:3, :3].reshape(-1))
                scratch.qpos[held_adr:held_adr + 3] = T_obj[:3, 3]
                scratch.qpos[held_adr + 3:held_adr + 7] = quat
            elif held_adr is not None and self.base_data is not None:
                scratch.qpos[held_adr:held_adr + 7] = self.base_data.qpos[held_adr:held_adr + 7]
            mujoco.mj_forward(model, scratch)
            t = float(traj.times[k])
            for c in scratch.contact[: scratch.ncon]:
                b1, b2 = int(model.geom_bodyid[c.geom1]), int(model.geom_bodyid[c.geom2])
                if holding and carried is not None and held in (b1, b2):
                    other_b = b2 if b1 == held else b1
                    tol = carried.support_tolerance_m if other_b == self.support else carried.tolerance_m
                    og = int(c.geom2 if b1 == held else c.geom1)
                    tol += resting.get(og, 0.0)  # what it already pressed into where it rested
                    if other_b in self.robot or -c.dist <= tol:
                        continue
                    other = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, og) or model.body(other_b).name
                    contacts.setdefault(("held", og), Contact(
                        sample=k, time_s=t, part=f"carried {carried.body}", other=other,
                        depth_m=float(-c.dist), allowed_m=float(tol)))
                    continue
                if (b1 in self.robot) == (b2 in self.robot):
                    continue
                rb, eb = (b1, b2) if b1 in self.robot else (b2, b1)
                eg = int(c.geom2 if b1 in self.robot else c.geom1)
                if eb in self.ignored or eg not in env_set:
                    continue
                other = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, eg) or model.body(eb).name
                contacts.setdefault((rb, eg), Contact(sample=k, time_s=t, part=model.body(rb).name, other=other,
                                                      depth_m=max(0.0, float(-c.dist)), allowed_m=0.0))
            if k % self.CLEARANCE_STRIDE == 0 or k == n - 1:
                for rg in self.robot_geoms:
                    for eg in self.env:
                        d = mujoco.mj_geomDistance(model, scratch, rg, eg, min_clear, fromto)
                        min_clear = min(min_clear, float(d))
        return CollisionReport(contacts=tuple(contacts.values()), min_clearance_m=min_clear, samples_checked=n)


__all__ = [
    "ROBOT_BODIES", "CarriedObject", "CollisionModel", "CollisionReport", "Contact", "ConvexPart", "HeldObject",
    "MjScene", "MjSceneCollisionModel", "PerceivedCollisionModel", "RobotGeometry",
]
