"""Simulated video model: renders a human hand performing an action in the scene.

This stands in for an image-to-video model (Wan, Veo). Given the current scene
state and an action, it scripts a plausible human-hand motion and renders every
frame from the front camera, moving the objects kinematically in a copy of the
scene. Actions (chosen from the action text and ``track_object``, see
``sim.action_text``): pick-and-place (onto a block, into a container or a drawer,
onto a cabinet top), open/close a drawer (grasp the handle, slide along the axis),
insert a block or FMB part into a slot or socket (align, descend vertically), pour
with the watering can over the pot (large tilts), and a poke with a designated
finger (non-prehensile push in a straight line). A first-last-frame mode
(``target_state``) moves the scene toward a given state, as recovery videos do.

Like a monocular depth model, the depth it returns is right only up to an unknown
affine map: ``D_true = s * D_gen + t``. Seeds vary the motion (timing, lift height,
arc, placement error, hand size) and, at the rates of ``FlawRates``, draw a flawed
rollout. Ground truth (object poses per frame, drawer openings, contact finger,
affine depth parameters, flaw labels) goes to ``Rollout.sidecar``, which the
pipeline never reads; tests and benchmarks do.

Block pick-and-place onto a block (or in place) keeps its original script and
random-draw order, so seeds give the rollouts they always gave.
"""

from __future__ import annotations

import re
from collections.abc import Callable

import mujoco
import numpy as np

from novaplan_core.errors import ConfigError
from novaplan_core.geometry.rotations import wrap_period
from novaplan_core.language import asks_alignment, requested_turn_deg
from novaplan_core.sim.action_scripts import (
    level_cube,
    place_goal,
    script_carry,
    script_drawer,
    script_poke,
    script_pour,
    seat_pose,
)
from novaplan_core.sim.action_text import (
    DEFAULT_POKE_M,
    any_verb,
    contact_finger,
    find_objects,
    has_verb,
    parse_action,
)
from novaplan_core.sim.depth_estimator import SimDepthEstimator
from novaplan_core.sim.flaws import (
    RENDER_ONLY_FLAWS,
    FlawRates,
    draw_flaw,
    hand_out_of_frame_fractions,
    joints_out_of_frame,
    new_object_flaw,
    push_hand_out_of_frame,
)
from novaplan_core.sim.hand import FINGERTIP_IDS, HandState, add_hand_to_scene, hand_joints_local
from novaplan_core.sim.hard_flaws import HARD_FLAWS, HardFlaw
from novaplan_core.sim.imagined_motion import (
    TIP_RADIUS_M,
    Ctx,
    Motion,
    SceneQuery,
    mat_of,
    pose_T,
    quat_of,
    rot,
    tilt_deg,
    yaw_of,
)
from novaplan_core.sim.props import PROP_COLORS
from novaplan_core.sim.render import RGBDCamera
from novaplan_core.sim.scene import BLOCK_COLORS, BLOCK_SIZE, default_intrinsics
from novaplan_core.sim.star_reader import find_star, pixel_surface_point, scaled_intrinsics
from novaplan_core.sim.world import SimWorld
from novaplan_core.types import Proposal, Rollout

_COLOR_RE = re.compile(r"\b(" + "|".join(BLOCK_COLORS) + r")\b", re.IGNORECASE)

NEW_OBJECT_COLORS: dict[str, tuple[float, float, float]] = {
    "magenta": (0.85, 0.10, 0.60),
    "orange": (0.95, 0.45, 0.05),
    "purple": PROP_COLORS["purple"],
}
"""Colours a new_object flaw's object may have (the first not already in the scene is used)."""
FLF_MIN_CHANGE_M = 0.002
"""First-last-frame mode: an object whose pose differs by less than this (position, or rotation
times OBJECT_RADIUS_M) is taken as unchanged, metres."""
FLF_POKE_DROP_M = 0.03
"""First-last-frame mode: a poke can take an object to a target at most this much higher or lower
(it slides, then drops into a recess at the end), metres; beyond, the object is carried."""
HAND_SCALE_RANGE = (0.82, 0.92)
"""Size of the imagined hand relative to the 19 cm skeleton, drawn per rollout (as in the block
pick-and-place, which draws it inline)."""
OBJECT_RADIUS_M = 0.05
"""Lever arm that turns a rotation difference into metres when ranking changed objects."""


def parse_pick_place(action: str, track_object: str) -> tuple[str, str | None]:
    """(object colour, target colour or None) from an action text like the paper's."""
    obj = _COLOR_RE.search(track_object)
    if obj is None:
        raise ConfigError(f"track_object {track_object!r} names no known block; known colours: {list(BLOCK_COLORS)}")
    colours = [m.group(1).lower() for m in _COLOR_RE.finditer(action)]
    targets = [c for c in colours if c != obj.group(1).lower()]
    return obj.group(1).lower(), (targets[0] if targets else None)


def _min_jerk(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2)


