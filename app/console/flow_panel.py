"""The flow panel (``choose_flow``): why the object/hand switch chose its flow, and the override."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import viser

from app.console.control import Gate
from app.console.panel_base import PLACEHOLDER, KindPanel
from novaplan_core.supervisor import Decision, DecisionRequest

PLOT_SIZE_PX = (360, 170)
"""Width and height of the rotation plot, pixels."""


def rotation_plot(rotation_degrees: Sequence[float] | None, theta_max_deg: float | None,
                  size_px: tuple[int, int] = PLOT_SIZE_PX) -> np.ndarray:
    """(H, W, 3) uint8 plot of the object's rotation per adjacent frame pair against θ_max.

    Args:
        rotation_degrees: (T-1,) rotation between frames t and t+1, degrees (None or empty: no data).
        theta_max_deg: The switch threshold θ_max, degrees (None: not drawn).
        size_px: Image width and height, pixels.
    """
    # The Agg canvas directly: no pyplot, so no global backend state is touched.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    w, h = size_px
    fig = Figure(figsize=(w / 100.0, h / 100.0), dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0.13, 0.24, 0.84, 0.62))
    rot = np.asarray(rotation_degrees if rotation_degrees is not None else [], dtype=float)
    if rot.size:
        ax.plot(np.arange(rot.size), rot, color="#1f77b4", lw=1.5, label="θ per frame pair")
        if theta_max_deg is not None:
            over = rot > float(theta_max_deg)
            ax.scatter(np.nonzero(over)[0], rot[over], color="#d62728", s=12, zorder=3)
    else:
        ax.text(0.5, 0.5, "no object rotation data", ha="center", va="center", transform=ax.transAxes)
    if theta_max_deg is not None:
        ax.axhline(float(theta_max_deg), color="#d62728", ls="--", lw=1.2, label=f"θ_max {float(theta_max_deg):g}°")
        top = max(float(theta_max_deg) * 1.15, float(rot.max()) * 1.1 if rot.size else 0.0)
        ax.set_ylim(0.0, top)
    ax.set_xlabel("frame pair", fontsize=8)
    ax.set_ylabel("deg", fontsize=8)
    ax.tick_params(labelsize=7)
    # Above the axes, so it never covers the θ_max line drawn near their top.
    ax.legend(fontsize=7, loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=2, frameon=False, borderaxespad=0.1)
    canvas.draw()
    rgba = np.asarray(canvas.buffer_rgba())
    return np.ascontiguousarray(rgba[:, :, :3])


def flow_markdown(payload: dict) -> str:
    """The switch's decision and its inputs."""
    def deg(v: Any) -> str:
        return f"{float(v):.1f}°" if isinstance(v, int | float) else "?"

    hand = payload.get("hand_valid")
    return "\n".join([
        f"**Rollout {payload.get('rollout_id')}: {payload.get('selected_flow')} flow** — {payload.get('reason', '')}",
        f"- max rotation {deg(payload.get('max_rotation_deg'))} vs θ_max {deg(payload.get('theta_max_deg'))}",
        f"- object flow valid: {'yes' if payload.get('object_valid') else 'no'}",
        f"- hand flow: {'possible' if payload.get('hand_possible') else 'no estimator'}"
        + ("" if hand is None else f", {'valid' if hand else 'rejected'}"),
    ])


class FlowPanel(KindPanel):
    """Keep the switching rule's flow, or force object or hand flow."""

    TITLE = "flow"

    def __init__(self, server: viser.ViserServer, *, submit: Callable[[Decision], None], gate: Gate):
        super().__init__("choose_flow", submit, gate)
        gui = server.gui
        with self.panel_folder(gui, "Flow"):
            self.info = gui.add_markdown("_No flow choice yet._")
            self.plot = gui.add_image(PLACEHOLDER, label="Rotation per frame pair", format="png", visible=False)
            self.keep = self.approve_button(gui, "Keep flow",
                                            lambda: Decision("approve", note="console: keep the switch's flow"),
                                            color="green")
            self.force_object = self.button(gui.add_button("Force object flow", disabled=True),
                                            lambda: Decision("force_object", note="console"))
            self.force_hand = self.button(gui.add_button("Force hand flow", disabled=True),
                                          lambda: Decision("force_hand", note="console"))

    def new_step(self, step: int) -> None:
        self.info.content = "_No flow choice yet._"
        self.plot.visible = False

    def fill(self, request: DecisionRequest) -> None:
        payload = request.payload
        self.info.content = flow_markdown(payload)
        self.plot.image = rotation_plot(payload.get("rotation_degrees"), payload.get("theta_max_deg"))
        self.plot.visible = True

    def enable(self, request: DecisionRequest) -> None:
        payload = request.payload
        self.keep.disabled = False
        self.force_object.disabled = not payload.get("object_valid", False)
        self.force_hand.disabled = not payload.get("hand_possible", False)
