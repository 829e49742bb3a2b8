"""The subtle failure modes of real video models: the ``--flaws hard`` mix of the simulated video model.

The default mix (``sim.flaws.FlawRates``) draws gross failures: a block 4-8 cm off, a
jump, a vanishing object. A real video model's failures are often subtle, and a scorer
that only meets gross ones is not measured. ``HardFlawRates`` draws these instead, each
on an otherwise clean rollout (rates per rollout, mutually exclusive, 40 % flawed in all):

=====================  =====  ====================================================================
flaw                   rate   what the video shows
=====================  =====  ====================================================================
slight_misplacement    0.06   the block ends 1-3 cm off the intended place (half-overhanging)
post_release_drift     0.06   after the hand lets go the block slides 1.5-3 cm, slowly, on its own
hand_through           0.06   for 3-5 frames of the carry the hand passes into the block (its grip
                              point at the block's centre) and back
carried_tilt           0.06   the block tilts 8-15 degrees while carried and lands tilted
short_grasp            0.06   the fingers close 1.5-2.5 cm short of the block, which still moves
                              with the hand (a floating object)
end_occluded           0.05   the hand does not leave: from the release on it hovers over the
                              block's camera-facing side, hiding much of the end pose
bent_depth             0.05   the generated depth is right up to its affine map everywhere but at
                              the block, whose surface is bent by 1.5-3 cm (a bulge or a dent)
=====================  =====  ====================================================================

A hard flaw changes nothing of the rollout's main random stream: its parameters come
from a stream of their own (``hard_rng``), so a seed drawn with a hard flaw shows the
same motion, hand, timing and depth noise as the clean rollout of that seed, plus the
flaw. The modes are scripted for the block pick-and-place (the rollouts ``novaplan
bench world`` draws); other actions leave such a rollout clean, labelled
``flaw_not_applicable``. Labels and parameters go to the sidecar only.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from novaplan_core.sim.flaws import FlawRates

HARD_FLAWS: tuple[str, ...] = ("slight_misplacement", "post_release_drift", "hand_through", "carried_tilt",
                               "short_grasp", "end_occluded", "bent_depth")
"""The subtle modes, in their draw order."""

MISPLACE_RANGE_M = (0.01, 0.03)
"""slight_misplacement: horizontal offset of the end place, metres."""
DRIFT_RANGE_M = (0.015, 0.03)
"""post_release_drift: how far the block slides after the release (to the last frame), metres."""
THROUGH_FRAMES = (3, 6)
"""hand_through: consecutive carry frames (low inclusive, high exclusive) with the hand inside the block."""
TILT_RANGE_DEG = (8.0, 15.0)
"""carried_tilt: the tilt the block reaches by the end of the carry and keeps, degrees."""
SHORT_GAP_RANGE_M = (0.015, 0.025)
"""short_grasp: gap between the closed fingers and the block's face, metres."""
COVER_RANGE_M = (0.05, 0.07)
"""end_occluded: how far toward the camera from its grip point the hovering hand sits, metres."""
BEND_RANGE_M = (0.015, 0.03)
"""bent_depth: depth error at the block's centre (falling off quadratically to 0 at its outline), metres."""


@dataclass(frozen=True)
class HardFlawRates(FlawRates):
    """Per-rollout probabilities of the subtle modes (the gross modes of ``FlawRates`` never drawn).

    Depth holes and flying pixels stay as in the default mix: clean rollouts are as noisy as ever.
    """

    wrong_placement: float = 0.0
    incomplete: float = 0.0
    no_motion: float = 0.0
    wrong_object: float = 0.0
    wrong_direction: float = 0.0
    teleport: float = 0.0
    vanish: float = 0.0
    large_rotation: float = 0.0
    floating_hand: float = 0.0
    occlusion: float = 0.0
    new_object: float = 0.0
    hand_out_of_frame: float = 0.0
    slight_misplacement: float = 0.06
    """The block ends 1-3 cm off the intended place (MISPLACE_RANGE_M)."""
    post_release_drift: float = 0.06
    """After the release the block slides 1.5-3 cm on its own (DRIFT_RANGE_M)."""
    hand_through: float = 0.06
    """For 3-5 carry frames the hand passes into the block (THROUGH_FRAMES)."""
    carried_tilt: float = 0.06
    """The block tilts 8-15 degrees while carried and lands tilted (TILT_RANGE_DEG)."""
    short_grasp: float = 0.06
    """The fingers close 1.5-2.5 cm short of the block, which moves with the hand anyway (SHORT_GAP_RANGE_M)."""
    end_occluded: float = 0.05
    """The hand stays over the block's camera-facing side from the release to the end (COVER_RANGE_M)."""
    bent_depth: float = 0.05
    """The block's generated depth is bent by 1.5-3 cm (BEND_RANGE_M); the rest of the depth is right."""

    def flaw_names(self) -> tuple[str, ...]:
        return HARD_FLAWS


