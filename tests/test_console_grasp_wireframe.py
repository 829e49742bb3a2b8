"""Grasp candidates as gripper wireframes: one batched line primitive, top-k, and a selection the text follows.

A real viser server (no client) hosts the view and the panel; a click on a candidate's
knob is simulated with a stand-in of viser's click event (``instance_index``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import mujoco
import numpy as np
import pytest
import viser
import viser.transforms as vtf

from app.console.grasp_panel import GraspPanel
from app.console.grasp_view import (
    PAD_HALF,
    TOP_K_DEFAULT,
    GraspView,
    gripper_wireframe,
    wireframes_world,
)
from novaplan_core.supervisor import Decision, DecisionRequest

N_CANDIDATES = 80
N_FILTERED = 20


@dataclass
class _Click:
    """Stand-in for viser's scene click event."""

    instance_index: int | None
    client_id: int | None = None
    client: Any = None


@dataclass
class _Selection:
    scores: np.ndarray
    removed_by: list
    counts: dict = field(default_factory=dict)


@pytest.fixture(scope="module")
def server():
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


def _choice(seed: int = 0) -> Any:
    rng = np.random.default_rng(seed)
    Ts = np.tile(np.eye(4), (N_CANDIDATES, 1, 1))
    Ts[:, :3, :3] = vtf.SO3.sample_uniform(rng, batch_axes=(N_CANDIDATES,)).as_matrix()
    Ts[:, :3, 3] = rng.uniform(-0.2, 0.2, (N_CANDIDATES, 3))
    scores = rng.uniform(0.0, 1.0, N_CANDIDATES)
    removed: list[str | None] = [None] * N_CANDIDATES
    for k in range(N_FILTERED):
        removed[k] = "collision"
    best = int(N_FILTERED + np.argmax(scores[N_FILTERED:]))
    sel = _Selection(scores, removed, {"candidates": N_CANDIDATES, "kept": N_CANDIDATES - N_FILTERED,
                                       "collision": N_FILTERED})
    return SimpleNamespace(candidates=_Sized(Ts), selection=sel, index=best,
                           grasp=SimpleNamespace(T_world_tcp=Ts[best]), best=best)


class _Sized:
    def __init__(self, Ts: np.ndarray):
        self.Ts_world_tcp = Ts

    def __len__(self) -> int:
        return len(self.Ts_world_tcp)


def _world() -> Any:
    return SimpleNamespace(model=mujoco.MjModel.from_xml_string("<mujoco/>"))


def test_the_wireframe_has_fingers_to_the_pads_and_a_palm_across_the_opening() -> None:
    w = gripper_wireframe(0.06)
    assert w.shape == (4, 2, 3)
    palm = w[1]
    assert np.allclose(palm[:, 0], [-0.03, 0.03]) and palm[0, 2] == pytest.approx(palm[1, 2])
    tips = w[2:, 1]
    assert np.allclose(np.abs(tips[:, 0]), 0.03) and np.allclose(tips[:, 2], PAD_HALF[2])
    assert palm[0, 2] < 0.0  # the palm is behind the TCP along the approach


def test_wireframes_are_placed_at_each_pose() -> None:
    w = gripper_wireframe()
    T = np.eye(4)
    T[:3, :3] = vtf.SO3.from_z_radians(np.pi / 2).as_matrix()
    T[:3, 3] = [0.1, 0.2, 0.3]
    segs = wireframes_world(np.stack([np.eye(4), T]), w)
    assert segs.shape == (8, 2, 3)
    assert np.allclose(segs[:4], w)
    expect = (T[:3, :3] @ w.reshape(-1, 3).T).T + T[:3, 3]
    assert np.allclose(segs[4:].reshape(-1, 3), expect, atol=1e-6)


def test_top_k_wireframes_in_one_primitive_and_the_panel_text_follows_a_click(server) -> None:
    view = GraspView(server, _world())
    choice = _choice()
    submitted: list[Decision] = []
    panel = GraspPanel(server, view, submit=submitted.append, gate=lambda _e: True)
    drawn = view.show_candidates(choice)
    assert drawn == {"kept": TOP_K_DEFAULT, "filtered": N_FILTERED}
    # one batched primitive per group: 4 segments per drawn wireframe
    assert view._kept is not None and np.asarray(view._kept.points).shape == (4 * TOP_K_DEFAULT, 2, 3)
    assert view._filtered is not None and not view._filtered.visible
    kept_scores = choice.selection.scores[view._kept_index]
    assert np.all(np.diff(kept_scores) <= 0) and view._kept_index[0] == choice.best
    assert view.selected == choice.best
    view.set_top_k(10)
    assert view.drawn()["kept"] == 10 and np.asarray(view._kept.points).shape == (40, 2, 3)
    indices, centres = view.knobs()  # the click targets: one knob per drawn wireframe, at its palm
    np.testing.assert_array_equal(indices, view._kept_index)
    assert view._knobs is not None
    np.testing.assert_allclose(centres, np.asarray(view._knobs.batched_positions, np.float64), atol=1e-3)
    view.set_show_filtered(True)
    assert view._filtered.visible

    payload = {"chosen_index": choice.best, "method": "antipodal", "score": float(choice.selection.scores[choice.best]),
               "width_m": 0.05, "num_candidates": N_CANDIDATES,
               "top": [{"index": int(k), "score": float(choice.selection.scores[k])} for k in view._kept_index[:8]]}
    request = DecisionRequest(kind="choose_grasp", step=1, summary="grasp", default=Decision("approve"),
                              payload=payload)
    panel.show_request(request)
    assert f"index {choice.best}" in panel.info.content and "Keep grasp sends" in panel.info.content
    third = int(view._kept_index[2])
    view._clicked(_Click(instance_index=2))  # the knob of the third-best wireframe
    assert int(panel.index.value) == third and view.selected == third
    info = panel.info.content
    assert f"index {third}" in info and "rank 3" in info and "Use grasp sends" in info
    assert f"index {third} — {choice.selection.scores[third]:.3f} (selected)" in info
    assert panel._approve.label == f"Use grasp {third}"
    panel.answer(_Click(None), panel._approved)
    assert submitted and submitted[-1].action == "pick" and submitted[-1].data == {"grasp_index": third}
    view.clear_candidates()