def _interp(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    return a + (b - a) * float(_min_jerk(np.array(s)))


def _extra_rng(seed: int) -> np.random.Generator:
    """Random draws of the render-level flaws, apart from the rollout's main stream."""
    return np.random.default_rng([abs(int(seed)), 0x5EED])


def _extras(joints: np.ndarray | None, scale: float, new_obj: dict | None, k: int) -> Callable | None:
    """Scene callback adding the hand (if any) and a new_object flaw's cube (from its frame on)."""
    show_new = new_obj is not None and k >= new_obj["frame"]
    if joints is None and not show_new:
        return None

    def draw(sc: mujoco.MjvScene) -> None:
        if joints is not None:
            add_hand_to_scene(sc, joints, scale)
        if show_new and new_obj is not None and sc.ngeom < sc.maxgeom:
            g = sc.geoms[sc.ngeom]
            mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_BOX, np.full(3, new_obj["half_size_m"]),
                                np.asarray(new_obj["position_world"], float), np.eye(3).reshape(-1),
                                np.array([*new_obj["rgb"], 1.0], dtype=np.float32))
            g.category = mujoco.mjtCatBit.mjCAT_DECOR
            sc.ngeom += 1

    return draw


def _label(name: str | None) -> str | None:
    """Sidecar label of an object: a block's colour (as always), else the scene name."""
    if name is None:
        return None
    return name[len("block_"):] if name.startswith("block_") else name


FLF_NOISE_M = 0.001
"""Placement error (x and y standard deviation) of a first-last-frame rollout, metres: the video is
conditioned on its last frame, so it ends closer to the target than a free rollout."""


