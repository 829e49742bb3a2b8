"""Motion scripts of the simulated video model: carry, insert, drawer, pour, poke.

Each script turns a resolved action into a ``Motion`` (per-frame object poses, drawer
openings, hand pose, grip and finger shape). Objects move kinematically with the hand
but end resting on what is under them (table, block, container or drawer floor, slot
bottom, cabinet top): rest heights come from ``SceneQuery.rest_z``. Failure modes that
change the motion itself (no motion, incomplete, wrong direction or placement,
teleport, large rotation) are applied here; a mode that does not fit an action (a
drawer cannot be misplaced) is dropped and the rollout stays clean
(``Ctx.dropped``). Wrong-object and the rendering-level modes live in ``video_model``.

Phase frames (``Motion.frames``): 0 is the observation (no hand); the hand reaches
until ``reach_end``, closes until ``grasp_end`` (contact onset), moves the object until
``place``, lets go until ``release_end`` and then leaves.
"""

from __future__ import annotations

from typing import Any, TypeVar

import mujoco
import numpy as np

from novaplan_core.errors import ConfigError
from novaplan_core.geometry.rotations import wrap_period
from novaplan_core.sim.imagined_motion import (
    BAR_GRIP,
    HAND_ENTRY_OFFSET_M,
    OPEN_GRIP,
    POKE_CURL,
    TELEPORT_JUMP_M,
    TIP_RADIUS_M,
    Ctx,
    Motion,
    SceneQuery,
    _contact_progress,
    along,
    apply_track_flaws,
    bar_grasp_hand,
    grasp_free_object,
    hand_track,
    lerp,
    min_jerk,
    poke_hand,
    pose7,
    pose_T,
    rot,
    slerp_R,
    tilt_deg,
    timing,
    trapezoid,
    wrap,
    yaw_of,
)
from novaplan_core.sim.props import DrawerUnit, FmbBase, PlantPot, SlotBase, WateringCan
from novaplan_core.sim.scene import BLOCK_SIZE

LIFT_RANGE_M = (0.06, 0.11)
"""How high a carried object is lifted above the higher of start and goal, metres."""
PLACE_NOISE_M = 0.003
"""Standard deviation of the placement error (x and y) of a clean carry, metres."""
INSERT_ABOVE_M = 0.03
"""An inserted object descends straight down over this height plus the insertion depth, metres."""
TILT_RANGE_DEG = (60.0, 100.0)
"""Tilt of the watering can while pouring, degrees."""
TILT_FRAMES = 3
"""Frames the can takes to tilt (and to tilt back), at 41 frames: 20-33 degrees per frame."""
POUR_CLEARANCE_M = 0.015
"""Least height of any part of the tilted can above what is under it (the plant's top, the pot's rim), metres."""
POUR_PIVOT = (-0.03, 0.0, 0.075)
"""Point of the can (body frame, metres) the tilt turns about: near its centre, so the hand at the
handle rises as the spout goes down."""
POUR_AIM_M = 0.045
"""The spout tip ends over the pot this far from its centre toward the can (between plant and rim), metres."""
POKE_SPEED_M = 0.004
"""Push speed of a poke, metres per frame (at 41 frames)."""
POKE_PUSH_FRAMES = (6, 18)
"""Least and most frames of a poke's push (at 41 frames)."""
POKE_REACH_FRAMES = 10
"""Frames a poking hand takes to reach the object (at 41 frames, +-1)."""
POKE_APPROACH_M = 0.08
"""The fingertip comes in along the push line over this last stretch, at contact height, metres."""
POKE_RETREAT_M = 0.06
"""After the push the finger backs off along the push line by this much (and 2 cm up), metres."""
POKE_HEIGHT_FRACTION = 0.35
"""The fingertip touches the object at this fraction of its height above its support."""
POKE_TIP_CLEARANCE_M = 0.004
"""Least gap between the poking fingertip and the support surface, metres."""
POKE_MISS_DEG = (35.0, 60.0)
"""A wrong_placement poke pushes this far off the commanded direction, degrees."""
INCOMPLETE_FRACTION = (0.3, 0.5)
"""Fraction of its motion an incomplete drawer pull or poke performs."""
WRONG_PLACEMENT_M = (0.04, 0.08)
"""A wrong_placement carry ends this far from its goal, metres (as in the block pick-and-place)."""
WRONG_DIRECTION_FRACTION = 0.6
"""A wrong_direction carry goes this fraction of the start-goal distance away from the goal."""
WRONG_DIRECTION_CLIP = ((0.3, -0.3), (0.7, 0.3))
"""Table region ((x_min, y_min), (x_max, y_max)) a wrong_direction carry is kept in, metres."""
PATH_CLEARANCE_M = 0.02
"""A carried object passes at least this high over whatever lies under its path, metres."""
BULGE_STD_M = 0.02
"""Standard deviation of a carry's sideways arc at mid-transfer, metres."""
GRASP_HEIGHT_M = 0.010
"""Height of a side grasp's finger tips above a block's centre, metres (upper half, less occlusion)."""
INSERT_GRASP_HEIGHT_M = 0.016
"""The same for an insertion: higher, so the fingers stay above the slot's rim when seated, metres."""
RETREAT_UP_M = 0.06
"""After letting go the hand first rises by this much, metres."""
DRAWER_APPROACH_M = (0.08, 0.04)
"""A hand reaching for a drawer handle comes from this far out along the axis and up, metres."""
DRAWER_RETREAT_M = (0.05, 0.05)
"""After letting go of a handle the hand backs out and up by these, metres."""
POUR_FRAMES = {"reach": 7, "place": 37, "carry": 9}
"""Pour timing at 41 frames: reach end, set-down frame, and frames of the carry there and of the
carry back each (the tilts, TILT_FRAMES each, and the hold fill the rest)."""
POUR_LIFT_M = 0.03
"""The can first rises straight up by this much before it swings toward the pot, metres."""
POUR_HEIGHT_JITTER_M = 0.02
"""Random extra height of the pouring pose above the least safe one, metres."""
POUR_WOBBLE_DEG = 4.0
"""The tilt swells by up to this much while pouring, degrees."""
POUR_INCOMPLETE_DEG = (15.0, 30.0)
"""Tilt of an incomplete pour (water never leaves the spout), degrees."""
POUR_MISS_M = (0.12, 0.18)
"""A wrong_placement pour aims this far from the pot, metres (outside its rim)."""
SET_BACK_NOISE_CLIP_M = 0.008
"""The poured can is set back within this of where it stood (x and y), metres."""
U_ARMS_Y_M = 0.01
"""Centre of a U part's two arm tops along its own y, body frame, metres (``PART_BOXES['u']``): where a bar
laid across the U is centred."""
_SYMMETRY_DEG: dict[str, tuple[float, ...]] = {
    "block": (0.0, 90.0, 180.0, 270.0), "bar": (0.0, 180.0), "arch": (0.0, 180.0), "u": (0.0,),
}
"""Turns (degrees) that map each shape onto its own socket footprint."""


