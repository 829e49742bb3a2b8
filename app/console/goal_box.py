"""The goal box: the episode's goal in the operator's own words, editable while no episode runs.

The text starts as ``--goal`` (or the task's own goal). When the episode starts, the console reads
it by the offline planner's grammar against the first camera view (``sim.tasks.goal_task.
check_goal_in_scene``); a refusal is shown here and the episode does not start.
"""

from __future__ import annotations

from typing import Any

import viser

from app.console.control import ControlGate


class GoalBox:
    """A "Goal" folder: the goal text, a button back to the task's own goal, and a note.

    Args:
        server: The viser server.
        goal: The text the box starts with.
        task_goal: The task's own goal ("Task's goal" puts it back).
        control: When given, a viewer's edits are put back (only the controller edits the goal).
        order: viser order of the folder.
    """

    def __init__(self, server: viser.ViserServer, goal: str, task_goal: str, *, control: ControlGate | None = None,
                 order: float | None = None):
        self._task_goal = task_goal
        gui = server.gui
        with gui.add_folder("Goal", order=order):
            self.text = gui.add_text(
                "Goal", goal, multiline=True,
                hint="The goal in your own words, e.g. 'put the green block on the red block, then the yellow "
                     "block on the green block'. Editable while no episode runs.")
            self.reset = gui.add_button("Task's goal", hint="Put the task's own goal back in the box.")
            self.note = gui.add_markdown("")
        if control is not None:
            control.guard(self.text)
        self.reset.on_click(self._reset_clicked)
        self._control = control

    @property
    def value(self) -> str:
        """The goal text as it stands."""
        return str(self.text.value).strip()

    def set_editable(self, editable: bool) -> None:
        """Allow edits (no episode running) or freeze the text (an episode runs)."""
        self.text.disabled = not editable
        self.reset.disabled = not editable

    def show(self, markdown: str) -> None:
        """Replace the note under the box (a refusal, or what the planner understood)."""
        if self.note.content != markdown:
            self.note.content = markdown

    def _reset_clicked(self, event: Any) -> None:
        if self._control is not None and not self._control.allows(getattr(event, "client_id", None)):
            self._control.refuse(getattr(event, "client", None))
            return
        self.text.value = self._task_goal  # type: ignore[misc]  # viser's handles take assignments


__all__ = ["GoalBox"]
