"""The proposal panel (``review_proposal``): the next action, editable, and the strategic search tree."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import viser

from app.console.control import ControlGate, Gate
from app.console.panel_base import KindPanel
from novaplan_core.supervisor import Decision, DecisionRequest

MODES = ("greedy", "strategic")
"""Planning modes offered (``novaplan_core.planning.decisions.PLAN_MODES``)."""
MAX_NOTES = 3
"""Planner notes listed under the proposals."""
MAX_TREE_LINES = 60
"""Beam-tree nodes listed in the panel; the full tree is in the run directory's beam_tree.json."""


def _one_line(text: Any, limit: int = 110) -> str:
    s = " ".join(str(text or "").split()).replace("|", "/")
    return s if len(s) <= limit else s[: limit - 3] + "..."


def proposals_markdown(proposals: Sequence[dict], mode: str, notes: Sequence[str] = ()) -> str:
    """Numbered markdown list of the proposals (the first is executed in greedy mode)."""
    if not proposals:
        return "_No proposal yet._"
    lines = [f"**Mode:** {mode}"]
    for i, p in enumerate(proposals, start=1):
        target = f" → {p.get('target_object')}" if p.get("target_object") else ""
        lines.append(f"{i}. {_one_line(p.get('action'))}  \n   _track:_ {p.get('track_object')}{target}")
    lines += [f"- _note:_ {_one_line(n)}" for n in list(notes)[:MAX_NOTES]]
    if len(notes) > MAX_NOTES:
        lines.append(f"- _... {len(notes) - MAX_NOTES} more notes (tick *Show all notes* below)_")
    return "\n".join(lines)


def beam_tree_markdown(tree: Sequence[dict], limit: int = MAX_TREE_LINES) -> str:
    """The search tree as a nested markdown list: score, status, and the best path in bold with a star."""
    if not tree:
        return "_No strategic search this step._"
    children: dict[Any, list[dict]] = {}
    for node in tree:
        children.setdefault(node.get("parent"), []).append(node)
    lines: list[str] = []

    def walk(parent: Any, depth: int) -> None:
        for node in sorted(children.get(parent, []), key=lambda n: -float(n.get("score") or 0.0)):
            if len(lines) >= limit:
                return
            label = _one_line(node.get("action") or "(start)", 70)
            text = f"{label} — {float(node.get('score') or 0.0):.2f} ({node.get('status', '')})"
            if node.get("best"):
                text = f"**★ {text}**"
            lines.append("  " * depth + f"- {text}")
            walk(node.get("id"), depth + 1)

    roots = [n.get("parent") for n in tree if n.get("parent") not in {m.get("id") for m in tree}]
    for root in dict.fromkeys(roots):
        walk(root, 0)
    if len(tree) > len(lines):
        lines.append(f"- _... {len(tree) - len(lines)} more nodes (see beam_tree.json)_")
    return "\n".join(lines)


