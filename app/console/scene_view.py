"""The 3D view: the live MuJoCo scene mirrored by mjviser, plus the step's overlays.

Overlays, all in the world (robot base) frame:
- the camera point cloud, back-projected from the latest observation's depth;
- the camera frustum with a thumbnail of the colour image;
- the grounding's scene point cloud (what the motion planner saw);
- the planned TCP path as a curve with a few pose axes along it.
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import mujoco
import numpy as np
import viser
import viser.transforms as vtf
from mjviser import ViserMujocoScene

from app.console.observed_arm import MirroredWorld
from novaplan_core.types import Observation

MAX_CLOUD_POINTS = 30_000
"""Camera points sent to the browser per observation (subsampled evenly)."""
PATH_AXES = 8
"""TCP pose axes drawn along the planned path."""
THUMBNAIL_STRIDE = 4
"""Pixel stride of the colour thumbnail shown on the camera frustum."""


def depth_to_world_points(obs: Observation, max_points: int = MAX_CLOUD_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Back-project the valid depth pixels of ``obs`` into the world frame.

    Args:
        obs: The observation; ``depth`` (H, W) float32 metres, 0 where invalid.
        max_points: Upper bound on the points returned; valid pixels are taken on
            a square pixel grid so the cloud stays uniform over the image.

    Returns:
        points: (N, 3) float32, metres, world frame.
        colors: (N, 3) uint8 RGB of the same pixels.
    """
    depth = np.asarray(obs.depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W); got shape {depth.shape}")
    if max_points < 1:
        raise ValueError(f"max_points={max_points} must be >= 1")
    valid = np.isfinite(depth) & (depth > 0.0)
    # A square pixel stride keeps the cloud a regular grid; striding the flat index
    # list instead leaves moire bands across the table.
    stride = max(1, int(np.ceil(np.sqrt(np.count_nonzero(valid) / max_points))))
    grid = np.zeros_like(valid)
    grid[::stride, ::stride] = True
    v, u = np.nonzero(valid & grid)
    if u.size > max_points:
        keep = np.linspace(0, u.size - 1, max_points).astype(np.int64)
        u, v = u[keep], v[keep]
    z = depth[v, u]
    k = obs.intrinsics
    p_cam = np.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], axis=1)
    T = np.asarray(obs.T_world_cam, dtype=np.float64)
    p_world = p_cam @ T[:3, :3].T + T[:3, 3]
    return p_world.astype(np.float32), np.asarray(obs.rgb)[v, u].astype(np.uint8)


def flatten_textures_of_primitives(model: mujoco.MjModel) -> list[int]:
    """Give the materials of textured primitive geoms (boxes, spheres, ...) their texture's mean colour.

    mjviser draws a primitive geom in its material's flat ``mat_rgba``: a block whose colour
    lives in its texture (``mat_rgba`` white) would show white, the four blocks alike. This
    sets ``mat_rgba[:3]`` to the texture's mean RGB times the material's own, in place (call
    it on the console's private copy of the model, never on the one the camera renders).

    Returns:
        The material IDs changed.
    """
    changed = []
    primitive = model.geom_type != mujoco.mjtGeom.mjGEOM_MESH
    for mat in sorted({int(m) for m in model.geom_matid[primitive] if m >= 0}):
        texids = [int(t) for t in np.atleast_1d(model.mat_texid[mat]) if t >= 0]
        if not texids:
            continue
        t = texids[0]
        n = int(model.tex_height[t] * model.tex_width[t] * model.tex_nchannel[t])
        if n == 0 or model.tex_nchannel[t] < 3:
            continue
        pixels = np.asarray(model.tex_data[model.tex_adr[t]:model.tex_adr[t] + n], dtype=np.float64)
        mean_rgb = pixels.reshape(-1, int(model.tex_nchannel[t]))[:, :3].mean(axis=0) / 255.0
        model.mat_rgba[mat, :3] = np.clip(model.mat_rgba[mat, :3] * mean_rgb, 0.0, 1.0)
        changed.append(mat)
    return changed


def _distinct_points(points: np.ndarray, min_step_m: float = 1e-3) -> np.ndarray:
    """Drop points closer than ``min_step_m`` to the previous kept one.

    A centripetal Catmull-Rom spline through repeated points (the TCP dwelling
    while the gripper closes) degenerates and the browser draws nothing.
    """
    kept = [points[0]]
    for p in points[1:]:
        if np.linalg.norm(p - kept[-1]) >= min_step_m:
            kept.append(p)
    return np.asarray(kept)


