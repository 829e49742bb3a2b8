"""The recovery panel (``review_recovery``): the red-star contact, mode, finger and prompt P, editable.

The contact is shown zoomed, in the full view and as a red sphere in 3D (``contact_view``).

Clicking the scene in 3D while a recovery is pending moves the star: the click's ray
is matched to the nearest point of the step's observation cloud, and that point is
projected with the camera intrinsics to the contact pixel.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import viser

from app.console.contact_view import CROP_ZOOM, contact_crop, contact_overview, contact_point_world
from app.console.control import ControlGate, Gate
from app.console.panel_base import PLACEHOLDER, KindPanel
from novaplan_core.errors import ConfigError
from novaplan_core.planning.annotate import STAR_RED
from novaplan_core.supervisor import Decision, DecisionRequest
from novaplan_core.types import Observation

RAY_TOLERANCE_M = 0.03
"""Farthest a cloud point may lie from the click's ray and still be taken as the clicked point, metres."""
CLOUD_STRIDE = 2
"""Pixel stride of the cloud a click is matched against."""
MODES = ("grasp", "non_prehensile")
FINGERS = ("thumb", "index", "middle", "ring", "pinky")
MARKER_NAME = "/recovery/contact"
"""Scene node of the contact's red sphere in the 3D view."""
MARKER_RADIUS_M = 0.009
"""Radius of that sphere, metres."""
MARKER_LABEL = "★ contact"
"""Text drawn on top of the scene at the contact (a red sphere on a red block is easy to miss)."""


def pixel_from_ray(obs: Observation, ray_origin: np.ndarray, ray_direction: np.ndarray,
                   tolerance_m: float = RAY_TOLERANCE_M, stride: int = CLOUD_STRIDE) -> tuple[float, float] | None:
    """The (u, v) pixel of the observation point nearest a world-frame ray, or None if none is near it.

    Args:
        obs: The observation whose depth gives the cloud (camera frame -> world by ``T_world_cam``).
        ray_origin: (3,) world frame, metres.
        ray_direction: (3,) world frame (any length).
        tolerance_m: Largest point-to-ray distance accepted, metres.
        stride: Pixel stride of the cloud.
    """
    depth = np.asarray(obs.depth, dtype=np.float64)[::stride, ::stride]
    v, u = np.nonzero(np.isfinite(depth) & (depth > 0))
    if u.size == 0:
        return None
    z = depth[v, u]
    u, v = u * stride, v * stride
    k = obs.intrinsics
    p_cam = np.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], axis=1)
    T = np.asarray(obs.T_world_cam, dtype=np.float64)
    p_world = p_cam @ T[:3, :3].T + T[:3, 3]
    o = np.asarray(ray_origin, dtype=np.float64)
    d = np.asarray(ray_direction, dtype=np.float64)
    d = d / max(float(np.linalg.norm(d)), 1e-12)
    rel = p_world - o
    t = rel @ d
    dist = np.linalg.norm(rel - t[:, None] * d, axis=1)
    dist[t <= 0] = np.inf
    # Of the points near the ray, the first one along it is what the click hit.
    near = np.nonzero(dist < tolerance_m)[0]
    if near.size == 0:
        return None
    best = near[np.argmin(t[near] + 2.0 * dist[near])]
    x = np.linalg.inv(T) @ np.append(p_world[best], 1.0)  # back into the camera, then the intrinsics
    pu, pv = k.fx * x[0] / x[2] + k.cx, k.fy * x[1] / x[2] + k.cy
    return float(np.clip(pu, 0, k.width - 1)), float(np.clip(pv, 0, k.height - 1))