class SimVideoModel:
    """Image(+state)-and-text to video, simulated. Thread-compatible: one render at a time."""

    name = "sim"

    def __init__(self, world: SimWorld, flaw_rates: FlawRates | None = None, resolution: tuple[int, int] | None = None):
        """Args:
            world: the live world whose scene is imagined.
            flaw_rates: failure-mode mix (default: the documented default mix).
            resolution: (width, height) of the videos; default the camera's 640x480. Other
                sizes render through their own camera with proportionally scaled intrinsics.
        """
        self.world = world
        self.flaws = flaw_rates or FlawRates()
        K = world.scene.intrinsics
        self.resolution = resolution or (K.width, K.height)
        self._camera = None
        if self.resolution != (K.width, K.height):
            self._camera = RGBDCamera(world.model, world.scene.camera_id, *self.resolution)
        self._data = mujoco.MjData(world.model)
        self.depth_estimator = SimDepthEstimator(rates=self.flaws)
        # Contact anchor: the mean of the four finger tips of the closed hand. The hand is
        # placed so these tips rest on the side face they wrap (their capsule surfaces touch it).
        closed = hand_joints_local(1.0)
        tips = closed[[FINGERTIP_IDS[f] for f in ("index", "middle", "ring", "pinky")]]
        self._grasp_local = tips.mean(axis=0)

    def _hand_pose_for(self, grasp_point: np.ndarray, scale: float, yaw: float = 0.0) -> np.ndarray:
        """T_world_hand, palm down, grasp point at ``grasp_point``.

        At yaw 0 the fingers point to world -y (they wrap the side face the camera sees
        edge-on, keeping the front face visible); ``yaw`` turns the hand about world z.
        """
        # columns at yaw 0: hand x -> world -y, hand y -> world -x, hand z -> world -z
        c, s_ = np.cos(yaw), np.sin(yaw)
        Rz = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
        R = Rz @ np.stack([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]], axis=1)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = grasp_point - R @ (self._grasp_local * scale)
        return T

    def generate(
        self,
        state: mujoco.MjData,
        proposal: Proposal,
        seed: int,
        *,
        num_frames: int = 41,
        rollout_id: int = 0,
        fps: int = 16,
        target_state: mujoco.MjData | np.ndarray | None = None,
    ) -> Rollout:
        """Imagine one rollout of ``proposal`` from the scene state ``state``.

        Args:
            state: the scene state of the first frame.
            proposal: action text and tracked object (see ``sim.action_text`` for the wording).
            seed: seeds the motion, the hand and the failure-mode draw.
            num_frames: video length (>= 8; the paper uses 41).
            target_state: first-last-frame mode: an ``MjData`` or (nq,) qpos the last frame must show.
                The object whose pose differs most is carried there (or poked, when the action asks
                for a poke; a drawer is slid); the action text's objects are not needed.

        Raises:
            ConfigError: too few frames, an action the model cannot script (naming what it can),
                or a target state that equals the current one.
        """
        if num_frames < 8:
            raise ConfigError(f"num_frames={num_frames} is too short; need >= 8 (the paper uses 41)")
        scene = self.world.scene
        if target_state is None:
            d = self._data
            d.qpos[:] = state.qpos
            mujoco.mj_kinematics(self.world.model, d)
            where = {n: (float(d.xpos[b][0]), float(d.xpos[b][1])) for n, b in scene.object_body_ids.items()}
            try:
                parsed = parse_action(proposal.action, proposal.track_object, scene.object_kinds,
                                      scene.object_colors, proposal.target_object, where)
            except ConfigError:
                known = find_objects(proposal.track_object, scene.object_kinds, scene.object_colors)
                if _COLOR_RE.search(proposal.track_object) is None or (known and any_verb(proposal.action)):
                    raise
                # a block and a wording with no verb the parser knows (or a block the scene lacks, which
                # the original pick-and-place reports): the original pick-and-place, as always
                return self._legacy_pick_place(state, proposal, seed, num_frames, rollout_id, fps)
            kinds = scene.object_kinds
            if parsed.verb == "pick_place" and kinds[parsed.obj] == "block" and (
                    parsed.target is None or kinds[parsed.target] == "block"):
                return self._legacy_pick_place(state, proposal, seed, num_frames, rollout_id, fps)
        else:
            target_qpos = np.asarray(target_state.qpos if isinstance(target_state, mujoco.MjData) else target_state,
                                     dtype=float)
            if target_qpos.shape != (self.world.model.nq,):
                raise ConfigError(f"target_state has {target_qpos.shape} qpos; this scene has ({self.world.model.nq},)")
        rng = np.random.default_rng(seed)
        label = draw_flaw(rng, self.flaws)
        scale = float(rng.uniform(*HAND_SCALE_RANGE))
        d = self._data
        d.qpos[:] = state.qpos
        d.qvel[:] = 0
        mujoco.mj_forward(self.world.model, d)
        q = SceneQuery(scene, d)
        ctx = Ctx(q, rng, num_frames, scale, None if label in RENDER_ONLY_FLAWS else label)
        if label in HARD_FLAWS:  # the subtle modes are scripted for the block pick-and-place only
            ctx.drop_flaw()
        if target_state is None:
            motion, obj, target = self._script(ctx, parsed)
            action = parsed.verb
        else:
            motion, obj = self._script_to_target(ctx, target_qpos, proposal)
            target, action = None, "first_last_frame"
        flaw = ctx.flaw if label not in RENDER_ONLY_FLAWS else label
        return self._finish(ctx, motion, flaw, obj, target, action, proposal, seed, rollout_id, fps)

    # ------------------------------------------------------------ scripts

    def _others(self, name: str, exclude: tuple[str | None, ...]) -> list[str]:
        """Movable objects of the same family (blocks; FMB parts; cans) as ``name``."""
        kinds = self.world.scene.object_kinds
        fam = {"block": "block", "u": "part", "bar": "part", "arch": "part", "can": "can"}
        mine = fam.get(kinds[name])
        return [n for n in self.world.scene.free_qpos_adr
                if n != name and n not in exclude and fam.get(kinds[n]) == mine]

    def _script(self, ctx: Ctx, p) -> tuple[Motion, str, str | None]:
        """The motion of a parsed action; applies the wrong-object flaw by swapping the object."""
        q, rng, scene = ctx.q, ctx.rng, self.world.scene
        if p.verb in ("open", "close"):
            name = p.obj
            if ctx.flaw == "wrong_object":
                others = [n for n in scene.slide_qpos_adr if n != name]
                if others:
                    name = str(rng.choice(others))
                else:
                    ctx.drop_flaw()
            travel = float(getattr(scene.props[name], "travel", 0.0))
            return script_drawer(ctx, name, travel if p.verb == "open" else 0.0), p.obj, None
        if p.verb == "pour":
            return script_pour(ctx, p.obj, p.target), p.obj, p.target
        if p.verb == "poke":
            T0 = q.pose(p.obj)
            if p.direction_xy is not None:
                u = np.array(p.direction_xy, float)
                dist = p.distance_m or DEFAULT_POKE_M
            else:
                v = q.pose(p.target)[:2, 3] - T0[:2, 3]
                u = v / np.linalg.norm(v)
                # stop a block's width short of the object it is pushed toward
                dist = p.distance_m or float(np.clip(np.linalg.norm(v) - 0.09, 0.01, DEFAULT_POKE_M))
            name = p.obj
            if ctx.flaw == "wrong_object":
                # another object of the same family (a block for a block) if any, else any movable one
                others = self._others(p.obj, (p.target,)) or [
                    n for n in scene.free_qpos_adr if n not in (p.obj, p.target)]
                if others:
                    name = min(others, key=lambda n: float(np.linalg.norm(q.pose(n)[:2, 3] - T0[:2, 3])))
                else:
                    ctx.drop_flaw()
            return script_poke(ctx, name, u, dist, p.finger or "index"), p.obj, p.target
        if p.verb == "insert":
            T_goal, depth, clear = seat_pose(q, p.obj, p.target, p.target_part)
            name, goal = p.obj, T_goal
            if ctx.flaw == "wrong_object":
                others = self._others(p.obj, (p.target,))
                if others:
                    name = str(rng.choice(others))
                    goal = pose_T(T_goal[:3, 3], rot([0, 0, 1], yaw_of(q.pose(name)[:3, :3])))
                    return script_carry(ctx, name, goal), p.obj, p.target
                ctx.drop_flaw()
            return script_carry(ctx, name, goal, insert_depth=depth, noise_m=clear / 3), p.obj, p.target
        T_goal, noise = place_goal(q, p.obj, p.target, p.target_part, rng)
        name = p.obj
        if ctx.flaw == "wrong_object":
            others = self._others(p.obj, (p.target,))
            if others:
                name = str(rng.choice(others))
            else:
                ctx.drop_flaw()
        return script_carry(ctx, name, T_goal, noise_m=noise), p.obj, p.target

    def _script_to_target(self, ctx: Ctx, target_qpos: np.ndarray, proposal: Proposal) -> tuple[Motion, str]:
        """First-last-frame: the motion that takes the most-changed object to its pose in ``target_qpos``."""
        q, scene, d = ctx.q, self.world.scene, self._data
        changes: list[tuple[float, str]] = []
        for name, adr in scene.free_qpos_adr.items():
            dp = float(np.linalg.norm(target_qpos[adr:adr + 3] - d.qpos[adr:adr + 3]))
            dq = abs(float(np.dot(target_qpos[adr + 3:adr + 7], d.qpos[adr + 3:adr + 7])))
            dq /= float(np.linalg.norm(target_qpos[adr + 3:adr + 7]) * np.linalg.norm(d.qpos[adr + 3:adr + 7]))
            changes.append((max(dp, 2.0 * np.arccos(min(1.0, dq)) * OBJECT_RADIUS_M), name))
        for name, adr in scene.slide_qpos_adr.items():
            changes.append((abs(float(target_qpos[adr] - d.qpos[adr])), name))
        if not changes or max(changes)[0] < FLF_MIN_CHANGE_M:
            raise ConfigError(
                f"target_state matches the current state (largest object change "
                f"{max(changes)[0] if changes else 0.0:.4f} m < {FLF_MIN_CHANGE_M} m); nothing to move")
        _, name = max(changes)
        if name in scene.slide_qpos_adr:
            moved = name
            if ctx.flaw == "wrong_object":
                others = [n for n in scene.slide_qpos_adr if n != name]
                if others:
                    moved = str(ctx.rng.choice(others))
                else:
                    ctx.drop_flaw()
            return script_drawer(ctx, moved, float(target_qpos[scene.slide_qpos_adr[name]])), name
        adr = scene.free_qpos_adr[name]
        T_goal = pose_T(target_qpos[adr:adr + 3], mat_of(target_qpos[adr + 3:adr + 7]))
        T0 = q.pose(name)
        delta = T_goal[:3, 3] - T0[:3, 3]
        if ctx.flaw == "wrong_object":
            others = self._others(name, ())
            if others:
                other = str(ctx.rng.choice(others))
                goal = pose_T(T_goal[:3, 3], rot([0, 0, 1], yaw_of(q.pose(other)[:3, :3])))
                return script_carry(ctx, other, goal), name
            ctx.drop_flaw()
        if has_verb(proposal.action, "poke") and np.linalg.norm(delta[:2]) >= 0.01 and abs(delta[2]) < FLF_POKE_DROP_M \
                and tilt_deg(T0[:3, :3]) < 5.0 and tilt_deg(T_goal[:3, :3]) < 5.0:
            u = delta[:2] / np.linalg.norm(delta[:2])
            return script_poke(ctx, name, u, float(np.linalg.norm(delta[:2])), contact_finger(proposal.action),
                               T_goal=T_goal, through_xy=self._star_point(ctx, proposal)), name
        return script_carry(ctx, name, T_goal, noise_m=FLF_NOISE_M, goal_is_rest=False), name

    def _star_point(self, ctx: Ctx, proposal: Proposal) -> np.ndarray | None:
        """World point of the red contact star on the conditioning image (``sim.star_reader``), or None."""
        image = proposal.first_frame
        if image is None:
            return None
        uv = find_star(image)
        if uv is None:
            return None
        scene = self.world.scene
        h, w = image.shape[:2]
        return pixel_surface_point(self.world.model, ctx.q.data, uv, scaled_intrinsics(scene.intrinsics, w, h),
                                   scene.T_world_cam)

    # ------------------------------------------------------------ the original block pick-and-place

    def _legacy_pick_place(self, state: mujoco.MjData, proposal: Proposal, seed: int, num_frames: int,
                           rollout_id: int, fps: int) -> Rollout:
        """Block onto block (or in place): the original script, random draws in their original order."""
        obj, target = parse_pick_place(proposal.action, proposal.track_object)
        rng = np.random.default_rng(seed)
        scene = self.world.scene
        body = f"block_{obj}"
        if body not in scene.block_qpos_adr:
            raise ConfigError(f"object {obj!r} is not in the scene; blocks: {list(scene.block_qpos_adr)}")
        d = self._data
        d.qpos[:] = state.qpos
        d.qvel[:] = 0
        mujoco.mj_forward(self.world.model, d)
        adr = scene.block_qpos_adr[body]
        p_start = d.qpos[adr:adr + 3].copy()
        # A cube's faces look alike: its pose is the one resting on the face that is up (a cube that
        # rolled over is carried on that face), and its yaw is that pose's heading.
        R0 = level_cube(mat_of(d.qpos[adr + 3:adr + 7]))
        yaw0 = yaw_of(R0)
        if target is not None:
            tadr = scene.block_qpos_adr[f"block_{target}"]
            p_goal = d.qpos[tadr:tadr + 3] + np.array([0.0, 0.0, BLOCK_SIZE])
            # squared on the block below by the smallest turn (a quarter turn maps a cube onto itself)
            yt = yaw_of(level_cube(mat_of(d.qpos[tadr + 3:tadr + 7])))
            yaw_goal = yaw0 + wrap_period(yt - yaw0, np.pi / 2) + rng.normal(0.0, np.radians(3))
        else:
            p_goal = p_start + np.array([0.0, 0.0, 0.0])
            yaw_goal = yaw0

        flaw = draw_flaw(rng, self.flaws)
        # The two modes added last change no motion: their rollouts draw exactly what a clean one does.
        label_flaw, flaw = flaw, (None if flaw in RENDER_ONLY_FLAWS or flaw in HARD_FLAWS else flaw)
        # a subtle mode draws from its own stream: the rest of the rollout is the clean one of this seed
        hard = HardFlaw.draw(label_flaw, seed) if label_flaw in HARD_FLAWS else None
        moved = obj
        if flaw == "wrong_placement":
            ang = rng.uniform(0, 2 * np.pi)
            p_goal = np.array([*(p_goal[:2] + rng.uniform(0.04, 0.08) * np.array([np.cos(ang), np.sin(ang)])), BLOCK_SIZE / 2])
        elif flaw == "incomplete":
            p_goal = np.array([*(0.5 * (p_start[:2] + p_goal[:2])), BLOCK_SIZE / 2])
        elif flaw == "wrong_direction":
            away = p_start[:2] - 0.6 * (p_goal[:2] - p_start[:2])
            p_goal = np.array([*np.clip(away, [0.3, -0.3], [0.7, 0.3]), BLOCK_SIZE / 2])
        elif flaw == "wrong_object":
            others = [n[len("block_"):] for n in scene.block_qpos_adr if n[len("block_"):] not in (obj, target)]
            if others:
                moved = str(rng.choice(others))
                adr = scene.block_qpos_adr[f"block_{moved}"]
                p_start = d.qpos[adr:adr + 3].copy()
                R0 = level_cube(mat_of(d.qpos[adr + 3:adr + 7]))
                yaw0 = yaw_of(R0)
            else:
                flaw = label_flaw = None
        if flaw != "wrong_placement":
            p_goal = p_goal + np.array([*rng.normal(0.0, 0.003, 2), 0.0])
        if hard is not None:
            p_goal = hard.goal(p_goal)

        T = num_frames
        f = T / 41.0
        t_reach = int(round((8 + rng.integers(-1, 2)) * f))
        t_grasp = t_reach + max(2, int(round(2 * f)))
        t_place = int(round((31 + rng.integers(-2, 2)) * f))
        t_release = min(T - 3, t_place + max(2, int(round(2 * f))))
        lift = rng.uniform(0.06, 0.11)
        bulge = rng.normal(0.0, 0.02)
        scale = rng.uniform(0.82, 0.92)
        yaw_goal_eff = yaw_goal if flaw is None else yaw0 + rng.normal(0, np.radians(10))
        # A requested turn is done by a quick twist of the wrist mid-transport, at
        # 50-70 degrees per frame: the fast rotations object flow cannot follow.
        spin = np.radians(requested_turn_deg(proposal.action) or (90.0 * rng.choice([-1, 1]) if flaw == "large_rotation" else 0.0))
        spin_rate = np.radians(rng.uniform(50.0, 70.0))
        spin_mid = 0.5 * (t_grasp + t_place)
        spin_frames = int(np.ceil(abs(spin) / spin_rate)) if spin else 0
        spin_start = int(round(spin_mid - spin_frames / 2))
        yaw_goal_eff += spin

        hand_start = p_start + np.array([0.05, 0.45, 0.45])
        hand_exit = p_goal + np.array([0.05, 0.45, 0.45])
        carry_top = max(p_start[2], p_goal[2]) + lift
        lateral = np.cross([0.0, 0.0, 1.0], np.append(p_goal[:2] - p_start[:2], 0.0))
        if np.linalg.norm(lateral) > 1e-6:
            lateral /= np.linalg.norm(lateral)

        # A person grasps across a pair of faces: turn the (right) hand with the block, by
        # the quarter turn that keeps its fingers closest to world -y. Then the thumb sits
        # behind the block and the four fingers on a side face, leaving the front face,
        # which the camera sees best, in view.
        yaw_hand0 = min((yaw0 + q * np.pi / 2 for q in range(4)),
                        key=lambda a: abs(float(np.arctan2(np.sin(a), np.cos(a)))))
        # Teleport: from a mid-transport frame on, the transport clock jumps ahead.
        t_jump = int(rng.integers(t_grasp + 4, max(t_grasp + 5, t_place - 6))) if flaw == "teleport" else T
        jump = max(3, int(round(0.35 * (t_place - t_grasp))))
        t_vanish = int(rng.integers(t_grasp + 4, max(t_grasp + 5, t_place - 2))) if flaw == "vanish" else T
        obj_pos = np.zeros((T, 3))
        obj_yaw = np.zeros(T)
        grasp_pts = np.zeros((T, 3))
        grips = np.zeros(T)
        visible = np.ones(T, dtype=bool)
        visible[0] = False  # the first frame is the observation itself
        for k in range(T):
            if k <= t_grasp or flaw == "no_motion":
                p, yaw = p_start, yaw0
            elif k <= t_place:
                # One smooth transport: min-jerk progress along the line, an arch on top.
                kk = min(t_place, k + jump) if k >= t_jump else k
                m = float(_min_jerk(np.array((kk - t_grasp) / max(1, t_place - t_grasp))))
                p = p_start + (p_goal - p_start) * m
                p = p + np.array([0.0, 0.0, (carry_top - max(p_start[2], p_goal[2]) + abs(p_goal[2] - p_start[2]))
                                  * np.sqrt(max(0.0, np.sin(np.pi * m)))])
                p = p + bulge * np.sin(np.pi * m) * lateral
                yaw = yaw0 + (yaw_goal_eff - spin - yaw0) * m
                if spin:
                    yaw += float(np.sign(spin)) * min(abs(spin), max(0, k - spin_start) * spin_rate)
            else:
                p, yaw = p_goal, yaw_goal_eff
            obj_pos[k], obj_yaw[k] = p, yaw
            # fingertips on the upper half of the face they wrap (less occlusion), touching it
            hy = yaw_hand0 + (yaw - yaw0)
            grasp_c = p + np.array([np.sin(hy), -np.cos(hy), 0.0]) * (BLOCK_SIZE / 2 + TIP_RADIUS_M * scale) \
                + np.array([0.0, 0.0, 0.010])
            if k <= t_reach:
                s = k / max(1, t_reach)
                above = grasp_c + np.array([0.0, 0.0, 0.09])
                if s < 0.7:
                    g = _interp(hand_start, above, s / 0.7)
                else:
                    g = _interp(above, grasp_c, (s - 0.7) / 0.3)
                grip = 0.15
            elif k <= t_grasp:
                g, grip = grasp_c, 0.15 + 0.85 * (k - t_reach) / max(1, t_grasp - t_reach)
            elif k <= t_place:
                g, grip = grasp_c, 1.0
            elif k <= t_release:
                g, grip = grasp_c, 1.0 - 0.85 * (k - t_place) / max(1, t_release - t_place)
            else:
                s = (k - t_release) / max(1, T - 1 - t_release)
                g = _interp(grasp_c + np.array([0, 0, 0.0]), hand_exit, s)
                grip = 0.15
            if flaw == "no_motion" and t_grasp < k:
                s = (k - t_grasp) / max(1, T - 1 - t_grasp)
                g, grip = _interp(grasp_c, hand_exit, s), 0.15
            if flaw == "floating_hand" and t_reach < k <= t_release:
                g = g + np.array([0.0, 0.0, 0.06])
            if flaw == "occlusion" and t_grasp < k <= t_place:
                # the hand slides round to the camera-facing side of the object
                to_cam = self.world.scene.T_world_cam[:3, 3] - p
                to_cam[2] = 0.0
                g = g + 0.06 * to_cam / max(1e-9, float(np.linalg.norm(to_cam))) + np.array([0.0, 0.0, -0.02])
            grasp_pts[k], grips[k] = g, grip

        fr = {"reach_end": t_reach, "grasp_end": t_grasp, "place": t_place, "release_end": t_release}
        if hard is not None:
            obj_pos, grasp_pts, _ = hard.motion(obj_pos, grasp_pts, fr, scene.T_world_cam[:3, 3], BLOCK_SIZE / 2,
                                                TIP_RADIUS_M * scale)
        hand_T = np.repeat(np.eye(4)[None], T, axis=0)
        for k in range(T):
            if visible[k]:
                hand_yaw = yaw_hand0 + (obj_yaw[k] - yaw0 if t_grasp < k <= t_release else
                                        (yaw_goal_eff - yaw0 if k > t_release and flaw != "no_motion" else 0.0))
                hand_T[k] = self._hand_pose_for(grasp_pts[k], scale, hand_yaw)
        extra = _extra_rng(seed)
        Rs = [rot([0.0, 0.0, 1.0], obj_yaw[k] - yaw0) @ R0 for k in range(T)]
        if hard is not None and hard.name == "carried_tilt":
            Rs = [hard.tilt(k, fr) @ R for k, R in enumerate(Rs)]
            for k in range(T):
                obj_pos[k, 2] += hard.lift_for(Rs[k], BLOCK_SIZE / 2)
        quats = np.array([quat_of(R) for R in Rs])
        poses = np.concatenate([obj_pos, quats], axis=1)
        out_frames: list[int] = []
        if label_flaw == "hand_out_of_frame":
            hand_T, out_frames = push_hand_out_of_frame(hand_T, grips, None, scale, visible, fr, extra,
                                                        scene.T_world_cam, default_intrinsics())
        hands: list[np.ndarray | None] = [
            HandState(hand_T[k], grips[k], scale).joints_world() if visible[k] else None for k in range(T)]
        new_obj = (new_object_flaw(SceneQuery(scene, d), extra, [poses], hands, NEW_OBJECT_COLORS)
                   if label_flaw == "new_object" else None)
        frames = np.zeros((T, *self._shape(), 3), dtype=np.uint8)
        depth_true = np.zeros((T, *self._shape()), dtype=np.float32)
        for k in range(T):
            # a vanished object is moved out of the camera's view for rendering only
            d.qpos[adr:adr + 3] = obj_pos[k] if k < t_vanish else obj_pos[k] + np.array([0.0, 0.0, -5.0])
            d.qpos[adr + 3:adr + 7] = quats[k]
            mujoco.mj_kinematics(self.world.model, d)
            mujoco.mj_camlight(self.world.model, d)
            frames[k], depth_true[k] = self._render(d, _extras(hands[k], scale, new_obj, k))

        if hard is not None:
            Kr = scaled_intrinsics(scene.intrinsics, *self.resolution)
            hard.bend_depth(depth_true, obj_pos, BLOCK_SIZE / 2, scene.T_world_cam, Kr.fx, Kr.fy, Kr.cx, Kr.cy)
        est = self.depth_estimator.estimate(depth_true, rng)
        sidecar = {
            "action": "pick_place",
            "object": obj,
            "target": target,
            "flaw": label_flaw,
            "moved_object": moved if flaw != "no_motion" else None,
            "depth_artifacts": est.artifacts,
            "vanish_frame": t_vanish if flaw == "vanish" else None,
            "teleport_frame": t_jump if flaw == "teleport" else None,
            "depth_affine": est.affine,
            "object_positions_world": obj_pos.tolist(),
            "object_yaw_rad": obj_yaw.tolist(),
            "hand_scale": float(scale),
            "frames": {"reach_end": t_reach, "grasp_end": t_grasp, "place": t_place, "release_end": t_release},
            "hand_joints_world": [None if h is None else h.tolist() for h in hands],
            "hard_flaw": None if hard is None else dict(hard.params),
        }
        sidecar.update(self._common_labels(
            object_name=body, target_name=None if target is None else f"block_{target}",
            moved_name=f"block_{moved}" if flaw != "no_motion" else None, poses={f"block_{moved}": poses},
            openings={}, contact_finger=None, new_obj=new_obj, out_frames=out_frames, hands=hands, dropped=[]))
        return Rollout(
            rollout_id=rollout_id, proposal=proposal, seed=seed, frames=frames,
            depth=est.depth, fps=fps, backend=self.name, sidecar=sidecar,
        )


    # ------------------------------------------------------------ rendering and labels

    def _finish(self, ctx: Ctx, motion: Motion, flaw: str | None, obj: str, target: str | None, action: str,
                proposal: Proposal, seed: int, rollout_id: int, fps: int) -> Rollout:
        """Render-level flaws, frames, depth and the sidecar of a scripted motion."""
        T, d, scene, fr = ctx.T, self._data, self.world.scene, motion.frames
        moved = motion.moved
        is_drawer = moved in scene.slide_qpos_adr
        # where the moved object is in each frame (a drawer: its sliding body)
        if is_drawer:
            T_d0 = ctx.q.pose(moved)
            o = motion.openings[moved]
            pos = T_d0[:3, 3] + (o - o[0])[:, None] * T_d0[:3, 0]
            yaw = np.full(T, yaw_of(T_d0[:3, :3]))
        else:
            # the centre of mass (a block's centre; the can's body, not its base)
            com = self.world.model.body_ipos[scene.object_body_ids[moved]]
            pos = np.array([mat_of(x[3:]) @ com + x[:3] for x in motion.poses[moved]])
            yaw = np.array([yaw_of(mat_of(x[3:])) for x in motion.poses[moved]])
        hand_T = motion.T_world_hand.copy()
        t_vanish = T
        if flaw == "floating_hand":
            hand_T[fr["reach_end"] + 1:fr["release_end"] + 1, 2, 3] += 0.06
        elif flaw == "occlusion":
            cam = scene.T_world_cam[:3, 3]
            for k in range(fr["grasp_end"] + 1, fr["place"] + 1):
                to_cam = cam - pos[k]
                to_cam[2] = 0.0
                hand_T[k, :3, 3] += 0.06 * to_cam / max(1e-9, float(np.linalg.norm(to_cam))) + [0.0, 0.0, -0.02]
        elif flaw == "vanish":
            if is_drawer:
                ctx.drop_flaw()
                flaw = None
            else:
                t_vanish = int(ctx.rng.integers(fr["grasp_end"] + 2, max(fr["grasp_end"] + 3, fr["place"] - 1)))
        extra = _extra_rng(seed)
        out_frames: list[int] = []
        if flaw == "hand_out_of_frame":
            hand_T, out_frames = push_hand_out_of_frame(hand_T, motion.grip, motion.finger_grips, ctx.scale,
                                                        motion.hand_visible, fr, extra, scene.T_world_cam,
                                                        default_intrinsics())
        hands: list[np.ndarray | None] = [
            HandState(hand_T[k], float(motion.grip[k]), ctx.scale, motion.finger_grips).joints_world()
            if motion.hand_visible[k] else None for k in range(T)]
        new_obj = (new_object_flaw(ctx.q, extra, list(motion.poses.values()), hands, NEW_OBJECT_COLORS)
                   if flaw == "new_object" else None)
        frames = np.zeros((T, *self._shape(), 3), dtype=np.uint8)
        depth_true = np.zeros((T, *self._shape()), dtype=np.float32)
        for k in range(T):
            for name, x in motion.poses.items():
                adr = scene.free_qpos_adr[name]
                d.qpos[adr:adr + 7] = x[k]
                if name == moved and k >= t_vanish:  # out of the camera's view, for rendering only
                    d.qpos[adr + 2] -= 5.0
            for name, o in motion.openings.items():
                d.qpos[scene.slide_qpos_adr[name]] = o[k]
            mujoco.mj_kinematics(self.world.model, d)
            mujoco.mj_camlight(self.world.model, d)
            frames[k], depth_true[k] = self._render(d, _extras(hands[k], ctx.scale, new_obj, k))
        est = self.depth_estimator.estimate(depth_true, ctx.rng)
        teleport = motion.info.get("teleport_frame") if flaw == "teleport" else None
        sidecar = {
            "action": action,
            "object": _label(obj),
            "target": _label(target),
            "flaw": flaw,
            "moved_object": _label(moved) if flaw != "no_motion" else None,
            "depth_artifacts": est.artifacts,
            "vanish_frame": t_vanish if flaw == "vanish" else None,
            "teleport_frame": teleport,
            "depth_affine": est.affine,
            "object_positions_world": pos.tolist(),
            "object_yaw_rad": yaw.tolist(),
            "hand_scale": float(ctx.scale),
            "frames": dict(fr),
            "hand_joints_world": [None if h is None else h.tolist() for h in hands],
            "motion": {k: v for k, v in motion.info.items() if k != "teleport_frame"},
        }
        if not is_drawer:
            sidecar["object_tilt_deg"] = [tilt_deg(mat_of(x[3:])) for x in motion.poses[moved]]
        sidecar.update(self._common_labels(
            object_name=obj, target_name=target, moved_name=moved if flaw != "no_motion" else None,
            poses=motion.poses, openings=motion.openings, contact_finger=motion.contact_finger, new_obj=new_obj,
            out_frames=out_frames, hands=hands, dropped=ctx.dropped))
        return Rollout(
            rollout_id=rollout_id, proposal=proposal, seed=seed, frames=frames,
            depth=est.depth, fps=fps, backend=self.name, sidecar=sidecar,
        )

    def _common_labels(self, *, object_name: str, target_name: str | None, moved_name: str | None,
                       poses: dict[str, np.ndarray], openings: dict[str, np.ndarray], contact_finger: str | None,
                       new_obj: dict | None, out_frames: list[int], hands: list[np.ndarray | None],
                       dropped: list[str]) -> dict:
        """Sidecar entries every rollout has (beyond the original pick-and-place keys)."""
        return {
            "object_name": object_name,
            "target_name": target_name,
            "moved_object_name": moved_name,
            "object_poses_world": {n: np.asarray(x).tolist() for n, x in poses.items()},
            "drawer_opening_m": {n: np.asarray(o).tolist() for n, o in openings.items()},
            "contact_finger": contact_finger,
            "new_object": new_obj,
            "hand_out_of_frame_frames": out_frames,
            "hand_out_of_frame_fraction": joints_out_of_frame(hands, self.world.scene.T_world_cam,
                                                              default_intrinsics()),
            "hand_out_of_frame_silhouette": hand_out_of_frame_fractions(
                [hands[k] for k in out_frames], self.world.scene.T_world_cam, default_intrinsics()),
            "flaw_not_applicable": dropped[0] if dropped else None,
        }

    def _shape(self) -> tuple[int, int]:
        return (self.resolution[1], self.resolution[0])

    def _render(self, d: mujoco.MjData, extra=None) -> tuple[np.ndarray, np.ndarray]:
        if self._camera is None:
            return self.world.render(d, extra)
        with self.world.lock:
            return self._camera.render(d, extra)


__all__ = ["NEW_OBJECT_COLORS", "TIP_RADIUS_M", "SimVideoModel", "asks_alignment", "parse_pick_place",
           "requested_turn_deg"]