FLAW_MIXES: dict[str, type[FlawRates]] = {"default": FlawRates, "hard": HardFlawRates}
"""Named failure-mode mixes (``novaplan bench world --flaws``)."""


def hard_rng(seed: int) -> np.random.Generator:
    """The random stream of a hard flaw's parameters, apart from the rollout's main stream."""
    return np.random.default_rng([abs(int(seed)), 0x4A2D])


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.asarray(axis, float).reshape(3, 1) * angle)
    return R


@dataclass(frozen=True)
class HardFlaw:
    """One drawn subtle flaw and its parameters; applies itself to a scripted block carry."""

    name: str
    params: dict

    @classmethod
    def draw(cls, name: str, seed: int) -> HardFlaw:
        """Parameters of ``name`` from the seed's own stream (see ``hard_rng``)."""
        if name not in HARD_FLAWS:
            raise ValueError(f"unknown hard flaw {name!r}; known: {list(HARD_FLAWS)}")
        rng = hard_rng(seed)
        ang = float(rng.uniform(0.0, 2 * np.pi))
        direction = [float(np.cos(ang)), float(np.sin(ang))]
        p: dict = {"direction_xy": direction}
        if name == "slight_misplacement":
            p["offset_m"] = float(rng.uniform(*MISPLACE_RANGE_M))
        elif name == "post_release_drift":
            p["distance_m"] = float(rng.uniform(*DRIFT_RANGE_M))
        elif name == "hand_through":
            p["frames"] = int(rng.integers(*THROUGH_FRAMES))
            p["start_share"] = float(rng.uniform(0.2, 0.6))
        elif name == "carried_tilt":
            p["tilt_deg"] = float(rng.uniform(*TILT_RANGE_DEG))
        elif name == "short_grasp":
            p["gap_m"] = float(rng.uniform(*SHORT_GAP_RANGE_M))
        elif name == "end_occluded":
            p["cover_m"] = float(rng.uniform(*COVER_RANGE_M))
        elif name == "bent_depth":
            p["bend_m"] = float(rng.uniform(*BEND_RANGE_M)) * float(rng.choice([-1.0, 1.0]))
        return cls(name, p)

    def goal(self, p_goal: np.ndarray) -> np.ndarray:
        """The (3,) world end place of the block: moved by slight_misplacement, else as given."""
        if self.name != "slight_misplacement":
            return p_goal
        u = np.array([*self.params["direction_xy"], 0.0])
        return p_goal + self.params["offset_m"] * u

    def motion(self, obj_pos: np.ndarray, grasp_pts: np.ndarray, frames: dict[str, int],
               cam_pos: np.ndarray, half_m: float, tip_m: float) -> tuple[np.ndarray, np.ndarray, int]:
        """The block's (T, 3) positions and the hand's (T, 3) grip points with the flaw; and the drift's start.

        Args:
            obj_pos: (T, 3) block centre per frame, world, metres.
            grasp_pts: (T, 3) the hand's grip point per frame (on the block's face while held), world.
            frames: the phase frames ("reach_end", "grasp_end", "place", "release_end").
            cam_pos: (3,) camera position, world.
            half_m: half the block's edge; tip_m: the fingertip radius at the hand's scale, metres.
        """
        obj_pos, grasp_pts = obj_pos.copy(), grasp_pts.copy()
        T = len(obj_pos)
        t_reach, t_grasp, t_place, t_rel = (frames[k] for k in ("reach_end", "grasp_end", "place", "release_end"))
        held = range(t_reach + 1, t_rel + 1)

        def outward(k: int) -> np.ndarray:  # horizontal unit from the block's centre to the grip point
            v = grasp_pts[k] - obj_pos[k]
            v[2] = 0.0
            return v / max(1e-9, float(np.linalg.norm(v)))

        if self.name == "post_release_drift":
            u = np.array([*self.params["direction_xy"], 0.0])
            for k in range(t_rel + 1, T):
                obj_pos[k] += self.params["distance_m"] * u * (k - t_rel) / max(1, T - 1 - t_rel)
        elif self.name == "short_grasp":
            for k in held:
                grasp_pts[k] += self.params["gap_m"] * outward(k)
        elif self.name == "hand_through":
            n = self.params["frames"]
            lo, hi = t_grasp + 4, max(t_grasp + 5, t_place - 3 - n)
            k0 = int(round(lo + self.params["start_share"] * (hi - lo)))
            for k in range(k0, min(k0 + n, t_place)):
                grasp_pts[k] -= (half_m + tip_m) * outward(k)
        elif self.name == "end_occluded":
            g_rel = grasp_pts[t_rel].copy()
            to_cam = cam_pos - obj_pos[t_rel]
            to_cam[2] = 0.0
            to_cam /= max(1e-9, float(np.linalg.norm(to_cam)))
            cover = g_rel + self.params["cover_m"] * to_cam + np.array([0.0, 0.0, -0.02])
            for k in range(t_rel + 1, T):
                s = min(1.0, (k - t_rel) / 2.0)
                grasp_pts[k] = g_rel + (cover - g_rel) * s
        return obj_pos, grasp_pts, t_rel

    def tilt(self, k: int, frames: dict[str, int]) -> np.ndarray:
        """(3, 3) world tilt of the block at frame k (identity unless carried_tilt)."""
        if self.name != "carried_tilt":
            return np.eye(3)
        t_grasp, t_place = frames["grasp_end"], frames["place"]
        s = float(np.clip((k - t_grasp) / max(1, t_place - t_grasp), 0.0, 1.0))
        s = s**3 * (10 - 15 * s + 6 * s**2)
        d = self.params["direction_xy"]
        return _rot(np.array([-d[1], d[0], 0.0]), np.radians(self.params["tilt_deg"]) * s)

    @staticmethod
    def lift_for(R_world_obj: np.ndarray, half_m: float) -> float:
        """How far a cube with orientation ``R_world_obj`` must rise for its lowest corner to rest where its face did."""
        c = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * half_m
        return float(-(c @ R_world_obj.T)[:, 2].min() - half_m)

    def bend_depth(self, depth: np.ndarray, centres_world: np.ndarray, half_m: float,
                   T_world_cam: np.ndarray, fx: float, fy: float, cx: float, cy: float) -> None:
        """bent_depth: in place on (T, H, W) true depth, bend the block's surface (no-op for other flaws).

        The bend is A * (1 - (r / R)^2) at image distance r from the block's projected centre, R the
        projected radius of its corners, on pixels whose depth lies within the block's depth range
        (the hand in front and what lies behind keep theirs).

        Args:
            centres_world: (T, 3) block centre per frame, world, metres.
        """
        if self.name != "bent_depth":
            return
        A = self.params["bend_m"]
        T_cw = np.linalg.inv(T_world_cam)
        H, W = depth.shape[1:]
        vv, uu = np.mgrid[:H, :W]
        offs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * half_m
        for k in range(len(depth)):
            P = (offs + centres_world[k]) @ T_cw[:3, :3].T + T_cw[:3, 3]
            c = centres_world[k] @ T_cw[:3, :3].T + T_cw[:3, 3]
            u, v = fx * P[:, 0] / P[:, 2] + cx, fy * P[:, 1] / P[:, 2] + cy
            uc, vc = fx * c[0] / c[2] + cx, fy * c[1] / c[2] + cy
            R = float(np.max(np.hypot(u - uc, v - vc)))
            r2 = ((uu - uc) ** 2 + (vv - vc) ** 2) / max(R * R, 1e-9)
            d = depth[k]
            on = (r2 < 1.0) & (d >= P[:, 2].min() - 0.005) & (d <= P[:, 2].max() + 0.005)
            d[on] += (A * (1.0 - r2[on])).astype(d.dtype)