def _goal_flaw(ctx: Ctx, p0: np.ndarray, goal_xy: np.ndarray) -> tuple[np.ndarray, bool]:
    """Goal xy after a placement flaw, and whether the goal still counts as the intended one."""
    if ctx.flaw == "wrong_placement":
        ang = ctx.rng.uniform(0, 2 * np.pi)
        return goal_xy + ctx.rng.uniform(*WRONG_PLACEMENT_M) * np.array([np.cos(ang), np.sin(ang)]), False
    if ctx.flaw == "incomplete":
        return 0.5 * (p0[:2] + goal_xy), False
    if ctx.flaw == "wrong_direction":
        if np.linalg.norm(goal_xy - p0[:2]) < 0.03:
            ctx.drop_flaw()
            return goal_xy, True
        away = p0[:2] - WRONG_DIRECTION_FRACTION * (goal_xy - p0[:2])
        return np.clip(away, *WRONG_DIRECTION_CLIP), False
    return goal_xy, True


def script_carry(ctx: Ctx, name: str, T_goal: np.ndarray, *, insert_depth: float = 0.0,
                 noise_m: float = PLACE_NOISE_M, goal_is_rest: bool = True) -> Motion:
    """Pick ``name`` up, carry it and set it down at ``T_goal`` (rotation included).

    ``insert_depth`` > 0 ends with a straight vertical descent of that depth plus INSERT_ABOVE_M
    (an insertion). With ``goal_is_rest`` the goal height is recomputed so the object rests on what
    is below the goal (after any placement flaw or noise).
    """
    q, rng, T = ctx.q, ctx.rng, ctx.T
    T0 = q.pose(name)
    p0, R0 = T0[:3, 3], T0[:3, :3]
    R1 = T_goal[:3, :3]
    skip: set[int] = set()
    goal_xy, intended = _goal_flaw(ctx, p0, T_goal[:2, 3].copy())
    if ctx.flaw is None or intended:
        goal_xy = goal_xy + np.clip(rng.normal(0.0, noise_m, 2), -2.5 * noise_m, 2.5 * noise_m)
    if ctx.flaw in ("wrong_placement", "incomplete", "wrong_direction"):
        insert_depth = 0.0
        R1 = rot([0, 0, 1], yaw_of(R1)) if tilt_deg(R1) > 1.0 else R1
    z1 = q.rest_z(name, goal_xy, R1, skip) if (goal_is_rest or not intended) else float(T_goal[2, 3])
    p1 = np.array([goal_xy[0], goal_xy[1], z1])
    fr = timing(ctx)
    lift = rng.uniform(*LIFT_RANGE_M)
    bulge = rng.normal(0.0, BULGE_STD_M)
    low = min(float((q.corners_local(name) @ R0.T)[:, 2].min()), float((q.corners_local(name) @ R1.T)[:, 2].min()))
    clear = q.highest_under_path(name, p0[:2], p1[:2], R1, skip) - low + PATH_CLEARANCE_M
    z_top = max(max(p0[2], p1[2]) + lift, clear, p1[2] + insert_depth + INSERT_ABOVE_M if insert_depth else 0.0)
    lateral = np.cross([0.0, 0.0, 1.0], np.append(p1[:2] - p0[:2], 0.0))
    if np.linalg.norm(lateral) > 1e-6:
        lateral /= np.linalg.norm(lateral)
    up0 = np.array([p0[0], p0[1], z_top])
    up1 = np.array([p1[0], p1[1], z_top])
    path = np.array([p0, up0, up1, p1])
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    total = max(1e-9, float(seg.sum()))
    a0, a1 = seg[0] / total, (seg[0] + seg[1]) / total  # arc-length fractions where the transfer runs
    track = np.repeat(T0[None], T, axis=0)
    moving = ctx.flaw != "no_motion"
    for k in range(T):
        if not moving or k <= fr["grasp_end"]:
            continue
        if k > fr["place"]:
            track[k] = pose_T(p1, R1)
            continue
        # one trapezoidal speed profile along lift, transfer and (vertical) descent
        a = trapezoid(_contact_progress(fr, k))
        m = float(np.clip((a - a0) / max(1e-9, a1 - a0), 0.0, 1.0))
        p = along(path, a) + bulge * np.sin(np.pi * m) * lateral
        track[k] = pose_T(p, slerp_R(R0, R1, min_jerk(m)))
    info = apply_track_flaws(ctx, track, fr) if moving else {}
    grasp = grasp_free_object(q, name, T0, ctx.scale,
                              face_height=INSERT_GRASP_HEIGHT_M if insert_depth else GRASP_HEIGHT_M)
    contact = track @ grasp.T_obj_hand
    if not moving:
        contact = np.repeat((T0 @ grasp.T_obj_hand)[None], T, axis=0)
    Ts, grips = hand_track(ctx, fr, contact, grasp.approach_w, np.array([0.0, 0.0, RETREAT_UP_M]), grasp.grip)
    if not moving:
        # reach, touch and leave: the grip never closes
        for k in range(fr["reach_end"] + 1, T):
            s = (k - fr["reach_end"]) / max(1, T - 1 - fr["reach_end"])
            Ts[k] = pose_T(lerp(contact[0][:3, 3], contact[0][:3, 3] + HAND_ENTRY_OFFSET_M, s), contact[0][:3, :3])
            grips[k] = OPEN_GRIP
    vis = np.ones(T, dtype=bool)
    vis[0] = False
    info.update({"goal_world": p1.tolist(), "goal_yaw_rad": yaw_of(R1)})
    return Motion(name, {name: np.stack([pose7(t) for t in track])}, {}, Ts, grips, vis, fr, info=info)


