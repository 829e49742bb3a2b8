"""Building blocks of the simulated video model's motion scripts: poses, scene geometry, hand poses.

A script (``sim.action_scripts``) turns a resolved action into a ``Motion``: per frame,
the pose of every object that moves, drawer openings, the hand's pose, grip and finger
shape. This module holds what scripts share: pose helpers (rotations through
Pinocchio's exp/log maps), ``SceneQuery`` (object poses, the surface under a point,
the height an object rests at, found with rays), the hand poses of a side grasp, a bar
wrap and a one-finger poke, the hand's reach-hold-leave track and the track-level
failure modes (teleport, large rotation).

Phase frames (``Motion.frames``): 0 is the observation (no hand); the hand reaches
until ``reach_end``, closes until ``grasp_end`` (contact onset), moves the object until
``place``, lets go until ``release_end`` and then leaves.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
import pinocchio as pin

from novaplan_core.errors import ConfigError
from novaplan_core.sim.hand import FINGERS, FINGERTIP_IDS, hand_joints_local, palm_capsules
from novaplan_core.sim.props import PART_GRASP_FACE, WateringCan
from novaplan_core.sim.scene import BLOCK_SIZE, SceneModel

TIP_RADIUS_M = 0.0085
"""Finger radius at the tip of the simulated hand (scale 1), metres."""
SIDE_GRIP = 1.0
"""Grip of a hand wrapping a block or part across two side faces (the legacy grasp)."""
BAR_GRIP = 1.2
"""Grip of a hand wrapped round a bar handle (drawer, watering can)."""
BAR_IN_HAND = np.array([0.075, 0.0, 0.028])
"""Where a bar's axis runs through the hand at BAR_GRIP, hand frame at scale 1, metres: inside
the loop of palm and curled fingers (about 1.2 cm from every finger surface)."""
POKE_CURL = 1.1
"""Grip of the fingers that do not poke."""
OPEN_GRIP = 0.15
"""Grip of the relaxed, approaching hand (as in the block pick-and-place)."""
HAND_ENTRY_OFFSET_M = (0.05, 0.45, 0.45)
"""Where the hand enters from and leaves to, relative to where it acts (world, metres): up and to
image right, as in the block pick-and-place."""
SIDE_APPROACH_M = 0.09
"""A side grasp's hand comes down onto the object from this high above, metres."""
CAN_APPROACH_M = (-0.08, 0.05)
"""A hand reaching for the can's handle comes from this far behind it (can frame) and above, metres."""
POKE_PITCH_DEG = (10.0, 75.0, 2.5)
"""A poking finger tilts down from the push direction by the least angle in this range (start, end,
step; degrees) that keeps the rest of the hand above the support."""
POKE_FLOOR_CLEARANCE_M = 0.003
"""Least gap between the non-poking part of the hand and the support surface, metres."""
SPIN_RATE_DEG = (50.0, 70.0)
"""Per-frame turn of a large-rotation flaw, degrees."""
TELEPORT_SKIP = 0.35
"""A teleporting object skips this fraction of its motion in one frame (as in the block pick-and-place)."""
SPIN_DEG = 90.0
"""Turn of a large-rotation flaw about the vertical, degrees."""
TELEPORT_JUMP_M = (0.06, 0.09)
"""Extra jump of a teleporting object when its own path is too short to jump 6 cm, metres."""
REST_GRID_M = 0.004
"""Spacing of the rays that find what an object rests on, metres (finer than a 6 mm container wall)."""
REST_GRID_MAX = 48
"""At most this many rays along each side of an object's footprint."""


# ---------------------------------------------------------------- poses


def quat_of(R: np.ndarray) -> np.ndarray:
    """wxyz quaternion of a rotation matrix."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).reshape(-1))
    return q


def mat_of(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a wxyz quaternion."""
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(q, dtype=float) / np.linalg.norm(q))
    return R.reshape(3, 3)


