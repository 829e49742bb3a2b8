"""Synthetic camera-visible tabletop clouds for grasp tests and the ``grasp_selection`` benchmark.

World frame = robot base frame, z up, table top at z = 0, metres. A point is kept only if
the front camera sees it: its face points toward the camera and the segment to the camera
crosses no cube. So a block shows its top face and one or two side faces, and the table
has holes under and shadows behind the blocks, as in a real depth image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from novaplan_core.errors import GraspError

CAMERA_POS = np.array([1.05, 0.0, 0.55])
"""Front camera position, world frame, metres (same as ``novaplan_core.sim.scene.CAMERA_POS``)."""
CUBE_SIZE_M = 0.0508
"""Edge of a 2-inch block, metres."""
_CUBE_NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=float)


@dataclass(frozen=True)
class Cube:
    """An axis-aligned-in-z cube resting on (or above) the table."""

    centre: np.ndarray
    """(3,) centre, world frame, metres."""
    yaw: float
    """Rotation about world z, radians."""
    size: float = CUBE_SIZE_M
    """Edge length, metres."""

    @property
    def R(self) -> np.ndarray:
        """(3, 3) rotation cube frame -> world."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    @property
    def face_normals(self) -> np.ndarray:
        """(6, 3) outward face normals, world frame: +x, -x, +y, -y, +z, -z of the cube frame."""
        return _CUBE_NORMALS @ self.R.T

    @property
    def face_centres(self) -> np.ndarray:
        """(6, 3) face centres, world frame, metres."""
        return np.asarray(self.centre, dtype=float) + 0.5 * self.size * self.face_normals


def _occluded(points: np.ndarray, camera: np.ndarray, cubes: tuple[Cube, ...]) -> np.ndarray:
    """(N,) True where the segment from a point to the camera passes through a cube."""
    out = np.zeros(len(points), dtype=bool)
    for cube in cubes:
        o = (points - cube.centre) @ cube.R
        d = (camera - points) @ cube.R
        h = cube.size / 2.0
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-h - o) / d, (h - o) / d
        t_near = np.nanmax(np.minimum(t1, t2), axis=1)
        t_far = np.nanmin(np.maximum(t1, t2), axis=1)
        out |= (t_far >= t_near) & (t_far > 1e-4) & (t_near <= 1.0)
    return out


def visible_cube_points(
    cube: Cube, n_points: int, rng: np.random.Generator, *, camera: np.ndarray = CAMERA_POS,
    occluders: tuple[Cube, ...] = (), noise_m: float = 0.001,
) -> np.ndarray:
    """Points on the cube faces the camera sees, with Gaussian noise.

    Args:
        cube: the cube to sample.
        n_points: how many points to return.
        rng: random generator.
        camera: (3,) camera position, world frame, metres.
        occluders: other cubes that may hide parts of this one.
        noise_m: standard deviation of the per-coordinate noise, metres.

    Returns:
        (n_points, 3) world points, metres.
    """
    h = cube.size / 2.0
    kept: list[np.ndarray] = []
    total = 0
    for _ in range(20):
        face = rng.integers(0, 6, 2 * n_points)
        uv = rng.uniform(-h, h, (2 * n_points, 2))
        local = np.empty((2 * n_points, 3))
        axis = face // 2
        sign = np.where(face % 2 == 0, 1.0, -1.0)
        others = np.array([[1, 2], [0, 2], [0, 1]])[axis]
        rows = np.arange(2 * n_points)
        local[rows, axis] = sign * h
        local[rows, others[:, 0]], local[rows, others[:, 1]] = uv[:, 0], uv[:, 1]
        world = local @ cube.R.T + cube.centre
        normals = _CUBE_NORMALS[face] @ cube.R.T
        facing = np.sum(normals * (camera - world), axis=1) > 0.0
        seen = facing & ~_occluded(world, camera, occluders)
        kept.append(world[seen])
        total += int(seen.sum())
        if total >= n_points:
            break
    pts = np.concatenate(kept)[:n_points]
    if len(pts) < n_points:
        raise GraspError(f"only {len(pts)} of {n_points} cube points are visible from {camera.tolist()}")
    return pts + rng.normal(0.0, noise_m, pts.shape)


