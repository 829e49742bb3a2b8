"""Simulated video model: renders a human hand performing an action in the scene.

This stands in for an image-to-video model (Wan, Veo). Given the current scene
state and an action, it scripts a plausible human-hand motion (reach, grasp,
carry, release, leave), moves the object with the hand kinematically in a copy
of the scene and renders every frame from the front camera. Like a monocular
depth model, the depth it returns is right only up to an unknown affine map:
``D_true = s * D_gen + t``. Seeds vary the motion (timing, lift height, arc,
placement error, hand size) and, at a small rate, draw a flawed rollout.

Ground truth (object poses per frame, affine depth parameters, flaw labels) goes
to ``Rollout.sidecar``, which the pipeline never reads; tests and benchmarks do.
"""

from __future__ import annotations

import re

import mujoco
import numpy as np

from novaplan_core.errors import ConfigError
from novaplan_core.sim.depth_estimator import SimDepthEstimator
from novaplan_core.sim.flaws import FlawRates, draw_flaw
from novaplan_core.sim.hand import FINGERTIP_IDS, HandState, add_hand_to_scene, hand_joints_local
from novaplan_core.sim.render import RGBDCamera
from novaplan_core.sim.scene import BLOCK_COLORS, BLOCK_SIZE
from novaplan_core.sim.world import SimWorld
from novaplan_core.types import Proposal, Rollout

_COLOR_RE = re.compile(r"\b(" + "|".join(BLOCK_COLORS) + r")\b", re.IGNORECASE)


_TURN_RE = re.compile(r"\b(half|quarter)?[ -]?turn|\brotat(e|ing)\b|\btwist", re.IGNORECASE)


def requested_turn_deg(action: str) -> float:
    """Yaw the action asks for: a half turn is 180 degrees, any other turn or rotation 90."""
    m = _TURN_RE.search(action)
    if m is None:
        return 0.0
    return 180.0 if (m.group(1) or "").lower() == "half" else 90.0


def parse_pick_place(action: str, track_object: str) -> tuple[str, str | None]:
    """(object colour, target colour or None) from an action text like the paper's."""
    obj = _COLOR_RE.search(track_object)
    if obj is None:
        raise ConfigError(f"track_object {track_object!r} names no known block; known colours: {list(BLOCK_COLORS)}")
    colours = [m.group(1).lower() for m in _COLOR_RE.finditer(action)]
    targets = [c for c in colours if c != obj.group(1).lower()]
    return obj.group(1).lower(), (targets[0] if targets else None)


TIP_RADIUS_M = 0.0085
"""Finger radius at the tip of the simulated hand (scale 1), metres."""


def _min_jerk(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2)


def _interp(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    return a + (b - a) * float(_min_jerk(np.array(s)))


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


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
    ) -> Rollout:
        """Imagine one rollout of a pick-and-place action from the scene state ``state``."""
        if num_frames < 8:
            raise ConfigError(f"num_frames={num_frames} is too short; need >= 8 (the paper uses 41)")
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
        q_start = d.qpos[adr + 3:adr + 7].copy()
        yaw0 = 2.0 * np.arctan2(q_start[3], q_start[0])
        if target is not None:
            tadr = scene.block_qpos_adr[f"block_{target}"]
            p_goal = d.qpos[tadr:tadr + 3] + np.array([0.0, 0.0, BLOCK_SIZE])
            t_q = d.qpos[tadr + 3:tadr + 7]
            yaw_goal = 2.0 * np.arctan2(t_q[3], t_q[0]) + rng.normal(0.0, np.radians(3))
        else:
            p_goal = p_start + np.array([0.0, 0.0, 0.0])
            yaw_goal = yaw0

        flaw = draw_flaw(rng, self.flaws)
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
                q_start = d.qpos[adr + 3:adr + 7].copy()
                yaw0 = 2.0 * np.arctan2(q_start[3], q_start[0])
            else:
                flaw = None
        if flaw != "wrong_placement":
            p_goal = p_goal + np.array([*rng.normal(0.0, 0.003, 2), 0.0])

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

        frames = np.zeros((T, *self._shape(), 3), dtype=np.uint8)
        depth_true = np.zeros((T, *self._shape()), dtype=np.float32)
        hands: list[np.ndarray | None] = []
        for k in range(T):
            # a vanished object is moved out of the camera's view for rendering only
            d.qpos[adr:adr + 3] = obj_pos[k] if k < t_vanish else obj_pos[k] + np.array([0.0, 0.0, -5.0])
            d.qpos[adr + 3:adr + 7] = _yaw_quat(obj_yaw[k])
            mujoco.mj_kinematics(self.world.model, d)
            mujoco.mj_camlight(self.world.model, d)
            if visible[k]:
                hand_yaw = yaw_hand0 + (obj_yaw[k] - yaw0 if t_grasp < k <= t_release else
                                        (yaw_goal_eff - yaw0 if k > t_release and flaw != "no_motion" else 0.0))
                hs = HandState(self._hand_pose_for(grasp_pts[k], scale, hand_yaw), grips[k], scale)
                joints = hs.joints_world()
                hands.append(joints)
                def draw_hand(sc: mujoco.MjvScene, j: np.ndarray = joints) -> None:
                    add_hand_to_scene(sc, j, scale)

                frames[k], depth_true[k] = self._render(d, draw_hand)
            else:
                hands.append(None)
                frames[k], depth_true[k] = self._render(d)

        est = self.depth_estimator.estimate(depth_true, rng)
        sidecar = {
            "object": obj,
            "target": target,
            "flaw": flaw,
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
        }
        return Rollout(
            rollout_id=rollout_id, proposal=proposal, seed=seed, frames=frames,
            depth=est.depth, fps=fps, backend=self.name, sidecar=sidecar,
        )

    def _shape(self) -> tuple[int, int]:
        return (self.resolution[1], self.resolution[0])

    def _render(self, d: mujoco.MjData, extra=None) -> tuple[np.ndarray, np.ndarray]:
        if self._camera is None:
            return self.world.render(d, extra)
        with self.world.lock:
            return self._camera.render(d, extra)