class ProposalPanel(KindPanel):
    """Approve the planner's next action, or edit the first proposal and the planning mode.

    Approve sends what the fields show: once the action, an object or the mode differs from the
    planner's, it sends the edit (``KindPanel``).
    """

    TITLE = "proposal"
    CONTENT_EVENTS = frozenset({"beam_tree"})

    def __init__(self, server: viser.ViserServer, *, submit: Callable[[Decision], None], gate: Gate,
                 control: ControlGate | None = None):
        super().__init__("review_proposal", submit, gate)
        self._baseline: dict[str, str] = {}
        gui = server.gui
        # The fields and the buttons first (in view under the status line), the context below them.
        with self.panel_folder(gui, "Proposal"):
            self.action = gui.add_text("Proposal action", "", multiline=True, disabled=True)
            self.track = gui.add_text("Track object", "", disabled=True)
            self.target = gui.add_text("Target object", "", disabled=True,
                                       hint="Leave empty for an action without a target object.")
            self.mode = gui.add_dropdown("Planning mode", MODES, initial_value="greedy", disabled=True)
            self.approve = self.approve_button(gui, "Approve proposal",
                                               lambda: Decision("approve", note="console: approve proposal"),
                                               color="green")
            self.edit = self.button(gui.add_button("Submit proposal edit", disabled=True), self._edited)
            self.list = gui.add_markdown("_No proposal yet._")
            self.show_notes = gui.add_checkbox("Show all notes", False, visible=False,
                                               hint="Every note of the proposal, in full.")
            self.all_notes = gui.add_markdown("", visible=False)
            self.tree = gui.add_markdown("", visible=False)
        self.show_notes.on_update(lambda _: setattr(self.all_notes, "visible", bool(self.show_notes.value)))
        self._controls += [self.action, self.track, self.target, self.mode]
        if control is not None:
            for handle in (self.action, self.track, self.target, self.mode):
                control.guard(handle)
        self.watch(self.action, self.track, self.target, self.mode)

    def has_fields(self) -> bool:
        return True

    def _values(self) -> dict[str, str]:
        return {"action": str(self.action.value).strip(), "track": str(self.track.value).strip(),
                "target": str(self.target.value).strip(), "mode": str(self.mode.value)}

    def edits(self) -> list[str]:
        if self._request is None or not self._baseline:
            return []
        now, was = self._values(), self._baseline
        names = {"action": "action", "track": "tracked object", "target": "target object"}
        changes = [f"{names[k]} edited" for k in names if now[k] != was[k]]
        if now["mode"] != was["mode"]:
            changes.append(f"mode {was['mode']} → {now['mode']}")
        return changes

    def edited_decision(self) -> Decision | None:
        return self._edited()

    def new_step(self, step: int) -> None:
        self.list.content = "_No proposal yet._"
        self.tree.visible = False
        self.show_notes.visible = self.all_notes.visible = False
        self._baseline = {}

    def fill(self, request: DecisionRequest) -> None:
        payload = request.payload
        self._baseline = {}  # the fills below call the watchers
        proposals = list(payload.get("proposals") or [])
        mode = str(payload.get("mode", "greedy"))
        notes = [str(n) for n in payload.get("notes") or ()]
        self.list.content = proposals_markdown(proposals, mode, notes)
        self.all_notes.content = "\n".join(f"{i}. {' '.join(n.split())}" for i, n in enumerate(notes, start=1))
        self.show_notes.visible = len(notes) > MAX_NOTES
        self.all_notes.visible = self.show_notes.visible and bool(self.show_notes.value)
        first = proposals[0] if proposals else {}
        self.action.value = str(first.get("action") or "")  # type: ignore[misc]  # viser's setter
        self.track.value = str(first.get("track_object") or "")  # type: ignore[misc]  # viser's setter
        self.target.value = str(first.get("target_object") or "")  # type: ignore[misc]  # viser's setter
        if mode in MODES:
            self.mode.value = mode  # type: ignore[misc]  # viser's setter
        self._baseline = self._values()

    def on_event(self, event: Any) -> None:
        if event.kind == "beam_tree":
            self.tree.content = "**Strategic search tree**\n\n" + beam_tree_markdown(list(event.data.get("tree") or []))
            self.tree.visible = True

    def _edited(self) -> Decision | None:
        request = self._request
        if request is None:
            return None
        payload = request.payload
        current = [dict(p) for p in payload.get("proposals") or []]
        first = {"action": str(self.action.value).strip(), "track_object": str(self.track.value).strip()}
        if str(self.target.value).strip():
            first["target_object"] = str(self.target.value).strip()
        mode = str(self.mode.value)
        data: dict[str, Any] = {"mode": mode}
        before = current[0] if current else {}
        unchanged = all(str(before.get(k) or "").strip() == str(first.get(k) or "")
                        for k in ("action", "track_object", "target_object"))
        # Switching to strategic without touching the text lets the loop search a plan first.
        if not (unchanged and mode == "strategic" and payload.get("mode") != "strategic"):
            rest = [{k: p[k] for k in ("action", "track_object", "target_object") if p.get(k)} for p in current[1:]]
            data["proposals"] = [first, *rest]
        return Decision("edit", data=data, note="console: proposal edited by the operator")