def table_points(
    n_points: int, rng: np.random.Generator, *, centre_xy: np.ndarray, half_extent_m: float,
    cubes: tuple[Cube, ...], camera: np.ndarray = CAMERA_POS, noise_m: float = 0.001,
) -> np.ndarray:
    """Visible table-top points (z = 0) in a square around ``centre_xy``, with noise.

    Returns:
        (n_points, 3) world points, metres.
    """
    kept: list[np.ndarray] = []
    total = 0
    for _ in range(20):
        xy = np.asarray(centre_xy) + rng.uniform(-half_extent_m, half_extent_m, (n_points, 2))
        pts = np.c_[xy, np.zeros(n_points)]
        pts = pts[~_occluded(pts, camera, cubes)]
        kept.append(pts)
        total += len(pts)
        if total >= n_points:
            break
    out = np.concatenate(kept)[:n_points]
    return out + rng.normal(0.0, noise_m, out.shape)


@dataclass(frozen=True)
class SyntheticScene:
    """A target block beside a second block on the table, as the camera sees them."""

    object_points: np.ndarray
    """(N, 3) visible points of the target block, world frame, metres."""
    scene_points: np.ndarray
    """(M, 3) visible table and neighbour-block points (without the target), metres."""
    contact_points: np.ndarray
    """(2, 3) fingertip contacts at the centres of two opposite side faces of the target, metres."""
    target: Cube
    neighbour: Cube


def synthetic_scene(
    seed: int, *, target_xy: tuple[float, float] = (0.5, 0.0), target_yaw: float | None = None,
    neighbour_angle: float | None = None, neighbour_distance_m: float = 0.08,
    n_object: int = 2000, n_scene: int = 20000, noise_m: float = 0.001,
) -> SyntheticScene:
    """Build the two-block scene; unspecified yaws and the neighbour's direction are drawn from ``seed``.

    Args:
        seed: random seed.
        target_xy: target block centre on the table, metres.
        target_yaw: target yaw, radians.
        neighbour_angle: direction (world yaw) from target to neighbour centre, radians.
        neighbour_distance_m: centre-to-centre distance, metres.
        n_object: target points.
        n_scene: table plus neighbour points.
        noise_m: per-coordinate noise, metres.
    """
    rng = np.random.default_rng(seed)
    yaw = rng.uniform(0.0, np.pi / 2) if target_yaw is None else target_yaw
    ang = rng.uniform(0.0, 2 * np.pi) if neighbour_angle is None else neighbour_angle
    h = CUBE_SIZE_M / 2.0
    target = Cube(np.array([target_xy[0], target_xy[1], h]), float(yaw))
    offset = neighbour_distance_m * np.array([np.cos(ang), np.sin(ang), 0.0])
    neighbour = Cube(target.centre + offset, float(rng.uniform(0.0, np.pi / 2)))
    obj = visible_cube_points(target, n_object, rng, occluders=(neighbour,), noise_m=noise_m)
    n_nb = n_scene // 10
    nb = visible_cube_points(neighbour, n_nb, rng, occluders=(target,), noise_m=noise_m)
    table = table_points(
        n_scene - n_nb, rng, centre_xy=target.centre[:2] + offset[:2] / 2, half_extent_m=0.2,
        cubes=(target, neighbour), noise_m=noise_m,
    )
    contacts = target.face_centres[[2, 3]]  # the cube-frame +y / -y faces
    return SyntheticScene(obj, np.concatenate([table, nb]), contacts, target, neighbour)


def benchmark_inputs(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inputs of the ``grasp_selection`` benchmark: 2000 object points, 20k scene points.

    Returns:
        (object_points (2000, 3), scene_points (20000, 3), contact_points (2, 3)), world, metres.
    """
    s = synthetic_scene(seed)
    return s.object_points, s.scene_points, s.contact_points
