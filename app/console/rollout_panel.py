"""The rollouts panel: the labelled grid of imagined videos, a flow image, the scores."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import viser

_PLACEHOLDER = np.full((24, 32, 3), 200, dtype=np.uint8)
"""Stand-in pixels for image widgets before the first data arrives (they start hidden)."""


def _field(obj: Any, name: str, default: Any = None) -> Any:
    """Attribute or key ``name`` of a dataclass-like or dict-like value."""
    if isinstance(obj, dict):
        return obj.get(name, default)
    return getattr(obj, name, default)


def scores_markdown(scores: Sequence[object], chosen: int | None = None) -> str:
    """Render candidate scores as a markdown table, best first; the ``chosen`` row is bold.

    Args:
        scores: ``Score`` objects (or dicts with rollout_id, score, success, reason).
        chosen: Rollout ID to highlight, e.g. the top-ranked one.
    """
    if not scores:
        return "_No candidates scored yet._"
    rows = sorted(scores, key=lambda s: -float(_field(s, "score", 0.0)))
    lines = ["| ID | score | ok | reason |", "|---:|---:|:---:|:---|"]
    for s in rows:
        rid = int(_field(s, "rollout_id", -1))
        reason = str(_field(s, "reason", "")).replace("|", "/").replace("\n", " ")
        if len(reason) > 90:
            reason = reason[:87] + "..."
        cells = [str(rid), f"{float(_field(s, 'score', 0.0)):.2f}", "yes" if _field(s, "success") else "no", reason]
        if rid == chosen:
            cells = [f"**{c}**" if c else c for c in cells]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def top_rollout_id(scores: Sequence[object]) -> int | None:
    """ID of the highest-scoring candidate, or None when there are none."""
    if not scores:
        return None
    best = max(scores, key=lambda s: float(_field(s, "score", 0.0)))
    return int(_field(best, "rollout_id", -1))


class RolloutPanel:
    """GUI folder with the rollout grid, one flow image and the score table."""

    def __init__(self, server: viser.ViserServer):
        self._flows: dict[int, np.ndarray] = {}
        with server.gui.add_folder("Rollouts") as folder:
            self._proposal = server.gui.add_markdown("_Waiting for the first proposal..._")
            self.grid = server.gui.add_image(
                _PLACEHOLDER,
                label="Rollout grid",
                format="jpeg",
                jpeg_quality=85,
                visible=False,
            )
            self.open_viewer = server.gui.add_button(
                "Open rollout viewer", visible=False,
                hint="The grid at full resolution and every candidate's video, flow and score (this browser).")
            self.ack = server.gui.add_markdown("", visible=False)
            """The latest rescore acknowledgement or result."""
            self._scores = server.gui.add_markdown("_No candidates scored yet._")
            self._flow_caption = server.gui.add_markdown("", visible=False)
            self.flow = server.gui.add_image(
                _PLACEHOLDER,
                label="Flow",
                format="jpeg",
                jpeg_quality=85,
                visible=False,
            )
        self.folder = folder
        """The folder; it follows the rollout choice up while that is pending."""

    def new_step(self, step: int) -> None:
        """Forget the last step's rollouts: say that none are there yet for ``step``."""
        self._flows = {}
        self._proposal.content = f"_No rollouts for step {step} yet._"
        self._scores.content = "_No candidates scored yet._"
        self.grid.visible = self.flow.visible = self._flow_caption.visible = False
        self.open_viewer.visible = self.ack.visible = False

    def show_ack(self, line: str) -> None:
        """Show an acknowledgement (a rescore requested, its new score) under the viewer button."""
        self.ack.content = f"**{line}**"
        self.ack.visible = True

    def show_scored(
        self,
        grid_image: np.ndarray,
        flow_images: Sequence[np.ndarray],
        scores: Sequence[object],
        proposal: object | None,
    ) -> None:
        """Show a freshly scored set of candidates.

        Args:
            grid_image: (H, W, 3) uint8 labelled grid of the rollouts.
            flow_images: (480, 640, 3) uint8 per candidate, in the order of ``scores``.
            scores: ``Score`` per candidate.
            proposal: The ``Proposal`` the rollouts imagine (action, track_object).
        """
        if proposal is not None:
            action = _field(proposal, "action", "")
            track = _field(proposal, "track_object", "")
            self._proposal.content = f"**Proposal:** {action}  \n_tracking:_ {track}"
        self.grid.image = np.ascontiguousarray(grid_image)
        self.grid.visible = True
        self.open_viewer.visible = True
        self._flows = {
            int(_field(s, "rollout_id", i)): np.asarray(f)
            for i, (s, f) in enumerate(zip(scores, flow_images, strict=False))
        }
        top = top_rollout_id(scores)
        self._scores.content = scores_markdown(scores, chosen=top)
        if top is not None:
            self.show_candidate_flow(top)

    def show_candidate_flow(self, rollout_id: int) -> None:
        """Show the object-flow image of candidate ``rollout_id`` (if it was scored)."""
        flow = self._flows.get(rollout_id)
        if flow is None:
            return
        self._set_flow(flow, f"Flow of candidate **{rollout_id}**")

    def show_grounded_flow(self, flow_image: np.ndarray) -> None:
        """Show the flow of the rollout re-grounded on the live observation."""
        self._set_flow(flow_image, "Flow of the **chosen rollout**, grounded on the live scene")

    def _set_flow(self, image: np.ndarray, caption: str) -> None:
        self.flow.image = np.ascontiguousarray(image)
        self.flow.visible = True
        self._flow_caption.content = caption
        self._flow_caption.visible = True
