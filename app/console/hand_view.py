"""The calibrated hand of a hand-flow step in 3D: the raw estimate, the scaled one and the calibrated one.

When the flow switch chose hand flow (or the operator forced it), the ``grounded`` event
carries the hand estimate (``HandTrack``) and its calibration (``HandFlowResult``). The
three layers of the paper's hand calibration are drawn at one frame of the rollout, in
the world frame (the live observation's ``T_world_cam``), each one mesh:

- red, *raw*: the estimator's hand as it came (wrong scale, wrong depth);
- green, *scaled*: ``s_start`` times the estimate (the scale fixed at the grasp);
- cyan, *calibrated*: scaled plus the start offset and the drift ramp, where the robot goes.

A *Hand flow* folder (shown on a hand-flow step) holds the legend, a line with the calibration
(scale factor, offset in centimetres) and a *Hand frame* slider; the layers are cleared at the
next step.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import viser

log = logging.getLogger(__name__)

LAYER_COLOURS = {"raw": (230, 60, 60), "scaled": (60, 200, 80), "calibrated": (40, 220, 255)}
"""RGB of each layer's mesh (the paper's red, green and cyan hands)."""
LAYER_OPACITY = {"raw": 0.45, "scaled": 0.45, "calibrated": 0.8}
"""Opacity of each layer's mesh (the calibrated one on top)."""
LEGEND = ("**Hand flow, step {step}** at rollout frame {frame}: <span style='color:rgb(230,60,60)'>■</span> raw "
          "estimate · <span style='color:rgb(60,200,80)'>■</span> scaled (s_start {scale:.2f}) · "
          "<span style='color:rgb(40,220,255)'>■</span> calibrated (what the robot follows)")
"""The folder's legend (markdown; viser renders the inline colour spans)."""


def calibration_markdown(hand: Any, frame: int) -> str:
    """The calibration drawn at rollout frame ``frame``: the scale factor and the offset, centimetres.

    The calibrated layer is ``s_start`` times the estimate plus ``delta_t_start + alpha(t) * d_err``
    (``HandFlowResult``); the line gives that offset's length at ``frame`` and its two parts.
    """
    scale = float(getattr(hand, "s_start", float("nan")))
    start = np.asarray(getattr(hand, "delta_t_start", np.full(3, np.nan)), np.float64).reshape(3)
    drift = np.asarray(getattr(hand, "d_err", np.full(3, np.nan)), np.float64).reshape(3)
    alpha = float(hand.drift_weight(frame)) if hasattr(hand, "drift_weight") else float("nan")
    offset = start + (alpha if np.isfinite(alpha) else 0.0) * drift
    return (f"Calibration: scale factor {scale:.2f} (raw → scaled); offset {100 * np.linalg.norm(offset):.1f} cm "
            f"at frame {frame} (scaled → calibrated: start offset {100 * np.linalg.norm(start):.1f} cm "
            f"+ {alpha:.2f} × drift {100 * np.linalg.norm(drift):.1f} cm)")


class HandView:
    """The three hand layers of the step's hand flow, drawn at one rollout frame."""

    def __init__(self, server: viser.ViserServer, *, order: float | None = None):
        self._server = server
        with server.gui.add_folder("Hand flow", order=order, visible=False) as folder:
            self.legend = server.gui.add_markdown("")
            self.calibration = server.gui.add_markdown("")
            self.slider = server.gui.add_slider("Hand frame", min=0, max=1, step=1, initial_value=0,
                                                hint="Rollout frame whose hand layers are drawn in 3D (display only).")
        self.folder = folder
        self.slider.on_update(lambda _: self.show_frame(int(self.slider.value)))
        self._step: int | None = None
        self._handles: dict[str, Any] = {}
        self._hand: Any = None
        self._track: Any = None
        self._T_world_cam = np.eye(4)
        self.frames: list[int] = []
        """Rollout frames that have a calibrated hand (the slider's values)."""
        self.frame: int | None = None
        """The frame drawn, None when nothing is."""

    def show(self, hand: Any, track: Any, T_world_cam: np.ndarray, step: int | None = None) -> list[int]:
        """Keep a step's hand flow and draw its first calibrated frame; returns the frames that have one."""
        from novaplan_core.recording_artifacts import calibrated_hand_mesh

        self.clear()
        if hand is None or track is None:
            return []
        try:
            frames = [int(t) for t in calibrated_hand_mesh(hand, track)[0]]
        except Exception:  # a hand without one topology: nothing to draw, the flow still runs
            log.warning("the step's hand mesh cannot be drawn", exc_info=True)
            return []
        self._hand, self._track, self._T_world_cam = hand, track, np.asarray(T_world_cam, np.float64)
        self.frames = frames
        self._step = step
        if frames:
            self.slider.min, self.slider.max = frames[0], max(frames[-1], frames[0] + 1)
            self.slider.value = frames[0]  # type: ignore[misc]  # viser's setter; the field shows the frame drawn
            self.folder.visible = True
            self.show_frame(frames[0])
        return frames

    def layer_vertices(self, frame: int, layer: str) -> np.ndarray:
        """(V, 3) float32 vertices of ``layer`` at rollout frame ``frame``, world frame, metres."""
        from novaplan_core.perception.hand_flow import scaled_vertices

        v_cam = np.asarray(scaled_vertices(self._hand, self._track, frame, layer), np.float64)
        T = self._T_world_cam
        return (v_cam @ T[:3, :3].T + T[:3, 3]).astype(np.float32)

    def show_frame(self, frame: int) -> None:
        """Draw the three layers at rollout frame ``frame`` (the nearest frame with a hand)."""
        if not self.frames or self._hand is None:
            return
        from novaplan_core.perception.hand_flow import hand_mesh

        frame = min(self.frames, key=lambda t: abs(t - int(frame)))
        faces = np.asarray(hand_mesh(self._track, frame)[1], np.uint32)
        with self._server.atomic():
            for layer, colour in LAYER_COLOURS.items():
                try:
                    verts = self.layer_vertices(frame, layer)
                except Exception:  # e.g. no calibration for a scaled layer: draw the others
                    log.debug("hand layer %s unavailable at frame %d", layer, frame, exc_info=True)
                    continue
                self._handles[layer] = self._server.scene.add_mesh_simple(
                    f"/hand/{layer}", verts, faces, color=colour, opacity=LAYER_OPACITY[layer], cast_shadow=False)
        self.frame = frame
        scale = float(getattr(self._hand, "s_start", float("nan")))
        self.legend.content = LEGEND.format(step=self._step if self._step is not None else "?", frame=frame,
                                            scale=scale)
        self.calibration.content = calibration_markdown(self._hand, frame)

    def clear(self) -> None:
        """Remove the hand layers (a new step)."""
        for handle in self._handles.values():
            handle.remove()
        self._handles = {}
        self._hand = self._track = None
        self.frames = []
        self.frame = None
        self.folder.visible = False
