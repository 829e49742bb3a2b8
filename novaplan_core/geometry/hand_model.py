"""The hand model: a procedural right hand, a 21-joint skeleton (OpenPose order) and a capsule mesh.

Joint order: 0 wrist; thumb 1-4; index 5-8; middle 9-12; ring 13-16; pinky 17-20,
each finger MCP, PIP, DIP, tip (the thumb's four are CMC, MCP, IP, tip).

Hand frame ("palm frame"): origin at the wrist, +x from the wrist toward the
middle MCP, +z the palm normal pointing out of the palm, +y = z x x (toward the
thumb). Lengths are metres for ``scale`` = 1 (an adult hand, ~0.19 m long).
"""

from __future__ import annotations

from collections.abc import Mapping

import mujoco
import numpy as np

FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "pinky")
FINGERTIP_IDS: dict[str, int] = {"thumb": 4, "index": 8, "middle": 12, "ring": 16, "pinky": 20}
MCP_IDS: tuple[int, ...] = (5, 9, 13, 17)
BONES: tuple[tuple[int, int], ...] = tuple(
    (0 if k == 0 else base + k - 1, base + k) for base in (1, 5, 9, 13, 17) for k in range(4)
)
"""(parent, child) joint pairs: the 20 bones of the skeleton."""

# MCP positions in the hand frame, metres, and phalanx lengths (proximal, middle, distal).
_MCP = {
    "index": np.array([0.088, 0.026, 0.0]),
    "middle": np.array([0.092, 0.006, 0.0]),
    "ring": np.array([0.086, -0.013, 0.0]),
    "pinky": np.array([0.076, -0.030, 0.0]),
}
_PHALANX = {
    "index": (0.042, 0.025, 0.020),
    "middle": (0.046, 0.028, 0.021),
    "ring": (0.043, 0.027, 0.020),
    "pinky": (0.034, 0.020, 0.018),
}
_RADIUS = {"thumb": 0.0095, "index": 0.0085, "middle": 0.0088, "ring": 0.0082, "pinky": 0.0072}


def _rot_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix about a unit axis (Rodrigues), via MuJoCo's quaternion utilities."""
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, axis, angle)
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


def hand_joints_local(grip: float, scale: float = 1.0, finger_grips: Mapping[str, float] | None = None) -> np.ndarray:
    """(21, 3) joint positions in the hand frame, metres.

    Args:
        grip: 0 = relaxed open hand, 1 = closed power grip. Fingers flex toward +z.
        scale: isotropic size factor.
        finger_grips: per-finger grip overriding ``grip`` (e.g. {"index": 0.0} with grip 1.1: a
            pointing hand, the other fingers curled); keys from FINGERS.
    """
    over = dict(finger_grips or {})
    if set(over) - set(FINGERS):
        raise ValueError(f"unknown finger(s) {sorted(set(over) - set(FINGERS))}; known: {list(FINGERS)}")
    g = float(np.clip(over.get("thumb", grip), 0.0, 1.2))
    joints = np.zeros((21, 3))
    # Thumb: from the carpal base, abducted toward +y and opposing toward +z as it closes.
    cmc = np.array([0.025, 0.022, 0.012])
    d = np.array([0.55, 0.80, 0.25 + 0.55 * g])
    d /= np.linalg.norm(d)
    bend_axis = np.array([0.0, 0.0, 1.0])
    joints[1] = cmc
    lengths = (0.040, 0.032, 0.026)
    p = cmc
    for k, length in enumerate(lengths):
        d = _rot_about(bend_axis, 0.25 + 0.45 * g) @ d if k > 0 else d
        p = p + length * d
        joints[2 + k] = p
    flex_axis = np.array([0.0, -1.0, 0.0])  # rotating +x toward +z
    for f, base in zip(("index", "middle", "ring", "pinky"), (5, 9, 13, 17)):
        g = float(np.clip(over.get(f, grip), 0.0, 1.2))
        p = _MCP[f].copy()
        joints[base] = p
        d = np.array([1.0, 0.0, 0.0])
        angles = (0.12 + 0.85 * g, 0.15 + 1.05 * g, 0.08 + 0.65 * g)
        for k, (length, a) in enumerate(zip(_PHALANX[f], angles)):
            d = _rot_about(flex_axis, a) @ d
            p = p + length * d
            joints[base + 1 + k] = p
    return joints * scale


def finger_of_bone(bone_index: int) -> str:
    return FINGERS[bone_index // 4]


def palm_capsules(joints: np.ndarray, scale: float = 1.0) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Capsules (from, to, radius) that make the hand's surface: bones plus a palm."""
    caps = []
    for i, (a, b) in enumerate(BONES):
        r = _RADIUS[finger_of_bone(i)] * scale
        if a == 0:  # wrist-to-MCP bones are the palm: thicker
            r = 0.016 * scale
        caps.append((joints[a], joints[b], r))
    for a, b in ((5, 9), (9, 13), (13, 17)):  # knuckle line
        caps.append((joints[a], joints[b], 0.012 * scale))
    caps.append((joints[0] - 0.03 * scale * (joints[9] - joints[0]) / np.linalg.norm(joints[9] - joints[0]),
                 joints[0], 0.022 * scale))  # wrist stub
    return caps


def capsule_mesh(joints: np.ndarray, scale: float = 1.0, segments: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh of the hand surface: ((V, 3) vertices, metres; (F, 3) int faces).

    Each capsule is a cylinder of ``segments`` sides with hemispherical caps
    approximated by one ring each; good enough for projecting a hand mask.
    """
    verts: list[np.ndarray] = []
    faces: list[np.ndarray] = []
    offset = 0
    ang = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    for p0, p1, r in palm_capsules(joints, scale):
        axis = p1 - p0
        length = float(np.linalg.norm(axis))
        if length < 1e-9:
            continue
        z = axis / length
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        ring = np.cos(ang)[:, None] * x + np.sin(ang)[:, None] * y
        rings = [p0 - 0.7 * r * z + 0.7 * r * ring, p0 + r * ring, p1 + r * ring, p1 + 0.7 * r * z + 0.7 * r * ring]
        v = np.concatenate([*rings, [p0 - r * z, p1 + r * z]])
        n = segments
        f = []
        for k in range(3):
            for j in range(n):
                a, b = k * n + j, k * n + (j + 1) % n
                f += [(a, b, b + n), (a, b + n, a + n)]
        for j in range(n):  # end caps as fans
            f.append((4 * n, (j + 1) % n, j))
            f.append((4 * n + 1, 3 * n + j, 3 * n + (j + 1) % n))
        verts.append(v)
        faces.append(np.asarray(f) + offset)
        offset += len(v)
    return np.concatenate(verts), np.concatenate(faces).astype(np.int64)