def seat_pose(q: SceneQuery, name: str, holder: str, socket: str | None) -> tuple[np.ndarray, float, float]:
    """Seated pose of ``name`` in a slot base or FMB socket, the insertion depth and the clearance per side."""
    prop = q.scene.props[holder]
    kind = q.scene.object_kinds[name]
    T_h = q.pose(holder)
    if isinstance(prop, SlotBase):
        if kind != "block":
            raise ConfigError(f"{holder} takes a 2-inch block, not {name!r} ({kind})")
        c_local = np.array([0.0, 0.0, 0.0])
        depth, clear = prop.slot_depth, (prop.slot_width - BLOCK_SIZE) / 2
    elif isinstance(prop, FmbBase):
        shape = socket or kind
        if shape != kind:
            raise ConfigError(f"the {shape} socket of {holder} does not take {name!r} ({kind})")
        sx, sy = prop.socket_xy(shape)
        c_local = np.array([sx, sy, 0.0])
        depth, clear = prop.recess_depth, prop.clearance
    else:
        raise ConfigError(f"{holder!r} is not a slot base or FMB base")
    c = T_h[:3, :3] @ c_local + T_h[:3, 3]
    yaw_h = yaw_of(T_h[:3, :3])
    yaw_o = yaw_of(q.pose(name)[:3, :3])
    yaws = [yaw_h + np.radians(a) for a in _SYMMETRY_DEG.get(kind, (0.0,))]
    yaw = min(yaws, key=lambda a: abs(wrap(a - yaw_o)))
    yaw = yaw_o + wrap(yaw - yaw_o)
    R = rot([0, 0, 1], yaw)
    z = q.rest_z(name, c[:2], R)
    return pose_T(np.array([c[0], c[1], z]), R), depth, clear


