"""Replay mode: open a past run directory and scrub through its steps, decisions and executed motion.

``RunReplay`` reads a run directory (NovaPlan's layout: ``events.jsonl``, ``step_NNN/`` with the
observation, the scored grid, the flow, the planned and the executed trajectory) without any UI;
``ReplayPanel`` puts it in the console: a run chooser, a step slider, a time slider over the
step's executed motion (a full FR3 drawn from the logged joints), the step's images and its
decisions as text, the observation's point cloud and the planned EE path in 3D. Replay never
touches the live episode or the operator session.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import mujoco
import numpy as np
import viser

from app.recording import RobotPoser, event_text, read_events
from novaplan_core.atomic import TornArtifact, load_npz, load_rgb
from novaplan_core.camera import CameraIntrinsics
from novaplan_core.errors import ConfigError
from novaplan_core.perception.pointcloud import depth_to_points, transform_points
from novaplan_core.recording_artifacts import OBSERVATION_FILE, read_observation

STEP_IMAGES = ("grid_scored.png", "flow.png", "start.png", "after.png", "selected_rollout/end_frame_rgb.png")
"""Images a step directory may hold, in the order the replay offers them."""
REPLAY_CLOUD_STRIDE = 3
"""Pixel stride of the replayed observation's point cloud (about 34k points at 640x480)."""
REPLAY_ROOT = "/replay"
"""Scene-tree prefix of everything the replay draws (hidden with the replay)."""
NO_RUN = "(choose a run)"
_T = TypeVar("_T")


def list_runs(runs_root: Path) -> list[Path]:
    """Run directories under ``runs_root`` (any depth up to 2, e.g. ``runs/bench_tasks/<id>``), newest first."""
    root = Path(runs_root)
    if not root.is_dir():
        return []
    found = [p.parent for p in root.glob("events.jsonl")] + [p.parent for p in root.glob("*/events.jsonl")]
    found += [p.parent for p in root.glob("*/*/events.jsonl")]
    found = [p for p in set(found) if _inside(root, p)]  # a link out of the runs root is no run of ours
    return sorted(found, key=lambda p: p.stat().st_mtime, reverse=True)


def _inside(root: Path, run_dir: Path) -> bool:
    """True if ``run_dir`` and its ``events.jsonl``, links resolved, lie inside ``root`` (resolved)."""
    try:
        top, d = root.resolve(strict=True), run_dir.resolve(strict=True)
        events = (run_dir / "events.jsonl").resolve(strict=True)
    except (OSError, RuntimeError):  # gone, or a link loop
        return False
    return d.is_relative_to(top) and events.is_relative_to(d)


def _read(load: Callable[[Path], _T], path: Path, torn: list[str]) -> _T | None:
    """``load(path)``, or None when the file is absent or torn (then a line naming it goes to ``torn``)."""
    if not path.is_file():
        return None
    try:
        return load(path)
    except TornArtifact as exc:
        torn.append(str(exc))
        return None


@dataclass
class ReplayStep:
    """One step of a recorded run, as the replay shows it."""

    step: int
    images: dict[str, np.ndarray]
    """Image file name (``STEP_IMAGES``) -> (H, W, 3) uint8 RGB, for those present."""
    lines: list[str]
    """The step's decisions and events as text, in log order."""
    points: np.ndarray | None = None
    """(N, 3) world points of the step's start observation."""
    colors: np.ndarray | None = None
    planned_tcp: np.ndarray | None = None
    """(M, 3) planned TCP positions, world frame."""
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """(K,) executed time stamps, seconds."""
    q: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    """(K, 7) executed arm joints, radians."""
    torn: list[str] = field(default_factory=list)
    """One line per torn or corrupt file of the step that was skipped."""


