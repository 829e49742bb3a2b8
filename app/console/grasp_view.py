"""3D overlays of the grasp and motion decisions: grasp candidates coloured by score, the motion's ghost arm.

Candidates are drawn the way grasp tools draw them: a thin gripper wireframe per grasp (a
stem along the approach, the palm bar across the opening, two fingers), every wireframe
of a group in ONE batched line-segment primitive. The kept ones are coloured by their
S_total from red (lowest of the set) through yellow to green (highest), only the best
``top_k`` by default; the filtered-out ones in grey on request; the selected one thick
and magenta on top. A line primitive cannot be clicked in viser, so each kept wireframe
carries a small knob at its palm (one batched mesh, same colours): clicking a knob
reports that candidate's index (viser sends the instance index of a clicked batched mesh).

The ghost arm is a cheap stand-in for a second FR3 mirror: the arm's joint anchors and
the TCP at a few key joint configurations of the planned trajectory (where the gripper
closes and where it opens again; the motion itself ends back at the park pose), as
translucent stick figures with a gripper at the end.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np
import viser
import viser.transforms as vtf

from app.console.observed_arm import MirroredWorld
from novaplan_core.grasping.gripper_model import BOX_HALVES, PAD_HALF, box_centres

MAX_DRAWN = 500
"""Most candidates drawn per group (kept: the best by score; filtered: an even sample)."""
TOP_K_DEFAULT = 30
"""Kept candidates drawn by default (the best by score); the grasp panel's slider shows more."""
WIRE_THICKNESS_M = 0.0015
"""Line thickness of a candidate's wireframe, metres (world units)."""
SELECTED_THICKNESS_M = 0.004
"""Line thickness of the selected candidate's wireframe, metres."""
KNOB_RADIUS_M = 0.005
"""Radius of the clickable knob at each kept wireframe's palm, metres."""
GREY = (150, 150, 150)
SELECTED_MAGENTA = (255, 0, 255)
"""Colour of the selected wireframe: apart from the red-yellow-green score scale and from the blue block."""
GHOST_CYAN = (80, 220, 255)