def pose_T(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def pose7(T: np.ndarray) -> np.ndarray:
    """(7,) position + wxyz quaternion of a (4, 4) pose."""
    return np.concatenate([T[:3, 3], quat_of(T[:3, :3])])


def rot(axis, angle: float) -> np.ndarray:
    """Rotation by ``angle`` radians about a unit ``axis``."""
    return pin.exp3(np.asarray(axis, dtype=float) * angle)


def slerp_R(R0: np.ndarray, R1: np.ndarray, s: float) -> np.ndarray:
    return R0 @ pin.exp3(s * pin.log3(R0.T @ R1))


def yaw_of(R: np.ndarray) -> float:
    return float(np.arctan2(R[1, 0], R[0, 0]))


def tilt_deg(R: np.ndarray) -> float:
    """Angle between the body's z axis and world up, degrees."""
    return float(np.degrees(np.arccos(np.clip(R[2, 2], -1.0, 1.0))))


def min_jerk(s: float) -> float:
    s = float(np.clip(s, 0.0, 1.0))
    return s**3 * (10 - 15 * s + 6 * s**2)


def along(path: np.ndarray, a: float) -> np.ndarray:
    """Point at arc-length fraction ``a`` in [0, 1] of a (N, 3) polyline."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    total = float(seg.sum())
    if total < 1e-12:
        return path[0].copy()
    d = float(np.clip(a, 0.0, 1.0)) * total
    for i, L in enumerate(seg):
        if d <= L or i == len(seg) - 1:
            return path[i] + (path[i + 1] - path[i]) * (d / L if L > 1e-12 else 0.0)
        d -= L
    return path[-1].copy()


def trapezoid(s: float, ramp: float = 0.3) -> float:
    """Progress in [0, 1] under a trapezoidal speed profile (peak speed 1 / (1 - ramp) of the mean)."""
    s = float(np.clip(s, 0.0, 1.0))
    v = 1.0 / (1.0 - ramp)
    if s < ramp:
        return 0.5 * v * s * s / ramp
    if s > 1.0 - ramp:
        return 1.0 - 0.5 * v * (1.0 - s) ** 2 / ramp
    return 0.5 * v * ramp + v * (s - ramp)


def lerp(a, b, s: float) -> np.ndarray:
    return np.asarray(a) + (np.asarray(b) - np.asarray(a)) * min_jerk(s)


def wrap(a: float) -> float:
    return float(np.arctan2(np.sin(a), np.cos(a)))


# ---------------------------------------------------------------- scene queries


class SceneQuery:
    """Geometry questions about one kinematic state: poses, surfaces below a point, rest heights."""

    def __init__(self, scene: SceneModel, data: mujoco.MjData):
        self.scene = scene
        self.model = scene.model
        self.data = data
        robot = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "gripper")
        root = self.model.body_rootid[robot]
        self._robot = {b for b in range(self.model.nbody) if self.model.body_rootid[b] == root}
        self._corners: dict[int, np.ndarray] = {}

    def body(self, name: str) -> int:
        if name not in self.scene.object_body_ids:
            raise ConfigError(f"unknown object {name!r}; objects: {sorted(self.scene.object_body_ids)}")
        return self.scene.object_body_ids[name]

    def pose(self, name: str) -> np.ndarray:
        """(4, 4) world pose of an object's body in this state."""
        b = self.body(name)
        return pose_T(self.data.xpos[b].copy(), self.data.xmat[b].reshape(3, 3).copy())

    def geoms(self, body: int) -> np.ndarray:
        return np.nonzero(self.model.geom_bodyid == body)[0]

    def corners_local(self, name: str) -> np.ndarray:
        """(N, 3) corners of the local bounding boxes of the body's geoms, body frame, metres."""
        b = self.body(name)
        if b not in self._corners:
            pts = []
            signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
            for g in self.geoms(b):
                c, h = self.model.geom_aabb[g, :3], self.model.geom_aabb[g, 3:]
                Rg = mat_of(self.model.geom_quat[g])
                pts.append((c + signs * h) @ Rg.T + self.model.geom_pos[g])
            self._corners[b] = np.concatenate(pts)
        return self._corners[b]

    def surface_below(self, xy, z_from: float, skip: set[int]) -> float:
        """Height of the first colliding surface straight below (x, y, z_from), metres (-1 if none).

        The robot, visual-only geoms and the bodies in ``skip`` are looked through.
        """
        pnt = np.array([xy[0], xy[1], z_from], dtype=float)
        down = np.array([0.0, 0.0, -1.0])
        gid = np.array([-1], dtype=np.int32)
        for _ in range(64):
            dist = mujoco.mj_ray(self.model, self.data, pnt, down, None, 1, -1, gid)
            if gid[0] < 0 or dist < 0:
                return -1.0
            g = int(gid[0])
            b = int(self.model.geom_bodyid[g])
            z = pnt[2] - dist
            if (b in skip or b in self._robot
                    or (self.model.geom_contype[g] == 0 and self.model.geom_conaffinity[g] == 0)):
                pnt[2] = z - 1e-4
                continue
            return float(z)
        return -1.0

    def rest_z(self, name: str, xy, R: np.ndarray, skip: set[int] | None = None, z_from: float = 1.5) -> float:
        """z of the body origin that puts the object (at rotation ``R``, origin above ``xy``) on what is below.

        On a grid (REST_GRID_M apart) over the object's footprint, a ray up from below finds the
        object's underside and a ray down the surface under it; the object rests where the
        highest surface meets its underside, so thin walls and gaps (a U's slot, an arch's legs)
        count.
        """
        sk = {self.body(name)} | (skip or set())
        b = self.body(name)
        geoms = [(R @ mat_of(self.model.geom_quat[g]), R @ self.model.geom_pos[g], int(g)) for g in self.geoms(b)]
        c = self.corners_local(name) @ R.T
        lo, hi = c[:, :2].min(axis=0), c[:, :2].max(axis=0)
        n = np.clip(np.ceil((hi - lo) / REST_GRID_M).astype(int) + 1, 2, REST_GRID_MAX)
        up = np.array([0.0, 0.0, 1.0])
        best = -np.inf
        for gx in np.linspace(lo[0], hi[0], n[0]):
            for gy in np.linspace(lo[1], hi[1], n[1]):
                start = np.array([gx, gy, -1.0])
                under = np.inf
                for Rg, pg, g in geoms:
                    d = mujoco.mju_rayGeom(pg, Rg.reshape(-1), self.model.geom_size[g], start, up,
                                           int(self.model.geom_type[g]))
                    if d >= 0:
                        under = min(under, d)
                if not np.isfinite(under):
                    continue
                h = self.surface_below((xy[0] + gx, xy[1] + gy), z_from, sk)
                best = max(best, h - (under - 1.0))
        return float(best)

    def highest_under_path(self, name: str, a, b, R: np.ndarray, skip: set[int]) -> float:
        """Highest obstacle top below the object's footprint swept from xy ``a`` to ``b``, metres."""
        sk = {self.body(name)} | skip
        c = self.corners_local(name) @ R.T
        top = 0.0
        for s in np.linspace(0.0, 1.0, 9):
            q = np.asarray(a) + (np.asarray(b) - np.asarray(a)) * s
            for p in c[::2]:
                top = max(top, self.surface_below((q[0] + p[0], q[1] + p[1]), 1.5, sk))
        return top

    def ray_to_object(self, name: str, T_obj: np.ndarray, origin, direction) -> float:
        """Distance along a ray to the surface of one object at pose ``T_obj`` (inf if missed)."""
        best = np.inf
        for g in self.geoms(self.body(name)):
            Rg = T_obj[:3, :3] @ mat_of(self.model.geom_quat[g])
            pg = T_obj[:3, :3] @ self.model.geom_pos[g] + T_obj[:3, 3]
            d = mujoco.mju_rayGeom(pg, Rg.reshape(-1), self.model.geom_size[g], np.asarray(origin, float),
                                   np.asarray(direction, float), int(self.model.geom_type[g]))
            if d >= 0:
                best = min(best, d)
        return float(best)

    def movable(self) -> list[str]:
        return list(self.scene.free_qpos_adr)


# ---------------------------------------------------------------- hand poses


def anchor_local(grip: float) -> np.ndarray:
    """Mean of the four finger tips at ``grip``, hand frame at scale 1 (the side-grasp anchor)."""
    J = hand_joints_local(grip)
    return J[[FINGERTIP_IDS[f] for f in ("index", "middle", "ring", "pinky")]].mean(axis=0)


def hand_frame(x_dir, z_dir) -> np.ndarray:
    """Rotation with hand x (wrist to fingers) along ``x_dir`` and palm normal z as near ``z_dir`` as possible."""
    x = np.asarray(x_dir, float) / np.linalg.norm(x_dir)
    z = np.asarray(z_dir, float) - np.dot(z_dir, x) * x
    z /= np.linalg.norm(z)
    return np.stack([x, np.cross(z, x), z], axis=1)


def side_grasp_hand(anchor_w: np.ndarray, R: np.ndarray, scale: float, grip: float = SIDE_GRIP) -> np.ndarray:
    """T_world_hand with the closed finger tips' mean at ``anchor_w``."""
    return pose_T(anchor_w - R @ (anchor_local(grip) * scale), R)


def bar_grasp_hand(bar_point_w: np.ndarray, R: np.ndarray, scale: float) -> np.ndarray:
    """T_world_hand with a bar (along the hand's y) running through the closed hand at ``bar_point_w``."""
    return pose_T(bar_point_w - R @ (BAR_IN_HAND * scale), R)


@dataclass(frozen=True)
class Grasp:
    T_obj_hand: np.ndarray
    """(4, 4) hand pose in the object's frame while held."""
    grip: float
    approach_w: np.ndarray
    """(3,) offset of the pre-grasp hand position from the grasp, world, metres."""


def grasp_free_object(q: SceneQuery, name: str, T_obj: np.ndarray, scale: float, face_height: float = 0.010) -> Grasp:
    """How the hand holds a movable object: blocks and parts across a side face, the can by its handle.

    At yaw 0 the fingers of a side grasp point to world -y, wrapping the face the camera sees edge
    on; of the faces a shape offers, the one keeping the fingers nearest world -y is used.
    """
    kind = q.scene.object_kinds[name]
    R = T_obj[:3, :3]
    if kind == "can":
        can = q.scene.props[name]
        if not isinstance(can, WateringCan):
            raise ConfigError(f"{name!r} is a {type(can).__name__}, not a WateringCan")
        bar = np.array([can.HANDLE_X, 0.0, 0.5 * sum(can.HANDLE_Z)])
        # palm outside the bar facing the body, thumb up, bar along the hand's y
        Rh = R @ np.stack([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], axis=1)
        T_wh = bar_grasp_hand(T_obj[:3, :3] @ bar + T_obj[:3, 3], Rh, scale)
        return Grasp(np.linalg.inv(T_obj) @ T_wh, BAR_GRIP,
                     R @ np.array([CAN_APPROACH_M[0], 0.0, 0.0]) + [0.0, 0.0, CAN_APPROACH_M[1]])
    if kind == "block":
        faces = [(np.array([np.cos(a), np.sin(a), 0.0]) * BLOCK_SIZE / 2 + [0, 0, face_height],
                  np.array([np.cos(a), np.sin(a), 0.0])) for a in np.arange(4) * np.pi / 2]
    elif kind in PART_GRASP_FACE:
        fp, _ = PART_GRASP_FACE[kind]
        faces = [(np.array(fp), np.array([0.0, -1.0, 0.0]))]
        if kind in ("bar", "arch"):
            faces.append((np.array([fp[0], -fp[1], fp[2]]), np.array([0.0, 1.0, 0.0])))
    else:
        raise ConfigError(f"{name!r} ({kind}) cannot be carried by the simulated hand")
    face, n = max(faces, key=lambda f: float(-(R @ f[1])[1]))
    n_w = R @ n
    anchor = T_obj[:3, :3] @ face + T_obj[:3, 3] + n_w * TIP_RADIUS_M * scale
    Rh = hand_frame(n_w, -R[:, 2])
    T_wh = side_grasp_hand(anchor, Rh, scale)
    return Grasp(np.linalg.inv(T_obj) @ T_wh, SIDE_GRIP, np.array([0.0, 0.0, SIDE_APPROACH_M]))


def poke_hand(finger: str, push_w: np.ndarray, tip_w: np.ndarray, scale: float, floor_z: float
              ) -> tuple[np.ndarray, dict[str, float]]:
    """T_world_hand and finger grips of a hand poking with ``finger`` at ``tip_w`` along ``push_w``.

    The poking finger is straight, the others curled; the finger points along the push
    direction tilted down by the least angle in POKE_PITCH_DEG that keeps the rest of the hand
    above ``floor_z``, and the palm faces as near down as that allows.
    """
    if finger not in FINGERS:
        raise ConfigError(f"unknown finger {finger!r}; known: {list(FINGERS)}")
    grips = {f: (0.0 if f == finger else POKE_CURL) for f in FINGERS}
    J = hand_joints_local(POKE_CURL, scale, grips)
    tip = FINGERTIP_IDS[finger]
    v = J[tip] - J[tip - 1]
    v /= np.linalg.norm(v)
    z_loc = np.array([0.0, 0.0, 1.0])
    e2 = z_loc - np.dot(z_loc, v) * v
    e2 /= np.linalg.norm(e2)
    E = np.stack([v, e2, np.cross(v, e2)], axis=1)
    u = np.append(np.asarray(push_w[:2], float), 0.0)
    u /= np.linalg.norm(u)
    others = [i for i in range(21) if not (tip - 3 <= i <= tip)]
    radii = np.array([r for _, _, r in palm_capsules(J, scale)])
    best = None
    lo, hi, step = POKE_PITCH_DEG
    for beta in np.radians(np.arange(lo, hi + 1e-9, step)):
        w = np.cos(beta) * u - np.sin(beta) * np.array([0.0, 0.0, 1.0])
        f2 = np.array([0.0, 0.0, -1.0]) - np.dot([0.0, 0.0, -1.0], w) * w
        f2 /= np.linalg.norm(f2)
        F = np.stack([w, f2, np.cross(w, f2)], axis=1)
        R = F @ E.T
        p = tip_w - R @ J[tip]
        Jw = J @ R.T + p
        best = pose_T(p, R)  # the steepest tilt if none clears the support
        if float(Jw[others, 2].min()) - float(radii.max()) >= floor_z + POKE_FLOOR_CLEARANCE_M:
            break
    if best is None:
        raise ConfigError(f"no push tilt to try between {lo} and {hi} degrees (step {step})")
    return best, grips


# ---------------------------------------------------------------- motions


@dataclass
class Motion:
    """Per-frame script of one rollout."""

    moved: str
    """The object the hand acts on."""
    poses: dict[str, np.ndarray]
    """Object name -> (T, 7) world pose (position, quat wxyz) of every free object that moves."""
    openings: dict[str, np.ndarray]
    """Drawer name -> (T,) opening, metres."""
    T_world_hand: np.ndarray
    """(T, 4, 4) hand pose (frames where ``hand_visible`` is False are ignored)."""
    grip: np.ndarray
    """(T,) hand grip."""
    hand_visible: np.ndarray
    frames: dict[str, int]
    finger_grips: dict[str, float] | None = None
    contact_finger: str | None = None
    info: dict = field(default_factory=dict)
    """Extra ground truth for the sidecar."""


@dataclass
class Ctx:
    """What every script needs."""

    q: SceneQuery
    rng: np.random.Generator
    T: int
    scale: float
    flaw: str | None
    dropped: list[str] = field(default_factory=list)
    """Flaws that did not apply to the action (the rollout is clean instead)."""

    def drop_flaw(self) -> None:
        if self.flaw is not None:
            self.dropped.append(self.flaw)
        self.flaw = None


def timing(ctx: Ctx, reach: int = 8, place: int = 31) -> dict[str, int]:
    """Phase frames at 41 frames scaled to ``ctx.T``, with a frame of jitter."""
    f = ctx.T / 41.0
    reach_end = int(round((reach + ctx.rng.integers(-1, 2)) * f))
    grasp_end = reach_end + max(2, int(round(2 * f)))
    place_k = max(grasp_end + 4, int(round((place + ctx.rng.integers(-2, 2)) * f)))
    release_end = min(ctx.T - 3, place_k + max(2, int(round(2 * f))))
    return {"reach_end": reach_end, "grasp_end": grasp_end, "place": place_k, "release_end": release_end}


def hand_track(ctx: Ctx, frames: dict[str, int], contact: np.ndarray, approach: np.ndarray, retreat: np.ndarray,
               grip_closed: float, grip_open: float = OPEN_GRIP, start_offset=HAND_ENTRY_OFFSET_M
               ) -> tuple[np.ndarray, np.ndarray]:
    """Hand poses and grips: reach the contact pose from above/aside, hold it, let go, leave.

    Args:
        contact: (T, 4, 4) hand pose while in contact (used from reach_end to release_end).
        approach: (3,) pre-contact offset from the first contact pose, world, metres.
        retreat: (3,) first move after letting go, world, metres.
    """
    T = ctx.T
    fr = frames
    Ts = np.repeat(np.eye(4)[None], T, axis=0)
    grips = np.full(T, grip_open)
    c0 = contact[fr["reach_end"]]
    c1 = contact[fr["release_end"]]
    start = c0[:3, 3] + np.asarray(start_offset)
    pre = c0[:3, 3] + approach
    back = c1[:3, 3] + retreat
    exit_ = c1[:3, 3] + np.asarray(start_offset)
    for k in range(1, T):
        if k <= fr["reach_end"]:
            s = k / max(1, fr["reach_end"])
            p = lerp(start, pre, s / 0.7) if s < 0.7 else lerp(pre, c0[:3, 3], (s - 0.7) / 0.3)
            Ts[k] = pose_T(p, c0[:3, :3])
        elif k <= fr["release_end"]:
            Ts[k] = contact[k]
            if k <= fr["grasp_end"]:
                grips[k] = grip_open + (grip_closed - grip_open) * (k - fr["reach_end"]) / max(
                    1, fr["grasp_end"] - fr["reach_end"])
            elif k <= fr["place"]:
                grips[k] = grip_closed
            else:
                grips[k] = grip_closed + (grip_open - grip_closed) * (k - fr["place"]) / max(
                    1, fr["release_end"] - fr["place"])
        else:
            s = (k - fr["release_end"]) / max(1, T - 1 - fr["release_end"])
            p = lerp(c1[:3, 3], back, s / 0.4) if s < 0.4 else lerp(back, exit_, (s - 0.4) / 0.6)
            Ts[k] = pose_T(p, c1[:3, :3])
    return Ts, grips


def _contact_progress(fr: dict[str, int], k: int) -> float:
    return (k - fr["grasp_end"]) / max(1, fr["place"] - fr["grasp_end"])


def apply_track_flaws(ctx: Ctx, track: np.ndarray, fr: dict[str, int], allow_rotation: bool = True) -> dict:
    """Teleport and large rotation on an object's (T, 4, 4) track, in place; returns their labels."""
    info: dict = {}
    g, pl = fr["grasp_end"], fr["place"]
    if ctx.flaw == "teleport":
        t_jump = int(ctx.rng.integers(g + 2, max(g + 3, pl - 2)))
        jump = max(3, int(round(TELEPORT_SKIP * (pl - g))))
        src = [min(pl, k + jump) for k in range(ctx.T)]
        new = track.copy()
        for k in range(t_jump, ctx.T):
            new[k] = track[src[k]] if k <= pl else track[k]
        step = float(np.linalg.norm(new[t_jump, :3, 3] - new[t_jump - 1, :3, 3]))
        if step < TELEPORT_JUMP_M[0]:
            d = track[pl, :3, 3] - track[g, :3, 3]
            d[2] = 0.0
            ang = np.arctan2(d[1], d[0]) if np.linalg.norm(d) > 1e-6 else ctx.rng.uniform(0, 2 * np.pi)
            extra = ctx.rng.uniform(*TELEPORT_JUMP_M)
            off = np.array([np.cos(ang), np.sin(ang), 0.0]) * extra
            for k in range(t_jump, ctx.T):
                new[k, :3, 3] = new[k, :3, 3] + off
        track[:] = new
        info["teleport_frame"] = t_jump
    elif ctx.flaw == "large_rotation":
        if not allow_rotation:
            ctx.drop_flaw()
            return info
        spin = np.radians(SPIN_DEG) * float(ctx.rng.choice([-1, 1]))
        rate = np.radians(ctx.rng.uniform(*SPIN_RATE_DEG))
        n = int(np.ceil(abs(spin) / rate))
        k0 = int(round(0.5 * (g + pl) - n / 2))
        for k in range(k0 + 1, ctx.T):
            a = float(np.sign(spin)) * min(abs(spin), (k - k0) * rate)
            Rz = rot([0, 0, 1], a)
            track[k, :3, :3] = Rz @ track[k, :3, :3]
        info["spin_deg"] = float(np.degrees(spin))
    return info


__all__ = [
    "BAR_GRIP", "TIP_RADIUS_M", "Ctx", "Grasp", "Motion", "SceneQuery", "apply_track_flaws", "grasp_free_object",
    "hand_track", "poke_hand", "pose7", "tilt_deg", "timing", "yaw_of",
]