class RunReplay:
    """A recorded run directory, read step by step.

    Raises:
        ConfigError: ``run_dir`` has no ``events.jsonl``.
    """

    def __init__(self, run_dir: Path | str):
        self.dir = Path(run_dir)
        if not (self.dir / "events.jsonl").is_file():
            raise ConfigError(f"{self.dir} is not a run directory: it has no events.jsonl")
        self.torn: list[str] = []
        """Torn lines of the event log that were skipped (a killed writer), one line of text each."""
        self.events = read_events(self.dir, self.torn)
        dirs = {int(p.name[5:]) for p in self.dir.glob("step_[0-9][0-9][0-9]") if p.name[5:].isdigit()}
        self.steps = sorted(dirs | {int(e.get("step", 0)) for e in self.events if int(e.get("step", 0)) >= 1})

    def summary_lines(self) -> list[str]:
        """Task, goal, seed and outcome, from the log."""
        start = next((e for e in self.events if e.get("kind") == "episode_started"), {})
        done = next((e for e in reversed(self.events) if e.get("kind") == "episode_done"), None)
        out = [f"**{start.get('task', '?')}** (seed {start.get('seed', '?')}): {start.get('goal', '')}"]
        if done is not None:
            out.append(f"outcome: {'success' if done.get('success') else 'failure'}, "
                       f"{done.get('steps_completed')}/{done.get('steps_total')} steps, "
                       f"{done.get('recoveries', 0)} recoveries")
        else:
            out.append("outcome: not finished (no episode_done in the log)")
        out.extend(f"skipped: {line}" for line in self.torn)
        return out

    def step(self, k: int) -> ReplayStep:
        """Everything recorded for step ``k``.

        Raises:
            ConfigError: ``k`` is not one of ``steps``.
        """
        if k not in self.steps:
            raise ConfigError(f"step {k} is not in {self.dir.name}; steps: {self.steps}")
        sd = self.dir / f"step_{k:03d}"
        torn: list[str] = []
        images = {name: img for name in STEP_IMAGES if (img := _read(load_rgb, sd / name, torn)) is not None}
        lines = [t[2] for e in self.events if int(e.get("step", 0)) == k and (t := event_text(e)) is not None]
        out = ReplayStep(k, images, lines, torn=torn)
        obs = _read(lambda p: read_observation(p.parent), sd / OBSERVATION_FILE, torn)
        if obs is not None:
            K = obs.K
            intr = CameraIntrinsics(fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]),
                                    width=obs.width, height=obs.height)
            pts, uv = depth_to_points(obs.depth, intr, stride=REPLAY_CLOUD_STRIDE)
            out.points = transform_points(obs.T_world_cam, pts).astype(np.float32)
            rgb = images.get("start.png")
            out.colors = (rgb[uv[:, 1], uv[:, 0]] if rgb is not None and rgb.shape[:2] == obs.depth.shape
                          else np.full((len(pts), 3), 200, np.uint8))
        traj = _read(load_npz, sd / "trajectory.npz", torn)
        if traj is not None and "Ts_world_tcp" in traj:
            out.planned_tcp = np.asarray(traj["Ts_world_tcp"])[:, :3, 3]
        executed = _read(load_npz, sd / "executed.npz", torn)
        if executed is not None and {"t", "q"} <= set(executed):
            out.t, out.q = np.asarray(executed["t"]), np.asarray(executed["q"])
        out.lines.extend(f"skipped: {line}" for line in torn)
        return out


class ReplayRobot:
    """The FR3 drawn from its visual meshes at recorded joints (``recording.RobotPoser``)."""

    def __init__(self, server: viser.ViserServer, model: mujoco.MjModel, root: str = f"{REPLAY_ROOT}/robot"):
        self.poser = RobotPoser(model)
        self._handles: dict[str, viser.MeshHandle] = {}
        for name, (V, F, C) in self.poser.meshes().items():
            rgb = (int(C[0, 0]), int(C[0, 1]), int(C[0, 2]))
            self._handles[name] = server.scene.add_mesh_simple(
                f"{root}/{name}", V.astype(np.float32), F.astype(np.uint32), color=rgb, opacity=0.85,
                cast_shadow=False, receive_shadow=False)
        T0 = self.poser.T_world_link0
        if "fr3_link0" in self._handles:
            self._place("fr3_link0", T0)

    def _place(self, name: str, T: np.ndarray) -> None:
        h = self._handles[name]
        h.position = np.asarray(T[:3, 3], dtype=np.float64)
        h.wxyz = _wxyz(T[:3, :3])

    def set_q(self, q: np.ndarray, gripper: float = 0.04) -> None:
        """Pose every link at arm joints ``q`` (7,) and finger half-opening ``gripper`` (metres)."""
        poses = self.poser.poses(np.asarray(q, float)[None], np.array([gripper]))
        for name, Ts in poses.items():
            if name in self._handles:
                self._place(name, Ts[0])

    def set_visible(self, visible: bool) -> None:
        for h in self._handles.values():
            h.visible = visible