class SceneView:
    """Owns every scene-tree node of the console (robot mirror and overlays)."""

    def __init__(self, server: viser.ViserServer, world: MirroredWorld):
        self._server = server
        self._world = world
        # mjviser rescales the model's visual options in place; give it a private copy
        # so the episode's offscreen camera keeps rendering the model it was built for.
        self._model = copy.deepcopy(world.model)
        flatten_textures_of_primitives(self._model)  # the blocks in their colours, not white
        self._snapshot = mujoco.MjData(self._model)
        server.scene.set_up_direction("+z")
        server.initial_camera.position = (1.45, -0.95, 0.85)
        server.initial_camera.look_at = (0.40, 0.0, 0.10)
        self.mujoco = ViserMujocoScene(server, self._model, num_envs=1)
        # Overlays are drawn in the world frame: keep mjviser from recentring the
        # scene on the first moving body.
        self.mujoco.camera_tracking_enabled = False
        self._cloud: viser.PointCloudHandle | None = None
        self._frustum: viser.CameraFrustumHandle | None = None
        self._grounded_cloud: viser.PointCloudHandle | None = None
        self._path: viser.SplineCatmullRomHandle | None = None
        self._path_axes: viser.BatchedAxesHandle | None = None
        self._cloud_colors: np.ndarray | None = None
        self.T_world_cam = np.eye(4)
        """(4, 4) camera pose of the latest observation, world frame."""
        self._stale_label: viser.LabelHandle | None = None
        self.cloud_stale = False
        """True once the arm moved after the cloud's observation (the cloud is greyed and labelled)."""
        self.visible = {"cloud": True, "grounded_cloud": False, "path": True}
        self.sync_robot()

    def sync_robot(self) -> None:
        """Copy the live body poses (under ``world.lock``) and redraw the robot and blocks."""
        snap, live = self._snapshot, self._world.data
        with self._world.lock:
            np.copyto(snap.qpos, live.qpos)
            np.copyto(snap.xpos, live.xpos)
            np.copyto(snap.xmat, live.xmat)
            if self._model.nmocap:
                np.copyto(snap.mocap_pos, live.mocap_pos)
                np.copyto(snap.mocap_quat, live.mocap_quat)
        self.mujoco.update_from_mjdata(snap)

    def show_observation(self, obs: Observation) -> None:
        """Camera point cloud and frustum (with a thumbnail) from one observation."""
        points, colors = depth_to_world_points(obs)
        T = np.asarray(obs.T_world_cam, dtype=np.float64)
        wxyz = vtf.SO3.from_matrix(T[:3, :3]).wxyz
        k = obs.intrinsics
        fov_y = 2.0 * float(np.arctan2(k.height / 2.0, k.fy))
        thumb = np.ascontiguousarray(np.asarray(obs.rgb)[::THUMBNAIL_STRIDE, ::THUMBNAIL_STRIDE])
        self._cloud_colors = colors
        self.cloud_stale = False
        self.T_world_cam = T
        with self._server.atomic():
            if self._stale_label is not None:
                self._stale_label.remove()
                self._stale_label = None
            self._cloud = self._server.scene.add_point_cloud(
                "/camera/cloud",
                points,
                colors,
                point_size=0.007,
                point_shape="square",
                visible=self.visible["cloud"],
            )
            self._frustum = self._server.scene.add_camera_frustum(
                "/camera/frustum",
                fov=fov_y,
                aspect=k.width / k.height,
                scale=0.12,
                thickness=0.003,
                color=(40, 120, 220),
                image=thumb,
                format="jpeg",
                jpeg_quality=80,
                wxyz=wxyz,
                position=T[:3, 3],
            )

    def mark_cloud_stale(self, step: int) -> None:
        """The arm moved since the cloud's observation: grey the cloud out and label it with its step.

        Between the motion's end and the verification (whose post-motion observation replaces
        the cloud, ``show_observation``) the pre-motion points stay, visibly from before.
        """
        if self._cloud is None or self._cloud_colors is None or self.cloud_stale:
            return
        grey = (0.35 * self._cloud_colors.astype(np.float32) + 0.65 * 170.0).astype(np.uint8)
        self.cloud_stale = True
        with self._server.atomic():
            self._cloud.colors = grey
            pts = np.asarray(self._cloud.points, dtype=np.float64).reshape(-1, 3)
            centre = pts.mean(axis=0) if len(pts) else np.zeros(3)
            self._stale_label = self._server.scene.add_label(
                "/camera/cloud_stale", f"camera cloud from before step {step}'s motion",
                position=(float(centre[0]), float(centre[1]), float(centre[2]) + 0.15),
                visible=self.visible["cloud"])

    def show_path(self, Ts_world_tcp: np.ndarray | None) -> None:
        """Draw the planned TCP path (replacing the previous one).

        Args:
            Ts_world_tcp: (N, 4, 4) planned TCP poses, world frame, metres.
        """
        with self._server.atomic():
            self.clear_path()
            if Ts_world_tcp is None:
                return
            Ts = np.asarray(Ts_world_tcp, dtype=np.float64).reshape(-1, 4, 4)
            if Ts.shape[0] < 2:
                return
            positions = Ts[:, :3, 3]
            curve = _distinct_points(positions)
            if curve.shape[0] >= 2:
                self._path = self._server.scene.add_spline_catmull_rom(
                    "/grounding/tcp_path",
                    curve,
                    thickness=0.006,
                    color=(255, 0, 200),
                    visible=self.visible["path"],
                )
            pick = np.unique(np.linspace(0, Ts.shape[0] - 1, PATH_AXES).astype(np.int64))
            self._path_axes = self._server.scene.add_batched_axes(
                "/grounding/tcp_axes",
                batched_wxyzs=vtf.SO3.from_matrix(Ts[pick, :3, :3]).wxyz,
                batched_positions=positions[pick],
                axes_length=0.04,
                axes_radius=0.003,
                visible=self.visible["path"],
            )

    def show_grounded_cloud(self, points_world: np.ndarray | None, colors: np.ndarray | None) -> None:
        """Draw the scene cloud the plan was grounded on (hidden unless its layer is on).

        Args:
            points_world: (M, 3) scene points, world frame, metres.
            colors: (M, 3) uint8 colours of ``points_world``, or None for one flat colour.
        """
        if points_world is None or len(points_world) == 0:
            return
        pts = np.asarray(points_world, dtype=np.float32).reshape(-1, 3)
        idx = np.arange(pts.shape[0])
        if pts.shape[0] > MAX_CLOUD_POINTS:
            # Unordered input: a fixed random subset avoids striding artefacts.
            idx = np.sort(np.random.default_rng(0).choice(pts.shape[0], MAX_CLOUD_POINTS, replace=False))
        cols: np.ndarray | tuple[int, int, int] = (230, 140, 40)
        if colors is not None and len(colors) == pts.shape[0]:
            cols = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)[idx]
        self._grounded_cloud = self._server.scene.add_point_cloud(
            "/grounding/cloud",
            pts[idx],
            cols,
            point_size=0.006,
            visible=self.visible["grounded_cloud"],
        )

    def clear_path(self) -> None:
        """Remove the planned path (a new step is being planned)."""
        for handle in (self._path, self._path_axes):
            if handle is not None:
                handle.remove()
        self._path = self._path_axes = None

    def set_visible(self, layer: str, visible: bool) -> None:
        """Show or hide one overlay layer: "cloud", "grounded_cloud" or "path"."""
        if layer not in self.visible:
            raise ValueError(f"unknown layer {layer!r}; known: {sorted(self.visible)}")
        self.visible[layer] = visible
        handles = {
            "cloud": (self._cloud, self._frustum, self._stale_label),
            "grounded_cloud": (self._grounded_cloud,),
            "path": (self._path, self._path_axes),
        }[layer]
        for handle in handles:
            if handle is not None:
                handle.visible = visible


def add_layer_controls(server: viser.ViserServer, view: SceneView) -> None:
    """Add a collapsed "Layers" folder with one checkbox per overlay of ``view``."""
    labels = {"cloud": "Camera point cloud", "grounded_cloud": "Grounding point cloud", "path": "Planned TCP path"}
    with server.gui.add_folder("Layers", expand_by_default=False):
        for layer, label in labels.items():
            box = server.gui.add_checkbox(label, view.visible[layer])
            box.on_update(_layer_toggle(view, layer))


def _layer_toggle(view: SceneView, layer: str) -> Callable[[viser.GuiEvent[viser.GuiCheckboxHandle]], None]:
    """Checkbox callback that shows or hides ``layer`` of ``view``."""

    def toggle(event: viser.GuiEvent[viser.GuiCheckboxHandle]) -> None:
        view.set_visible(layer, bool(event.target.value))

    return toggle
