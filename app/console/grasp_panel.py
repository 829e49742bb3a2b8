"""The grasp panel (``choose_grasp``): the candidates in 3D, the filters' toll, and the operator's pick."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import viser

from app.console.control import ControlGate, Gate
from app.console.grasp_view import GraspView
from app.console.panel_base import KindPanel
from novaplan_core.supervisor import Decision, DecisionRequest

TOP_LISTED = 8
"""Best kept candidates listed by index and score."""


def filters_markdown(filters: dict | None, drawn: dict[str, int] | None = None) -> str:
    """Legend: how many candidates each filter removed, and how many are drawn."""
    if not filters:
        return "_No candidate set (top-down fallback grasp)._"
    removed = {k: v for k, v in filters.items() if k not in ("candidates", "kept")}
    parts = ", ".join(f"{k} {v}" for k, v in removed.items()) or "none"
    text = (f"**{filters.get('candidates', '?')} candidates**, {filters.get('kept', '?')} kept "
            f"(green = best score, red = lowest, blue = chosen)  \n"
            f"Removed (grey when shown): {parts}")
    if drawn is not None:
        text += f"  \n_Drawn: {drawn.get('kept', 0)} kept, {drawn.get('filtered', 0)} filtered-out._"
    return text


def grasp_markdown(payload: dict) -> str:
    """The chosen grasp and the best kept candidates."""
    chosen = payload.get("chosen_index")
    head = (f"**Chosen:** {'index ' + str(chosen) if chosen is not None else 'top-down fallback'} "
            f"by {payload.get('method')}, score {float(payload.get('score') or 0.0):.3f}, "
            f"width {1000 * float(payload.get('width_m') or 0.0):.0f} mm")
    top = list(payload.get("top") or [])[:TOP_LISTED]
    rows = [f"{n}. index {t['index']} — {float(t['score']):.3f}" + (" (chosen)" if t["index"] == chosen else "")
            for n, t in enumerate(top, start=1)]
    return "\n".join([head, "", "**Best kept candidates:**", *rows]) if rows else head


class GraspPanel(KindPanel):
    """Keep the chosen grasp or pick another kept candidate (by index, or by clicking it in 3D).

    "Keep grasp" sends what the "Grasp index" field shows: another index there is picked (``KindPanel``).
    """

    TITLE = "grasp"
    CONTENT_EVENTS = frozenset({"grasps_proposed"})

    def __init__(self, server: viser.ViserServer, view: GraspView, *, submit: Callable[[Decision], None],
                 gate: Gate, control: ControlGate | None = None):
        super().__init__("choose_grasp", submit, gate)
        self._view = view
        self._drawn: dict[str, int] | None = None
        self._filters: dict | None = None
        self._num_candidates = 0
        self._chosen: int | None = None
        gui = server.gui
        with self.panel_folder(gui, "Grasp"):
            self.index = gui.add_number("Grasp index", 0, min=0, step=1, disabled=True,
                                        hint="A candidate that passed the filters; click one in 3D to fill this in.")
            self.keep = self.approve_button(gui, "Keep grasp",
                                            lambda: Decision("approve", note="console: keep the chosen grasp"),
                                            color="green")
            self.pick = self.button(gui.add_button("Pick grasp", disabled=True), self._picked)
            self.info = gui.add_markdown("_No grasp choice yet._")
            self.legend = gui.add_markdown("", visible=False)
            self.show_filtered = gui.add_checkbox("Show filtered-out grasps", False)
        self._controls.append(self.index)
        self.watch(self.index)
        if control is not None:
            control.guard(self.index)
        self.show_filtered.on_update(lambda _: view.set_show_filtered(bool(self.show_filtered.value)))
        view.on_pick = self._clicked_in_3d

    def has_fields(self) -> bool:
        return True

    def _index(self) -> int | None:
        value = float(self.index.value)
        return int(round(value)) if np.isfinite(value) else None

    def edits(self) -> list[str]:
        k = self._index()
        if self._request is None or self._chosen is None or k is None or k == self._chosen:
            return []
        return [f"grasp index {self._chosen} → {k}"]

    def edited_decision(self) -> Decision | None:
        return self._picked()

    def edited_label(self) -> str:
        return f"Use grasp {self._index()}"

    def new_step(self, step: int) -> None:
        self.info.content = "_No grasp choice yet._"
        self.legend.visible = False
        self._filters = None
        self._chosen = None

    def on_event(self, event: Any) -> None:
        if event.kind == "grasps_proposed":
            choice = event.data.get("grasp_choice")
            self._drawn = self._view.show_candidates(choice)
            sel = getattr(choice, "selection", None)
            self._filters = sel.counts if sel is not None else None
            cands = getattr(choice, "candidates", None)
            self._num_candidates = len(cands) if cands is not None else 0
            self.legend.content = filters_markdown(self._filters, self._drawn)
            self.legend.visible = True
        elif event.kind == "grounded":  # the grasp is decided: keep only its gripper in view
            self._view.clear_candidates(keep_chosen=True)
        elif event.kind == "observation":
            self._view.clear_candidates()
            self.legend.visible = False

    def fill(self, request: DecisionRequest) -> None:
        payload = request.payload
        self.info.content = grasp_markdown(payload)
        if self._filters is None and payload.get("filters"):
            self.legend.content = filters_markdown(payload.get("filters"))
            self.legend.visible = True
        chosen = payload.get("chosen_index")
        self._chosen = None  # the fill below calls the watcher
        self.index.value = int(chosen) if chosen is not None else 0  # type: ignore[misc]  # viser's setter
        self._chosen = self._index()

    def enable(self, request: DecisionRequest) -> None:
        can_pick = bool(request.payload.get("num_candidates"))
        self.keep.disabled = False
        self.index.disabled = not can_pick
        self.pick.disabled = not can_pick

    def _picked(self) -> Decision | None:
        value = self.index.value
        if not np.isfinite(float(value)):
            return None
        k = int(round(float(value)))
        return Decision("pick", data={"grasp_index": k}, note=f"console: operator picked grasp {k}")

    def _clicked_in_3d(self, index: int, event: Any) -> None:
        if self.request is None or not self._gate(event):
            return
        self.index.value = index  # type: ignore[misc]  # viser's setter
        self._view.mark_chosen(self._view.candidate_pose(index))