def _wxyz(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    return q


class ReplayPanel:
    """The console's replay folder: choose a run, scrub its steps and its executed motion.

    Args:
        server: the console's viser server.
        runs_root: where run directories are listed from.
        model: a compiled scene with the FR3 (for the replayed arm).
    """

    def __init__(self, server: viser.ViserServer, runs_root: Path, model: mujoco.MjModel):
        self._server = server
        self._runs_root = Path(runs_root)
        self._model = model
        self.replay: RunReplay | None = None
        self.current: ReplayStep | None = None
        self._robot: ReplayRobot | None = None
        self._cloud: viser.PointCloudHandle | None = None
        self._path: viser.SceneNodeHandle | None = None
        gui = server.gui
        with gui.add_folder("Replay", expand_by_default=False):
            self.run = gui.add_dropdown("Run", (NO_RUN,), hint="A past run directory under --runs-dir.")
            self.refresh = gui.add_button("Refresh runs")
            self.open = gui.add_button("Open run")
            self.summary = gui.add_markdown("")
            self.step = gui.add_slider("Step", min=1, max=2, step=1, initial_value=1, disabled=True)
            self.time = gui.add_slider("Time (s)", min=0.0, max=1.0, step=0.05, initial_value=0.0, disabled=True)
            self.image_name = gui.add_dropdown("Image", STEP_IMAGES, initial_value=STEP_IMAGES[0])
            self.image = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="step image")
            self.decisions = gui.add_markdown("")
            self.show = gui.add_checkbox("Show replay in 3D", True)
        self.refresh.on_click(lambda _: None if self.list_runs() else None)
        self.open.on_click(lambda _: self._open_selected())
        self.step.on_update(lambda _: self.show_step(int(self.step.value)))
        self.time.on_update(lambda _: None if self.show_time(float(self.time.value)) is None else None)
        self.image_name.on_update(lambda _: self._show_image())
        self.show.on_update(lambda _: self._set_visible(bool(self.show.value)))
        self.list_runs()

    def list_runs(self) -> list[Path]:
        """Fill the run chooser (newest first)."""
        runs = list_runs(self._runs_root)
        names = tuple(str(p.relative_to(self._runs_root)) for p in runs) or (NO_RUN,)
        self.run.options = names
        return runs

    def _open_selected(self) -> None:
        # The dropdown's value comes from any connected browser, which may send any string: only a
        # name the chooser lists now (a run under --runs-dir, links resolved) is opened.
        name = str(self.run.value)
        if name == NO_RUN:
            return
        runs = {str(p.relative_to(self._runs_root)): p for p in list_runs(self._runs_root)}
        if name not in runs:
            self.summary.content = f"Not a run under --runs-dir: {name[:120]!r}. Press *Refresh runs*."
            return
        self.load(runs[name])

    def load(self, run_dir: Path | str) -> RunReplay:
        """Open a run directory and show its first step.

        Raises:
            ConfigError: not a run directory under the runs root (links resolved), or it has no steps.
        """
        if not _inside(self._runs_root, Path(run_dir)):
            raise ConfigError(f"{run_dir} is not a run directory under the runs root {self._runs_root}")
        replay = RunReplay(run_dir)
        if not replay.steps:
            raise ConfigError(f"{replay.dir} has no steps to replay")
        self.replay = replay
        self.summary.content = "\n\n".join(replay.summary_lines())
        lo, hi = replay.steps[0], replay.steps[-1]
        self.step.min, self.step.max = lo, max(hi, lo + 1)  # viser needs max > min
        self.step.disabled = False
        if self._robot is None:
            self._robot = ReplayRobot(self._server, self._model)
        self.step.value = lo  # type: ignore[misc]  # viser types the setter via its props mixin
        self.show_step(lo)
        return replay

    def show_step(self, k: int) -> None:
        """Show step ``k`` of the open run (nothing if it was not recorded)."""
        if self.replay is None or k not in self.replay.steps:
            return
        s = self.replay.step(k)
        self.current = s
        self.decisions.content = "\n".join(f"- {line}" for line in s.lines) or "(no events)"
        self._show_image()
        scene = self._server.scene
        if s.points is not None and s.colors is not None:
            self._cloud = scene.add_point_cloud(f"{REPLAY_ROOT}/cloud", s.points, s.colors, point_size=0.003)
        if s.planned_tcp is not None and len(s.planned_tcp) > 1:
            seg = np.stack([s.planned_tcp[:-1], s.planned_tcp[1:]], axis=1).astype(np.float32)
            self._path = scene.add_line_segments(f"{REPLAY_ROOT}/planned_path", seg, colors=(255, 140, 0),
                                                 thickness=3.0)
        if len(s.t) > 1:
            self.time.min, self.time.max = 0.0, max(float(s.t[-1] - s.t[0]), 0.05)
            self.time.disabled = False
            self.time.value = 0.0  # type: ignore[misc]
        else:
            self.time.disabled = True
        self.show_time(0.0)

    def show_time(self, t_s: float) -> np.ndarray | None:
        """Pose the replayed arm at ``t_s`` seconds into the step's executed motion; returns that q."""
        s = self.current
        if s is None or len(s.q) == 0 or self._robot is None:
            return None
        i = int(np.clip(np.searchsorted(s.t - s.t[0], t_s), 0, len(s.q) - 1))
        self._robot.set_q(s.q[i])
        return s.q[i]

    def _show_image(self) -> None:
        s = self.current
        if s is None:
            return
        img = s.images.get(str(self.image_name.value))
        if img is None and s.images:
            img = next(iter(s.images.values()))
        if img is not None:
            self.image.image = img

    def _set_visible(self, visible: bool) -> None:
        for h in (self._cloud, self._path):
            if h is not None:
                h.visible = visible
        if self._robot is not None:
            self._robot.set_visible(visible)


__all__ = ["NO_RUN", "STEP_IMAGES", "ReplayPanel", "ReplayRobot", "ReplayStep", "RunReplay", "list_runs"]