class RecoveryPanel(KindPanel):
    """Approve the planned recovery, or edit its mode, contact pixel, finger and prompt P.

    The star is shown twice: a crop around the contact enlarged ``CROP_ZOOM`` times (the star
    at the model's scale), then the full view with a star sized for the panel; a red sphere
    marks the contact in the 3D view. Approve sends what the fields show (``KindPanel``).
    """

    TITLE = "recovery"

    def __init__(self, server: viser.ViserServer, *, submit: Callable[[Decision], None], gate: Gate,
                 control: ControlGate | None = None):
        super().__init__("review_recovery", submit, gate)
        self._server = server
        self._obs: Observation | None = None
        self._clicking = False
        self._baseline: dict[str, Any] = {}
        self._marker: Any = None
        self._marker_label: Any = None
        self.clicked_px: tuple[float, float] | None = None
        """The contact pixel of the last click in the 3D view (set before the u and v fields, which update
        one after the other), or None before any click."""
        gui = server.gui
        with self.panel_folder(gui, "Recovery"):
            self.info = gui.add_markdown("_No recovery pending._")
            self.crop = gui.add_image(PLACEHOLDER, label=f"Contact, zoomed x{CROP_ZOOM}", format="jpeg",
                                      jpeg_quality=90, visible=False)
            self.u = gui.add_number("Contact u", 0.0, min=0.0, step=1.0, disabled=True,
                                    hint="Pixel column of the star; or click the object in the 3D view.")
            self.v = gui.add_number("Contact v", 0.0, min=0.0, step=1.0, disabled=True,
                                    hint="Pixel row of the star; or click the object in the 3D view.")
            self.mode = gui.add_dropdown("Recovery mode", MODES, initial_value="non_prehensile", disabled=True)
            self.finger = gui.add_dropdown("Contact finger", FINGERS, initial_value="index", disabled=True)
            # The buttons before the long fields, so that they are in view under the status line.
            self.approve = self.approve_button(gui, "Approve recovery",
                                               lambda: Decision("approve", note="console: approve recovery"),
                                               color="green")
            self.edit = self.button(gui.add_button("Submit recovery edit", disabled=True), self._edited)
            self.prompt = gui.add_text("Prompt P", "", multiline=True, disabled=True,
                                       hint="Sent with Approve too (the line above the button names an edit).")
            self.image = gui.add_image(PLACEHOLDER, label="Full view (white box: the zoomed part)", format="jpeg",
                                       jpeg_quality=90, visible=False)
        for field in (self.u, self.v):  # the field shows what is sent: a click's tenth of a pixel too
            field.precision = 1
        self._controls += [self.mode, self.u, self.v, self.finger, self.prompt]
        if control is not None:
            for handle in (self.mode, self.u, self.v, self.finger, self.prompt):
                control.guard(handle)
        self.u.on_update(lambda _: self._redraw_star())
        self.v.on_update(lambda _: self._redraw_star())
        self.watch(self.mode, self.u, self.v, self.finger, self.prompt)

    def has_fields(self) -> bool:
        return True

    def _values(self) -> dict[str, Any]:
        return {"mode": str(self.mode.value), "u": float(self.u.value), "v": float(self.v.value),
                "finger": str(self.finger.value), "prompt": str(self.prompt.value)}

    def edits(self) -> list[str]:
        if self._request is None or not self._baseline:
            return []
        now, was = self._values(), self._baseline
        changes = []
        if now["mode"] != was["mode"]:
            changes.append(f"mode {was['mode']} → {now['mode']}")
        if now["mode"] == "non_prehensile":
            if (now["u"], now["v"]) != (was["u"], was["v"]):
                changes.append(f"contact u/v {was['u']:g}/{was['v']:g} → {now['u']:g}/{now['v']:g}")
            if now["finger"] != was["finger"]:
                changes.append(f"finger {was['finger']} → {now['finger']}")
            if now["prompt"].strip() != was["prompt"].strip():
                changes.append("prompt P edited")
        return changes

    def edited_decision(self) -> Decision | None:
        return self._edited()

    def edited_label(self) -> str:
        return "Approve edited recovery"

    def new_step(self, step: int) -> None:
        self.info.content = "_No recovery pending._"
        self.crop.visible = False
        self.image.visible = False
        self._baseline = {}
        self._remove_marker()

    def on_event(self, event: Any) -> None:
        data = event.data
        if event.kind == "observation" and data.get("obs") is not None:
            self._obs = data["obs"]
        elif event.kind in ("recovery_proposed", "recovery_mode"):
            plan = data.get("plan")
            if plan is not None:
                self.info.content = (f"**{plan.mode}** — {plan.why_this_mode}  \n"
                                     f"{plan.discrepancy_summary}  \n_action:_ {plan.action}")
                if plan.contact_px is not None:
                    self._show_contact((float(plan.contact_px[0]), float(plan.contact_px[1])))
                    return
            annotated = data.get("annotated")
            if annotated is None and self._obs is not None:
                annotated = self._obs.rgb
            if annotated is not None:
                self.image.image = np.ascontiguousarray(annotated)
                self.image.visible = True
                self.crop.visible = False

    def fill(self, request: DecisionRequest) -> None:
        p = request.payload
        w, h = (p.get("image_size") or [640, 480])[:2]
        self.info.content = (f"**Attempt {p.get('attempt')}: {p.get('mode')}** — {p.get('why', '')}  \n"
                             f"{p.get('summary', '')}  \n_action:_ {p.get('action', '')}")
        self.u.max, self.v.max = float(w - 1), float(h - 1)
        self._baseline = {}  # the fills below call the watchers: no "edited" line for the planner's own values
        if p.get("mode") in MODES:
            self.mode.value = p["mode"]  # type: ignore[misc]  # viser's setter
        fingers = tuple(p.get("fingers") or FINGERS)
        self.finger.options = fingers
        if p.get("finger") in fingers:
            self.finger.value = p["finger"]  # type: ignore[misc]  # viser's setter
        contact = p.get("contact_px")
        if contact is not None:
            self.u.value, self.v.value = float(contact[0]), float(contact[1])  # type: ignore[misc]  # viser's setter
        self.prompt.value = str(p.get("prompt") or "")  # type: ignore[misc]  # viser's setter
        self._baseline = self._values()
        if contact is not None:
            self._redraw_star()

    def enable(self, request: DecisionRequest) -> None:
        super().enable(request)
        if not self._clicking:
            self._server.scene.on_click()(self._scene_clicked)
            self._clicking = True

    def disable(self) -> None:
        super().disable()
        if self._clicking:
            self._server.scene.remove_click_callback(self._scene_clicked)
            self._clicking = False

    def _scene_clicked(self, event: Any) -> None:
        if self.request is None or self._obs is None or not self._gate(event):
            return
        uv = pixel_from_ray(self._obs, np.asarray(event.ray_origin), np.asarray(event.ray_direction))
        if uv is None:
            return
        self.clicked_px = (round(uv[0], 1), round(uv[1], 1))
        self.u.value, self.v.value = self.clicked_px  # type: ignore[misc]  # viser's setter
        if self.mode.value != "non_prehensile":
            self.mode.value = "non_prehensile"  # type: ignore[misc]  # viser's setter

    def _redraw_star(self) -> None:
        if self._obs is None or self.request is None:
            return
        self._show_contact((float(self.u.value), float(self.v.value)))

    def _show_contact(self, uv: tuple[float, float]) -> None:
        """Draw the star at ``uv`` on the crop and the full view, and mark it in 3D."""
        if self._obs is None:
            return
        rgb = np.asarray(self._obs.rgb)
        try:
            crop, full = contact_crop(rgb, uv), contact_overview(rgb, uv)
        except ConfigError:  # a pixel outside the image: the submit names the problem
            return
        self.crop.image, self.image.image = crop, full
        self.crop.visible = self.image.visible = True
        point = contact_point_world(self._obs, uv)
        if point is None:
            self._remove_marker()
        elif self._marker is None:
            self._marker = self._server.scene.add_icosphere(MARKER_NAME, radius=MARKER_RADIUS_M, color=STAR_RED,
                                                            position=point, cast_shadow=False)
            self._marker_label = self._server.scene.add_label(f"{MARKER_NAME}_label", MARKER_LABEL, position=point,
                                                              anchor="bottom-left", depth_test=False)
        else:
            self._marker.position = point
            if self._marker_label is not None:
                self._marker_label.position = point

    def _remove_marker(self) -> None:
        for handle in (self._marker, self._marker_label):
            if handle is not None:
                handle.remove()
        self._marker = self._marker_label = None

    def _edited(self) -> Decision | None:
        mode = str(self.mode.value)
        data: dict[str, Any] = {"mode": mode}
        if mode == "non_prehensile":
            data["contact_px"] = [float(self.u.value), float(self.v.value)]
            data["finger"] = str(self.finger.value)
            if str(self.prompt.value).strip():
                data["prompt"] = str(self.prompt.value)
        return Decision("edit", data=data, note="console: recovery edited by the operator")
