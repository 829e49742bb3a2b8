"""Action-text semantics shared by the planner, the scorer and the video models: what a text asks for."""

from novaplan_core.language.turns import asks_alignment, requested_turn_deg

__all__ = ["asks_alignment", "requested_turn_deg"]