def place_goal(q: SceneQuery, name: str, target: str | None, part: str | None, rng: np.random.Generator
               ) -> tuple[np.ndarray, float]:
    """Where a pick-and-place puts ``name``: on/in ``target`` (or back where it was), and the placement noise."""
    T0 = q.pose(name)
    cube = q.scene.object_kinds.get(name) == "block"
    R0 = level_cube(T0[:3, :3]) if cube else T0[:3, :3]
    yaw0 = yaw_of(R0)
    if target is None:
        return pose_T(T0[:3, 3], rot([0, 0, 1], yaw0) if not cube else R0), PLACE_NOISE_M
    kind = q.scene.object_kinds[target]
    T_t = q.pose(target)
    noise = PLACE_NOISE_M
    xy = T_t[:2, 3].copy()
    yaw = yaw0
    if kind == "cup":
        cup = q.scene.props[target]
        clear = getattr(cup, "clearance", 0.02) / 2
        noise = min(PLACE_NOISE_M, clear / 4)
        # turn onto the container's axes (mod 90 degrees): the placement a tight fit needs
        yt = yaw_of(T_t[:3, :3])
        yaw = yaw0 + wrap_period(yt - yaw0, np.pi / 2)
        yaw += rng.normal(0.0, np.radians(1.0))
    elif kind == "drawer":
        unit = _prop(q, target, DrawerUnit)
        opening = float(q.data.qpos[q.scene.slide_qpos_adr[target]])
        c_loc, _ = unit.interior_local
        exposed = opening - unit.PANEL
        cab = q.pose(target)  # the drawer body (moves with the opening)
        if part == "inside" and exposed > BLOCK_SIZE + 0.02:
            x_loc = unit.depth / 2 - unit.PANEL - exposed / 2
            xy = (cab[:3, :3] @ np.array([x_loc, 0.0, 0.0]) + cab[:3, 3])[:2]
        else:
            cabinet = mujoco.mj_name2id(q.model, mujoco.mjtObj.mjOBJ_BODY, unit.cabinet)
            xy = q.data.xpos[cabinet][:2].copy()
        yaw = yaw0 + rng.normal(0.0, np.radians(3.0))
    elif kind == "u" and q.scene.object_kinds[name] == "bar":
        # across the U's two arms: centred on their tops, the bar's long axis along the U's base
        xy = (T_t[:3, :3] @ np.array([0.0, U_ARMS_Y_M, 0.0]) + T_t[:3, 3])[:2]
        yt = yaw_of(T_t[:3, :3])
        yaw = yaw0 + wrap_period(yt - yaw0, np.pi)
        yaw += rng.normal(0.0, np.radians(1.5))
    elif kind in ("block", "u", "bar", "arch", "can", "slot", "fmb_base", "pot"):
        yaw = yaw0 + rng.normal(0.0, np.radians(3.0))
    # a cube that rolled onto another face is set down on that face (its faces look alike): only the turn
    R = rot([0, 0, 1], yaw - yaw0) @ R0 if cube else rot([0, 0, 1], yaw)
    return pose_T(np.array([xy[0], xy[1], 0.0]), R), noise


def level_cube(R: np.ndarray) -> np.ndarray:
    """``R`` turned by the least rotation that brings the cube face nearest the top flat (a cube's pose
    resting on whichever face is up), world frame."""
    up = R.T @ np.array([0.0, 0.0, 1.0])  # world up in the body frame
    k = int(np.argmax(np.abs(up)))
    axis_world = R[:, k] * np.sign(up[k])  # the body axis nearest world up
    c = np.cross(axis_world, [0.0, 0.0, 1.0])
    s_, cos = float(np.linalg.norm(c)), float(np.clip(axis_world[2], -1.0, 1.0))
    if s_ < 1e-12:
        return R.copy()
    return rot(c / s_, float(np.arctan2(s_, cos))) @ R


