"""The verification panel (``confirm_verification``): start, current and target side by side, and the verdict."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import cv2
import numpy as np
import viser

from app.console.control import Gate
from app.console.panel_base import PLACEHOLDER, KindPanel
from novaplan_core.supervisor import Decision, DecisionRequest

TILE_HEIGHT_PX = 160
"""Height of each image in the side-by-side strip, pixels."""


def side_by_side(images: Sequence[np.ndarray | None], labels: Sequence[str],
                 height_px: int = TILE_HEIGHT_PX) -> np.ndarray:
    """(H, W, 3) uint8 strip of ``images`` scaled to one height, each captioned in its top-left corner.

    Args:
        images: (h, w, 3) uint8 RGB images; None draws a grey tile.
        labels: One caption per image.
        height_px: Height of the strip, pixels.
    """
    tiles = []
    for image, label in zip(images, labels, strict=True):
        if image is None:
            tile = np.full((height_px, int(height_px * 4 / 3), 3), 120, np.uint8)
        else:
            arr = np.ascontiguousarray(np.asarray(image)[..., :3]).astype(np.uint8)
            w = max(1, int(round(arr.shape[1] * height_px / arr.shape[0])))
            tile = cv2.resize(arr, (w, height_px), interpolation=cv2.INTER_AREA)
        cv2.rectangle(tile, (0, 0), (8 + 9 * len(label), 20), (0, 0, 0), thickness=-1)
        cv2.putText(tile, label, (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    gap = np.full((height_px, 4, 3), 255, np.uint8)
    out: list[np.ndarray] = []
    for tile in tiles:
        out += [tile, gap]
    return np.ascontiguousarray(np.concatenate(out[:-1], axis=1))


def verdict_markdown(payload: dict) -> str:
    """The critic's verdict and reason."""
    ok = payload.get("success")
    err = payload.get("error_m")
    text = f"**Critic: {'SUCCESS' if ok else 'FAILURE'}** — {payload.get('reason', '')}"
    if isinstance(err, int | float):
        text += f"  \nerror {1000 * float(err):.0f} mm"
    return text


class VerificationPanel(KindPanel):
    """Confirm the critic's verdict or mark the step as a success or a failure."""

    TITLE = "verification"
    CONTENT_EVENTS = frozenset({"verification"})

    def __init__(self, server: viser.ViserServer, *, submit: Callable[[Decision], None], gate: Gate):
        super().__init__("confirm_verification", submit, gate)
        gui = server.gui
        with self.panel_folder(gui, "Verification"):
            self.images = gui.add_image(PLACEHOLDER, label="Start | current | target", format="jpeg",
                                        jpeg_quality=85, visible=False)
            self.verdict = gui.add_markdown("_No verification yet._")
            self.motion = gui.add_markdown("", visible=False)
            """The step's executed motion and its duration (in view while the verdict is pending)."""
            self.confirm = self.approve_button(gui, "Confirm verdict",
                                               lambda: Decision("confirm", note="console: verdict confirmed"),
                                               color="green")
            self.success = self.button(gui.add_button("Mark success", disabled=True),
                                       lambda: Decision("override_success", note="console: operator says success"))
            self.failure = self.button(gui.add_button("Mark failure", color="orange", disabled=True),
                                       lambda: Decision("override_failure", note="console: operator says failure"))

    def new_step(self, step: int) -> None:
        self.images.visible = False
        self.verdict.content = "_No verification yet._"
        self.motion.visible = False

    def on_event(self, event: Any) -> None:
        if event.kind == "executed":
            data = event.data
            how = "completed" if data.get("completed") else "stopped" if data.get("stopped") else "ended"
            err = data.get("final_tcp_error_m")
            tail = f", final TCP error {1000 * float(err):.1f} mm" if err is not None else ""
            self.motion.content = (f"_Step {event.step} motion {how} in "
                                   f"{float(data.get('duration_s') or 0.0):.1f} s{tail}._")
            self.motion.visible = True
        elif event.kind == "verification":
            data = event.data
            self.images.image = side_by_side([data.get("start"), data.get("current"), data.get("target")],
                                             ["start", "current", "target"])
            self.images.visible = True
            self.verdict.content = verdict_markdown(data)

    def fill(self, request: DecisionRequest) -> None:
        self.verdict.content = verdict_markdown(request.payload)
