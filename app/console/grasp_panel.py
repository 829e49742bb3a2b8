"""The grasp panel (``choose_grasp``): the candidates in 3D, the filters' toll, and the operator's pick."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import viser

from app.console.control import ControlGate, Gate
from app.console.grasp_view import MAX_DRAWN, TOP_K_DEFAULT, GraspView, score_legend_html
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
            f"(wireframes coloured by score, bar below; magenta = selected)  \n"
            f"Removed (grey when shown): {parts}")
    if drawn is not None:
        text += f"  \n_Drawn: {drawn.get('kept', 0)} kept, {drawn.get('filtered', 0)} filtered-out._"
    return text


def grasp_markdown(payload: dict, selected: int | None = None, selected_score: float | None = None,
                   selected_rank: int | None = None) -> str:
    """The grasp the panel would send (``selected``, default the planner's) and the best kept candidates.

    Args:
        payload: the ``choose_grasp`` request's payload (``chosen_index``, ``method``, ``score``,
            ``width_m``, ``top``).
        selected: candidate index in the Grasp index field, None for the planner's choice.
        selected_score: its S_total, when known.
        selected_rank: its 1-based rank among the kept candidates, when known.
    """
    chosen = payload.get("chosen_index")
    planner = (f"{'index ' + str(chosen) if chosen is not None else 'top-down fallback'} "
               f"by {payload.get('method')}, score {float(payload.get('score') or 0.0):.3f}, "
               f"width {1000 * float(payload.get('width_m') or 0.0):.0f} mm")
    if selected is None or selected == chosen:
        head = f"**Selected (what Keep grasp sends):** {planner}"
    else:
        score = f", score {selected_score:.3f}" if selected_score is not None else ""
        rank = f", rank {selected_rank}" if selected_rank is not None else ""
        head = (f"**Selected (what Use grasp sends):** index {selected}{score}{rank}  \n"
                f"_Planner's choice was {planner}._")
    current = chosen if selected is None else selected
    top = list(payload.get("top") or [])[:TOP_LISTED]
    rows = [f"{n}. index {t['index']} — {float(t['score']):.3f}" + (" (selected)" if t["index"] == current else "")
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
            self.colour_bar = gui.add_html("", visible=False)
            self.top_k = gui.add_slider("Grasps drawn (best k)", min=1, max=MAX_DRAWN, step=1,
                                        initial_value=TOP_K_DEFAULT,
                                        hint="How many of the best kept candidates are drawn in 3D.")
            self.show_filtered = gui.add_checkbox("Show filtered-out grasps", False)
        self._controls.append(self.index)
        self.watch(self.index)
        if control is not None:
            control.guard(self.index)
        self.show_filtered.on_update(lambda _: view.set_show_filtered(bool(self.show_filtered.value)))
        self.top_k.on_update(lambda _: self._top_k_changed())
        self.index.on_update(lambda _: self._selection_changed())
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
        self.colour_bar.visible = False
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
            self._show_colour_bar()
        elif event.kind == "grounded":  # the grasp is decided: keep only its gripper in view
            self._view.clear_candidates(keep_chosen=True)
            self.colour_bar.visible = False
        elif event.kind == "observation":
            self._view.clear_candidates()
            self.legend.visible = False
            self.colour_bar.visible = False

    def _show_colour_bar(self) -> None:
        span = self._view.score_range()
        self.colour_bar.visible = span is not None
        if span is not None:
            self.colour_bar.content = score_legend_html(*span)

    def _top_k_changed(self) -> None:
        self._view.set_top_k(int(self.top_k.value))
        self._drawn = self._view.drawn()
        if self._filters is not None:
            self.legend.content = filters_markdown(self._filters, self._drawn)
        self._show_colour_bar()

    def _selection_changed(self) -> None:
        """The field's index is what Keep/Use grasp sends: the 3D highlight and the text follow it."""
        if self._request is None or self._chosen is None:
            return
        k = self._index()
        if k is None:
            return
        if k != self._view.selected and self._view.candidate_pose(k) is not None:
            self._view.select(k)
        self.info.content = grasp_markdown(self._request.payload, k, self._view.score_of(k), self._view.rank_of(k))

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
        self.index.value = index  # type: ignore[misc]  # viser's setter; the text follows (_selection_changed)
        self._view.select(index)