_BASE_PALM_Z = box_centres(0.06)[0, 4, 2] + BOX_HALVES[4, 2]
"""z of the palm (the housing's finger-side face), gripper frame, metres."""
_BASE_COUPLING_Z = _BASE_PALM_Z - 0.04
"""z where a wireframe's stem starts (4 cm behind the palm), gripper frame, metres."""
_BOX_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
_BOX_FACES = np.array([
    [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
    [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],
], dtype=np.uint32)


def gripper_mesh(opening_m: float = 0.06) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float32 vertices and (F, 3) uint32 faces of the gripper's box model, gripper frame, metres."""
    verts, faces = [], []
    for k, (c, half) in enumerate(zip(box_centres(opening_m)[0], BOX_HALVES)):
        verts.append(c + _BOX_CORNERS * half)
        faces.append(_BOX_FACES + 8 * k)
    return np.concatenate(verts).astype(np.float32), np.concatenate(faces).astype(np.uint32)


def gripper_wireframe(opening_m: float = 0.06) -> np.ndarray:
    """(4, 2, 3) float32 line segments of a parallel-jaw gripper, gripper frame, metres.

    The TCP is the origin (between the pads), +z the approach, +x the opening: a stem from
    the coupling to the palm, the palm bar across the opening, two fingers to the pad tips.
    """
    half = 0.5 * float(opening_m)
    palm_z = float(_BASE_PALM_Z)
    tip_z = float(PAD_HALF[2])
    base_z = float(_BASE_COUPLING_Z)
    return np.array([
        [[0.0, 0.0, base_z], [0.0, 0.0, palm_z]],
        [[-half, 0.0, palm_z], [half, 0.0, palm_z]],
        [[-half, 0.0, palm_z], [-half, 0.0, tip_z]],
        [[half, 0.0, palm_z], [half, 0.0, tip_z]],
    ], dtype=np.float32)


def wireframes_world(Ts_world_tcp: np.ndarray, wire_g: np.ndarray) -> np.ndarray:
    """(G * S, 2, 3) float32 segments of ``wire_g`` (S, 2, 3), gripper frame, placed at each (G, 4, 4) pose."""
    Ts = np.asarray(Ts_world_tcp, dtype=np.float64).reshape(-1, 4, 4)
    pts = np.einsum("gij,skj->gski", Ts[:, :3, :3], wire_g.astype(np.float64)) + Ts[:, None, None, :3, 3]
    return pts.reshape(-1, 2, 3).astype(np.float32)


def score_legend_html(lo: float, hi: float) -> str:
    """An HTML colour bar from red (``lo``) through yellow to green (``hi``) with both scores written."""
    return ("<div style='font-size:0.8em'>S_total of the drawn grasps"
            "<div style='height:10px;border-radius:3px;margin:2px 0;"
            "background:linear-gradient(to right,rgb(230,0,34),rgb(230,230,34),rgb(0,230,34))'></div>"
            f"<div style='display:flex;justify-content:space-between'><span>{lo:.3f}</span>"
            f"<span>{hi:.3f}</span></div>"
            "<span style='color:rgb(255,0,255)'>&#9632;</span> selected &nbsp; "
            "<span style='color:rgb(150,150,150)'>&#9632;</span> filtered out (on request)</div>")


def score_colors(scores: np.ndarray) -> np.ndarray:
    """(N, 3) uint8: red for the lowest score of the batch through yellow to green for the highest."""
    s = np.asarray(scores, dtype=np.float64)
    if s.size == 0:
        return np.zeros((0, 3), np.uint8)
    span = float(s.max() - s.min())
    t = (s - s.min()) / span if span > 1e-12 else np.ones_like(s)
    r = np.where(t < 0.5, 1.0, 2.0 * (1.0 - t))
    g = np.where(t < 0.5, 2.0 * t, 1.0)
    return (np.stack([r, g, np.full_like(t, 0.15)], axis=1) * 230).astype(np.uint8)


def _poses(Ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    Ts = np.asarray(Ts, dtype=np.float64).reshape(-1, 4, 4)
    return vtf.SO3.from_matrix(Ts[:, :3, :3]).wxyz.astype(np.float32), Ts[:, :3, 3].astype(np.float32)


class GraspView:
    """The grasp candidates of the pending grasp choice, and the planned motion's ghost arm."""

    def __init__(self, server: viser.ViserServer, world: MirroredWorld):
        self._server = server
        self._world = world
        self._verts, self._faces = gripper_mesh()
        self._wire = gripper_wireframe()
        self._kept: viser.LineSegmentsHandle | None = None
        self._knobs: viser.BatchedMeshHandle | None = None
        self._filtered: viser.LineSegmentsHandle | None = None
        self._chosen: viser.LineSegmentsHandle | None = None
        self._kept_index = np.zeros(0, np.int64)
        """Candidate index of each kept instance drawn (best first)."""
        self._ranked = np.zeros(0, np.int64)
        """Candidate index of every kept candidate, best first (up to MAX_DRAWN)."""
        self._Ts = np.zeros((0, 4, 4))
        """(G, 4, 4) T_world_tcp of every candidate of the set shown."""
        self._scores = np.zeros(0)
        """(G,) S_total of every candidate of the set shown."""
        self._gone = np.zeros(0, np.int64)
        self._ghost: list[Any] = []
        self.show_filtered = False
        self.top_k = TOP_K_DEFAULT
        """How many of the best kept candidates are drawn."""
        self.selected: int | None = None
        """Candidate index drawn as selected (magenta, thick), None for none or the top-down fallback."""
        self.on_pick: Callable[[int, Any], None] | None = None
        """Called with (candidate index, viser click event) when a kept candidate is clicked."""
        self._ghost_data = mujoco.MjData(world.model)

    # -- grasp candidates ---------------------------------------------------------------------

    def show_candidates(self, choice: Any) -> dict[str, int]:
        """Draw the candidates of a ``GraspChoice``; returns how many were drawn per group."""
        self.clear_candidates()
        cands, sel = getattr(choice, "candidates", None), getattr(choice, "selection", None)
        if cands is None or sel is None or len(cands) == 0:
            return {"kept": 0, "filtered": 0}
        scores = np.asarray(sel.scores, dtype=np.float64)
        removed = np.array([r is not None for r in sel.removed_by])
        kept = np.nonzero(~removed)[0]
        self._ranked = kept[np.argsort(-scores[kept], kind="stable")][:MAX_DRAWN]
        gone = np.nonzero(removed)[0]
        if gone.size > MAX_DRAWN:
            gone = gone[np.linspace(0, gone.size - 1, MAX_DRAWN).astype(np.int64)]
        self._gone = gone
        self._Ts = np.asarray(cands.Ts_world_tcp, dtype=np.float64)
        self._scores = scores
        index = getattr(choice, "index", None)
        with self._server.atomic():
            self._draw_kept()
            if gone.size:
                self._filtered = self._server.scene.add_line_segments(
                    "/grasps/filtered", wireframes_world(self._Ts[gone], self._wire), colors=GREY,
                    thickness=WIRE_THICKNESS_M, visible=self.show_filtered)
            self.select(int(index) if index is not None else None,
                        fallback=getattr(getattr(choice, "grasp", None), "T_world_tcp", None))
        return self.drawn()

    def drawn(self) -> dict[str, int]:
        """How many candidates are drawn per group ("kept", "filtered")."""
        return {"kept": int(self._kept_index.size), "filtered": int(self._gone.size)}

    def score_range(self) -> tuple[float, float] | None:
        """(lowest, highest) S_total of the kept candidates drawn, None when none is drawn."""
        if self._kept_index.size == 0:
            return None
        s = self._scores[self._kept_index]
        return float(s.min()), float(s.max())

    def score_of(self, index: int) -> float | None:
        """S_total of candidate ``index`` of the set shown, None if out of range."""
        return float(self._scores[index]) if 0 <= index < self._scores.size else None

    def rank_of(self, index: int) -> int | None:
        """1-based rank of candidate ``index`` among the kept ones by score, None if it was filtered out."""
        hits = np.nonzero(self._ranked == index)[0]
        return int(hits[0]) + 1 if hits.size else None

    def next_kept(self, index: int) -> int | None:
        """The kept candidate ranked right after ``index`` (the best after the last), None when none is kept."""
        if self._ranked.size == 0:
            return None
        rank = self.rank_of(index)
        return int(self._ranked[rank % self._ranked.size]) if rank is not None else int(self._ranked[0])

    def set_top_k(self, k: int) -> None:
        """Draw the best ``k`` kept candidates (at least 1, at most MAX_DRAWN)."""
        self.top_k = int(min(max(k, 1), MAX_DRAWN))
        if self._ranked.size:
            with self._server.atomic():
                self._draw_kept()

    def _draw_kept(self) -> None:
        for handle in (self._kept, self._knobs):
            if handle is not None:
                handle.remove()
        self._kept = self._knobs = None
        kept = self._ranked[: self.top_k]
        self._kept_index = kept
        if not kept.size:
            return
        colors = score_colors(self._scores[kept])
        seg_colors = np.repeat(colors[:, None, None, :], len(self._wire), axis=1)
        seg_colors = np.broadcast_to(seg_colors, (kept.size, len(self._wire), 2, 3)).reshape(-1, 2, 3)
        Ts = self._Ts[kept]
        self._kept = self._server.scene.add_line_segments(
            "/grasps/kept", wireframes_world(Ts, self._wire), colors=np.ascontiguousarray(seg_colors),
            thickness=WIRE_THICKNESS_M)
        palm = _palm_centres(Ts)
        self._knobs = self._server.scene.add_batched_meshes_simple(
            "/grasps/knobs", *_sphere(KNOB_RADIUS_M), np.tile([1.0, 0, 0, 0], (kept.size, 1)).astype(np.float32),
            palm.astype(np.float32), batched_colors=colors, cast_shadow=False, receive_shadow=False, lod="off")
        self._knobs.on_click(self._clicked)

    def knobs(self) -> tuple[np.ndarray, np.ndarray]:
        """The click targets: (K,) candidate index and (K, 3) knob centre of each kept wireframe drawn.

        Knob centres are the palms' centres, world frame, metres (best candidate first).
        """
        return self._kept_index.copy(), _palm_centres(self._Ts[self._kept_index]).astype(np.float64)

    def select(self, index: int | None, *, fallback: np.ndarray | None = None) -> None:
        """Draw candidate ``index`` as the selected one (or the pose ``fallback`` (4, 4) when index is None)."""
        pose = self.candidate_pose(index) if index is not None else None
        self.selected = index if pose is not None else None
        self.mark_chosen(pose if pose is not None else fallback)

    def mark_chosen(self, T_world_tcp: np.ndarray | None) -> None:
        """Draw (or move) the highlighted gripper at ``T_world_tcp`` (4, 4), world frame."""
        if self._chosen is not None:
            self._chosen.remove()
            self._chosen = None
        if T_world_tcp is None:
            return
        self._chosen = self._server.scene.add_line_segments(
            "/grasps/chosen", wireframes_world(np.asarray(T_world_tcp), self._wire), colors=SELECTED_MAGENTA,
            thickness=SELECTED_THICKNESS_M)

    def candidate_pose(self, index: int) -> np.ndarray | None:
        """(4, 4) T_world_tcp of candidate ``index`` of the set shown, None if out of range."""
        return self._Ts[index].copy() if 0 <= index < len(self._Ts) else None

    def set_show_filtered(self, visible: bool) -> None:
        """Show or hide the filtered-out candidates."""
        self.show_filtered = visible
        if self._filtered is not None:
            self._filtered.visible = visible

    def clear_candidates(self, keep_chosen: bool = False) -> None:
        """Remove the candidate overlays (all but the chosen gripper if ``keep_chosen``)."""
        for handle in (self._kept, self._knobs, self._filtered) + (() if keep_chosen else (self._chosen,)):
            if handle is not None:
                handle.remove()
        self._kept = self._knobs = self._filtered = None
        if not keep_chosen:
            self._chosen = None
            self.selected = None
        self._kept_index = np.zeros(0, np.int64)
        self._ranked = np.zeros(0, np.int64)
        self._gone = np.zeros(0, np.int64)
        self._Ts = np.zeros((0, 4, 4))
        self._scores = np.zeros(0)

    def _clicked(self, event: Any) -> None:
        k = getattr(event, "instance_index", None)
        if k is None or not 0 <= int(k) < self._kept_index.size or self.on_pick is None:
            return
        self.on_pick(int(self._kept_index[int(k)]), event)

    # -- ghost arm ----------------------------------------------------------------------------

    def show_ghosts(self, qs: np.ndarray) -> None:
        """Translucent stick figures of the arm at each row of ``qs`` (K, 7), radians."""
        self.clear_ghost()
        for k, q in enumerate(np.asarray(qs, dtype=np.float64).reshape(-1, len(self._world.scene.arm_qpos_adr))):
            self._add_ghost(q, f"/motion/ghost_{k}")

    def _add_ghost(self, q: np.ndarray, name: str) -> None:
        scene, model, data = self._world.scene, self._world.model, self._ghost_data
        with self._world.lock:
            np.copyto(data.qpos, self._world.data.qpos)
        data.qpos[scene.arm_qpos_adr] = q
        mujoco.mj_kinematics(model, data)
        joints = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in scene.info.arm_joints]
        base = data.xpos[model.jnt_bodyid[joints[0]]].copy()
        chain = np.vstack([base[None], data.xanchor[joints], data.site_xpos[scene.tcp_site_id][None]])
        segments = np.stack([chain[:-1], chain[1:]], axis=1).astype(np.float32)
        with self._server.atomic():
            self._ghost.append(self._server.scene.add_line_segments(
                f"{name}/arm", segments, colors=GHOST_CYAN, thickness=0.012))
            self._ghost.append(self._server.scene.add_batched_meshes_simple(
                f"{name}/joints", *_sphere(), batched_wxyzs=np.tile([1.0, 0, 0, 0], (len(chain), 1)),
                batched_positions=chain.astype(np.float32), batched_colors=GHOST_CYAN, opacity=0.45,
                cast_shadow=False, receive_shadow=False))
            R = data.site_xmat[scene.tcp_site_id].reshape(3, 3)
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, data.site_xpos[scene.tcp_site_id]
            wxyz, pos = _poses(T)
            self._ghost.append(self._server.scene.add_mesh_simple(
                f"{name}/gripper", self._verts, self._faces, color=GHOST_CYAN, opacity=0.4,
                wxyz=wxyz[0], position=pos[0], cast_shadow=False))

    def clear_ghost(self) -> None:
        """Remove the ghost arm."""
        for handle in self._ghost:
            handle.remove()
        self._ghost = []


def _palm_centres(Ts_world_tcp: np.ndarray) -> np.ndarray:
    """(G, 3) centre of each gripper's palm (where its knob sits) for (G, 4, 4) TCP poses, world frame, metres."""
    Ts = np.asarray(Ts_world_tcp, dtype=np.float64).reshape(-1, 4, 4)
    return Ts[:, :3, :3] @ np.array([0.0, 0.0, _BASE_PALM_Z]) + Ts[:, :3, 3]


def _sphere(radius_m: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
    """A small octahedron standing in for a joint sphere: (6, 3) float32 vertices, (8, 3) uint32 faces."""
    v = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.float32) * radius_m
    f = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]], np.uint32)
    return v, f


def key_configurations(q: np.ndarray, gripper: np.ndarray) -> np.ndarray:
    """(K, 7) joint angles where the trajectory's gripper closes and where it opens again (else its end).

    Args:
        q: (N, 7) joint angles, radians.
        gripper: (N,) commanded half-opening per finger, metres.
    """
    q = np.asarray(q, dtype=np.float64)
    g = np.asarray(gripper, dtype=np.float64).reshape(-1)
    if len(q) == 0:
        return np.zeros((0, 7))
    if len(g) != len(q) or len(g) < 2:
        return q[-1:]
    mid = 0.5 * (g.max() + g.min())
    closed = g < mid
    if g.max() - g.min() < 1e-4 or not closed.any():
        return q[-1:]
    picks = [int(np.argmax(closed))]  # first sample with the gripper closed: the grasp
    after = np.nonzero(~closed[picks[0]:])[0]
    if after.size:
        picks.append(picks[0] + int(after[0]))  # first sample open again: the release
    return q[picks]