P = TypeVar("P")

def _prop(q: Any, name: str, kind: type[P]) -> P:
    """The scene prop called ``name``, checked to be a ``kind``; ConfigError otherwise."""
    prop = q.scene.props.get(name)
    if not isinstance(prop, kind):
        raise ConfigError(f"{name!r} is {type(prop).__name__ if prop is not None else 'not a prop'}; "
                          f"this action needs a {kind.__name__}")
    return prop


def script_drawer(ctx: Ctx, name: str, target_opening: float) -> Motion:
    """Grasp a drawer's handle and slide the drawer to ``target_opening`` (metres) along its axis."""
    q, T = ctx.q, ctx.T
    unit = _prop(q, name, DrawerUnit)
    adr = q.scene.slide_qpos_adr[name]
    o0 = float(q.data.qpos[adr])
    o1 = float(np.clip(target_opening, 0.0, unit.travel))
    if ctx.flaw in ("wrong_placement", "vanish", "large_rotation"):
        ctx.drop_flaw()
    if ctx.flaw == "incomplete":
        o1 = o0 + (o1 - o0) * ctx.rng.uniform(*INCOMPLETE_FRACTION)
    elif ctx.flaw == "wrong_direction":
        o_w = float(np.clip(o0 - (o1 - o0), 0.0, unit.travel))
        if abs(o_w - o0) < 0.01:
            ctx.drop_flaw()
        else:
            o1 = o_w
    T_d0 = q.pose(name)
    ax = T_d0[:3, 0].copy()
    T_cab0 = T_d0.copy()
    T_cab0[:3, 3] -= ax * o0
    fr = timing(ctx)
    moving = ctx.flaw != "no_motion"
    opening = np.full(T, o0)
    for k in range(fr["grasp_end"] + 1, T):
        if moving:
            opening[k] = o0 + (o1 - o0) * min_jerk(_contact_progress(fr, k))
    track = np.repeat(T_cab0[None], T, axis=0)
    track[:, :3, 3] += opening[:, None] * ax
    info: dict = {}
    if ctx.flaw == "teleport":
        g, pl = fr["grasp_end"], fr["place"]
        cand = [k for k in range(g + 1, pl) if abs(o1 - opening[k - 1]) >= TELEPORT_JUMP_M[0] + 0.01]
        if not cand:
            ctx.drop_flaw()
        else:
            t_jump = int(ctx.rng.choice(cand[: max(1, len(cand) // 2)]))
            opening[t_jump:] = o1
            track[:, :3, 3] = T_cab0[:3, 3] + opening[:, None] * ax
            info["teleport_frame"] = t_jump
    # objects inside the drawer ride along
    poses: dict[str, np.ndarray] = {}
    c_loc, h_loc = unit.interior_local
    for other in q.movable():
        T_o = q.pose(other)
        rel = T_d0[:3, :3].T @ (T_o[:3, 3] - T_d0[:3, 3])
        if np.all(np.abs(rel - c_loc) <= h_loc + 1e-3):
            rides = np.repeat(T_o[None], T, axis=0)
            rides[:, :3, 3] += (opening - o0)[:, None] * ax
            poses[other] = np.stack([pose7(t) for t in rides])
    handle = unit.handle_local
    bar_w = T_d0[:3, :3] @ handle
    # overhand wrap: palm above the bar facing down, fingers toward the drawer, bar along the hand's y
    Rh = np.stack([-ax, np.cross([0.0, 0.0, -1.0], -ax), [0.0, 0.0, -1.0]], axis=1)
    T_dh = np.linalg.inv(T_d0) @ bar_grasp_hand(bar_w + T_d0[:3, 3], Rh, ctx.scale)
    contact = track @ T_dh if moving else np.repeat((T_d0 @ T_dh)[None], T, axis=0)
    Ts, grips = hand_track(ctx, fr, contact, ax * DRAWER_APPROACH_M[0] + [0.0, 0.0, DRAWER_APPROACH_M[1]],
                           ax * DRAWER_RETREAT_M[0] + [0.0, 0.0, DRAWER_RETREAT_M[1]], BAR_GRIP)
    vis = np.ones(T, dtype=bool)
    vis[0] = False
    info.update({"opening_start_m": o0, "opening_goal_m": o1, "travel_m": unit.travel})
    return Motion(name, poses, {name: opening}, Ts, grips, vis, fr, info=info)


def script_pour(ctx: Ctx, can: str, pot: str) -> Motion:
    """Grasp the can's handle, carry it over the pot, tilt it (60-100 deg), hold, tilt back, set it down."""
    q, rng, T = ctx.q, ctx.rng, ctx.T
    spec = _prop(q, can, WateringCan)
    pot_spec = _prop(q, pot, PlantPot)
    if ctx.flaw == "wrong_object":
        ctx.drop_flaw()
    T0 = q.pose(can)
    p0, R0 = T0[:3, 3], T0[:3, :3]
    f = T / 41.0
    reach_end = int(round((POUR_FRAMES["reach"] + rng.integers(-1, 2)) * f))
    grasp_end = reach_end + max(2, int(round(2 * f)))
    place_k = min(T - 4, int(round(POUR_FRAMES["place"] * f)))
    fr = {"reach_end": reach_end, "grasp_end": grasp_end, "place": place_k,
          "release_end": min(T - 3, place_k + max(2, int(round(2 * f))))}
    theta = np.radians(rng.uniform(*TILT_RANGE_DEG))
    pot_xy = q.pose(pot)[:2, 3].copy()
    # aim the spout between the plant and the rim, on the can's side of the pot
    toward = p0[:2] - pot_xy
    toward /= max(1e-9, float(np.linalg.norm(toward)))
    target_xy = pot_xy + toward * POUR_AIM_M
    if ctx.flaw == "incomplete":
        theta = np.radians(rng.uniform(*POUR_INCOMPLETE_DEG))
    elif ctx.flaw == "wrong_direction":
        theta = -theta  # tips backward: spout up, water over the handle
    elif ctx.flaw == "wrong_placement":
        ang = rng.uniform(0, 2 * np.pi)
        target_xy = target_xy + rng.uniform(*POUR_MISS_M) * np.array([np.cos(ang), np.sin(ang)])
    d = R0[:, 0].copy()
    d[2] = 0.0
    d /= np.linalg.norm(d)
    axis = np.cross([0.0, 0.0, 1.0], d)
    pivot_l = np.array(POUR_PIVOT)
    tip_l = np.array(spec.SPOUT_TIP)
    corners = q.corners_local(can)
    # upright carry pose c (rotation R0): after tilting about the grip the spout tip is over the target
    rel = rot(axis, theta) @ (R0 @ (tip_l - pivot_l)) + R0 @ pivot_l
    c_xy = target_xy - rel[:2]
    # lowest height of the carry pose that keeps every part of the can, at every tilt on the way,
    # above what is under it (the plant's top inside the pot's rim)
    skip = {q.body(can)}
    c_z = 0.0
    for a in np.linspace(0.0, theta, 7):
        rel_pts = (rot(axis, a) @ (R0 @ (corners - pivot_l).T)).T + R0 @ pivot_l
        for r in rel_pts:
            xy = c_xy + r[:2]
            floor = q.surface_below(xy, 1.5, skip)
            r_pot = float(np.linalg.norm(xy - pot_xy))
            if r_pot < pot_spec.PLANT_RADIUS + 0.01:
                floor = max(floor, pot_spec.height + pot_spec.PLANT_TOP)
            elif r_pot < pot_spec.radius + 0.01:
                floor = max(floor, pot_spec.height)
            c_z = max(c_z, floor + POUR_CLEARANCE_M - r[2])
    c_z += rng.uniform(0.0, POUR_HEIGHT_JITTER_M)
    c = np.array([c_xy[0], c_xy[1], c_z])
    n_tilt = max(2, int(round(TILT_FRAMES * f)))
    contact_n = fr["place"] - fr["grasp_end"]
    n_go = n_back = max(2, int(round(POUR_FRAMES["carry"] * f)))
    n_hold = contact_n - (n_go + 2 * n_tilt + n_back)
    while n_hold < 2 and n_go + n_back > 4:  # short videos: shorten the carries, keep the pour
        n_go, n_back = (n_go - 1, n_back) if n_go >= n_back else (n_go, n_back - 1)
        n_hold += 1
    back_xy = p0[:2] + np.clip(rng.normal(0.0, PLACE_NOISE_M, 2), -SET_BACK_NOISE_CLIP_M, SET_BACK_NOISE_CLIP_M)
    z_rest = q.rest_z(can, back_xy, R0)
    rest = np.array([back_xy[0], back_xy[1], z_rest])
    go_path = np.array([p0, p0 + [0.0, 0.0, POUR_LIFT_M], c])
    back_path = np.array([c, rest + [0.0, 0.0, POUR_LIFT_M], rest])
    track = np.repeat(T0[None], T, axis=0)
    moving = ctx.flaw != "no_motion"
    seg = [("go", n_go), ("tilt", n_tilt), ("hold", n_hold), ("untilt", n_tilt), ("back", n_back)]
    k = fr["grasp_end"]
    pour_frames = []
    pivot_c = c + R0 @ pivot_l

    def tilted(a: float) -> np.ndarray:
        R = rot(axis, a) @ R0
        return pose_T(pivot_c - R @ pivot_l, R)

    for nm, n in seg:
        for i in range(1, n + 1):
            k += 1
            s = i / n
            if not moving:
                continue
            if nm == "go":
                track[k] = pose_T(along(go_path, trapezoid(s, 0.2)), R0)
            elif nm in ("tilt", "untilt", "hold"):
                a = theta * (min_jerk(s) if nm == "tilt" else (1.0 - min_jerk(s) if nm == "untilt" else 1.0))
                if nm == "hold":
                    a = theta + np.radians(POUR_WOBBLE_DEG) * np.sign(theta) * np.sin(np.pi * s)
                    pour_frames.append(k)
                track[k] = tilted(a)
            else:
                track[k] = pose_T(along(back_path, trapezoid(s, 0.2)), R0)
    if moving:
        track[k + 1:] = pose_T(rest, R0)
    info = apply_track_flaws(ctx, track, fr) if moving else {}
    grasp = grasp_free_object(q, can, T0, ctx.scale)
    contact = track @ grasp.T_obj_hand if moving else np.repeat((T0 @ grasp.T_obj_hand)[None], T, axis=0)
    Ts, grips = hand_track(ctx, fr, contact, grasp.approach_w, np.array([0.0, 0.0, RETREAT_UP_M]), grasp.grip)
    vis = np.ones(T, dtype=bool)
    vis[0] = False
    tip_w = [(t[:3, :3] @ tip_l + t[:3, 3]).tolist() for t in track]
    info.update({"tilt_goal_deg": float(np.degrees(theta)), "pour_frames": pour_frames,
                 "spout_tip_world": tip_w, "pour_target_xy": target_xy.tolist()})
    return Motion(can, {can: np.stack([pose7(t) for t in track])}, {}, Ts, grips, vis, fr, info=info)


def poke_contact(q: SceneQuery, name: str, T_obj: np.ndarray, u: np.ndarray, scale: float,
                 through_xy: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Surface point where a finger pushing along ``u`` touches the object, and the support height under it.

    With ``through_xy`` (the world point the contact star marks) the push line passes through it:
    the finger meets the face where the star is, off the centre line if the star is; without it the
    first face hit by rays near the centre line.
    """
    support = q.rest_z(name, T_obj[:2, 3], T_obj[:3, :3]) + float((q.corners_local(name) @ T_obj[:3, :3].T)[:, 2].min())
    height = float(np.ptp((q.corners_local(name) @ T_obj[:3, :3].T)[:, 2]))
    z = support + max(TIP_RADIUS_M * scale + POKE_TIP_CLEARANCE_M, POKE_HEIGHT_FRACTION * height)
    side = np.cross([0.0, 0.0, 1.0], u)
    if through_xy is not None:
        lateral = float((np.append(np.asarray(through_xy, float)[:2] - T_obj[:2, 3], 0.0)) @ side)
        for off in (lateral, 0.5 * lateral):  # the star's line; halfway in if it grazes the edge
            o = np.array([T_obj[0, 3], T_obj[1, 3], z]) - u * 0.4 + side * off
            dist = q.ray_to_object(name, T_obj, o, u)
            if np.isfinite(dist):
                return o + u * dist, support
    best = None
    # parallel rays 1 cm apart: the one that hits first finds the face the finger meets
    for off in (0.0, -0.01, 0.01, -0.02, 0.02):
        o = np.array([T_obj[0, 3], T_obj[1, 3], z]) - u * 0.4 + side * off
        dist = q.ray_to_object(name, T_obj, o, u)
        if np.isfinite(dist) and (best is None or dist < best[0] - 1e-4):
            best = (dist, o + u * dist)
    if best is None:
        raise ConfigError(f"a finger pushing along {u[:2].round(3).tolist()} at z={z:.3f} m misses {name!r}")
    return best[1], support


def script_poke(ctx: Ctx, name: str, u_xy, distance: float, finger: str,
                T_goal: np.ndarray | None = None, through_xy: np.ndarray | None = None) -> Motion:
    """Push ``name`` in a straight line along ``u_xy`` by ``distance`` with one fingertip.

    The fingertip touches the object's side facing away from the push (on the line through
    ``through_xy``, the contact star's world point, when given), stays on that point while pushing
    (the object slides on its support; with ``T_goal`` it also turns toward the goal orientation)
    and retreats. The other fingers are curled.
    """
    q, rng, T = ctx.q, ctx.rng, ctx.T
    u = np.append(np.asarray(u_xy, float), 0.0)
    u /= np.linalg.norm(u)
    T0 = q.pose(name)
    R1 = T0[:3, :3] if T_goal is None else T_goal[:3, :3]
    if ctx.flaw == "incomplete":
        distance *= rng.uniform(*INCOMPLETE_FRACTION)
    elif ctx.flaw == "wrong_direction":
        u = -u
    elif ctx.flaw == "wrong_placement":
        a = np.radians(rng.uniform(*POKE_MISS_DEG)) * float(rng.choice([-1, 1]))
        u = rot([0, 0, 1], a) @ u
    if ctx.flaw is not None and ctx.flaw in ("incomplete", "wrong_direction", "wrong_placement"):
        T_goal = None
        R1 = T0[:3, :3]
    contact, support = poke_contact(q, name, T0, u, ctx.scale, through_xy=through_xy)
    tip_w = contact - u * TIP_RADIUS_M * ctx.scale
    f = T / 41.0
    n_push = int(np.clip(round(distance / (POKE_SPEED_M / f)), POKE_PUSH_FRAMES[0] * f, POKE_PUSH_FRAMES[1] * f))
    reach_end = int(round((POKE_REACH_FRAMES + rng.integers(-1, 2)) * f))
    grasp_end = reach_end + 1
    place_k = min(T - 7, grasp_end + n_push)
    fr = {"reach_end": reach_end, "grasp_end": grasp_end, "place": place_k,
          "release_end": min(T - 4, place_k + max(1, int(round(2 * f))))}
    p0 = T0[:3, 3]
    p1 = p0 + u * distance
    if T_goal is not None:
        p1 = T_goal[:3, 3].copy()
    moving = ctx.flaw != "no_motion"
    track = np.repeat(T0[None], T, axis=0)
    nominal = track.copy()
    for k in range(fr["grasp_end"] + 1, T):
        s = min(1.0, _contact_progress(fr, k))
        p = lerp(p0, p1, s)
        # slide at the start height; settle to the goal height (a drop into a recess) at the end
        p[2] = p0[2] + (p1[2] - p0[2]) * min_jerk((s - 0.8) / 0.2)
        nominal[k] = pose_T(p, slerp_R(T0[:3, :3], R1, min_jerk(s)))
        if moving:
            track[k] = nominal[k]
    info = apply_track_flaws(ctx, track, fr) if moving else {}
    T_wh, grips = poke_hand(finger, u, tip_w, ctx.scale, support)
    T_oh = np.linalg.inv(T0) @ T_wh
    follow = nominal if moving else np.repeat(T0[None], T, axis=0)
    contact_T = follow @ T_oh
    Ts, grip = hand_track(ctx, fr, contact_T, -u * POKE_APPROACH_M, -u * POKE_RETREAT_M + [0.0, 0.0, 0.02],
                          POKE_CURL, grip_open=POKE_CURL, start_offset=tuple(-u * 0.30 + [0.0, 0.0, 0.25]))
    # the last stretch of the approach is a straight horizontal line at contact height (the
    # paper's poke prompt), after coming in from behind and above
    pre = contact_T[fr["reach_end"]][:3, 3] - u * POKE_APPROACH_M
    for k in range(1, fr["reach_end"] + 1):
        s = k / max(1, fr["reach_end"])
        start = pre - u * 0.22 + np.array([0.0, 0.0, 0.20])
        p = lerp(start, pre, s / 0.6) if s < 0.6 else lerp(pre, contact_T[fr["reach_end"]][:3, 3], (s - 0.6) / 0.4)
        Ts[k] = pose_T(p, contact_T[fr["reach_end"]][:3, :3])
    vis = np.ones(T, dtype=bool)
    vis[0] = False
    info.update({"push_direction_world": u[:2].tolist(), "push_distance_m": float(distance),
                 "contact_point_world": contact.tolist(), "goal_world": track[-1, :3, 3].tolist()})
    return Motion(name, {name: np.stack([pose7(t) for t in track])}, {}, Ts, grip, vis, fr,
                  finger_grips=grips, contact_finger=finger, info=info)


__all__ = [
    "PLACE_NOISE_M", "place_goal", "poke_contact", "script_carry", "script_drawer", "script_poke", "script_pour",
    "seat_pose",
]
