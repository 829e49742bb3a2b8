"""Who may decide: one controlling operator at a time, any number of read-only viewers.

Every browser tab is a viser client and sees the whole console. Only the client that
presented the console's control token (the one ``novaplan console`` prints, shared
with the HTTP API) may answer decisions; the others are viewers. viser does not
expose the page's URL to the server, so the token is pasted into a per-client
"Control token" field rather than read from ``?token=``. Control passes on when the
controller releases it or disconnects; per-client widgets are rebuilt on every
(re)connect, because a reconnected browser is a new viser client.

Shared GUI inputs (text, numbers, dropdowns) are one value for every client, so a
viewer typing into one would change what the controller submits: ``guard`` puts
such an input back to its last controller-made value when a viewer edits it.
"""

from __future__ import annotations

import logging
import secrets
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import viser
from viser._messages import GuiUpdateMessage  # per-client property updates (no public API for them)

log = logging.getLogger(__name__)

VIEWER_NOTE = ("**Viewer — read only.** The decision controls are greyed out in this browser: paste the "
               "control token and press *Take control* to decide. E-STOP works for everyone.")
CONTROLLER_NOTE = "**You control this console.** Other browsers only watch."
TAKEN_NOTE = ("**Viewer — read only.** The decision controls are greyed out in this browser: another "
              "operator controls this console. E-STOP works for everyone.")


@dataclass
class _ClientControls:
    """The per-client widgets of one connected browser."""

    note: viser.GuiMarkdownHandle
    token: viser.GuiTextHandle
    take: viser.GuiButtonHandle
    release: viser.GuiButtonHandle


class ControlGate:
    """The control token check and the controller's client ID.

    Args:
        server: The viser server (its client connect/disconnect hooks are used).
        token: The control token; a client that enters it becomes the controller when
            nobody else is.
        order: viser order of the per-client "Control" folder (small: near the top).
    """

    def __init__(self, server: viser.ViserServer, token: str, *, order: float | None = None):
        self._server = server
        self._token = token
        self._order = order
        self._lock = threading.Lock()
        self._controller: int | None = None
        self._clients: dict[int, _ClientControls] = {}
        self._lockable: Callable[[], list[Any]] = list
        server.on_client_connect(self._connected)
        server.on_client_disconnect(self._disconnected)

    @property
    def controller_id(self) -> int | None:
        """viser client ID of the controlling browser, None when nobody controls."""
        with self._lock:
            return self._controller

    def allows(self, client_id: int | None) -> bool:
        """True if ``client_id`` may decide (None: a server-side call, e.g. a test or the API)."""
        if client_id is None:
            return True
        with self._lock:
            return self._controller is not None and client_id == self._controller

    def take(self, client_id: int, token: str) -> str:
        """Make ``client_id`` the controller if ``token`` is right and nobody else controls.

        Returns:
            "" on success, else why not (shown to that client).
        """
        if not secrets.compare_digest(token.strip().encode(), self._token.encode()):
            return "Wrong token: this browser stays a viewer."
        with self._lock:
            if self._controller is not None and self._controller != client_id:
                return "Another operator controls this console; they must release control first."
            self._controller = client_id
        self._refresh_notes()
        return ""

    def release(self, client_id: int) -> None:
        """Give up control (no-op unless ``client_id`` is the controller)."""
        with self._lock:
            if self._controller != client_id:
                return
            self._controller = None
        self._refresh_notes()

    def refuse(self, client: Any) -> None:
        """Tell a viewer that its decision click was ignored (``client``: a viser ClientHandle or None)."""
        controls = self._clients.get(getattr(client, "client_id", -1))
        if controls is not None:
            controls.note.content = f"{self._note_for(client.client_id)}  \n_Ignored: viewers cannot decide._"

    def guard(self, handle: Any) -> None:
        """Put a shared input back to its last controller-made value whenever a viewer edits it."""
        last = [handle.value]  # server-side assignments come back here with client_id None

        def on_update(event: viser.GuiEvent) -> None:
            if self.allows(event.client_id):
                last[0] = handle.value
            elif handle.value != last[0]:
                handle.value = last[0]
                self.refuse(event.client)

        handle.on_update(on_update)

    # -- viewers see the decision controls disabled ----------------------------------------------

    def set_lockable(self, handles: Callable[[], list[Any]]) -> None:
        """The shared GUI controls that decide (``handles()`` lists them); viewers see them disabled."""
        self._lockable = handles
        self.sync_viewers()

    def sync_viewers(self) -> None:
        """Send each viewer's browser ``disabled`` for every decision control, the controller the real state.

        viser's GUI is shared, so a control enabled for the controller is enabled in every
        browser; this overrides the property in the viewers' pages only (the server's state,
        and what the controller sees, is unchanged). Call it after controls are enabled.
        """
        handles = [h for h in self._lockable() if getattr(h, "_impl", None) is not None]
        clients = self._server.get_clients()
        with self._lock:
            controller = self._controller
        for client_id in list(self._clients):
            client = clients.get(client_id)
            connection = getattr(client, "_websock_connection", None)
            if connection is None:
                continue
            for h in handles:
                locked = True if client_id != controller else bool(h.disabled)
                if client_id != controller and h.disabled:
                    continue  # disabled for everyone already
                try:
                    connection.queue_message(GuiUpdateMessage(h._impl.uuid, {"disabled": locked}))
                except Exception:  # the client went away
                    log.debug("could not lock the controls of client %d", client_id, exc_info=True)
                    break

    # -- per-client widgets ---------------------------------------------------------------------

    def _note_for(self, client_id: int) -> str:
        with self._lock:
            controller = self._controller
        if controller == client_id:
            return CONTROLLER_NOTE
        return VIEWER_NOTE if controller is None else TAKEN_NOTE

    def _connected(self, client: viser.ClientHandle) -> None:
        gui = client.gui
        with gui.add_folder("Control", order=self._order):
            note = gui.add_markdown(self._note_for(client.client_id))
            token = gui.add_text("Control token", "", hint="The token `novaplan console` printed.")
            take = gui.add_button("Take control", color="blue")
            release = gui.add_button("Release control", visible=False)
        controls = _ClientControls(note, token, take, release)
        self._clients[client.client_id] = controls
        take.on_click(lambda _: self._take_clicked(client))
        release.on_click(lambda _: self.release(client.client_id))
        self.sync_viewers()

    def _take_clicked(self, client: viser.ClientHandle) -> None:
        controls = self._clients.get(client.client_id)
        if controls is None:
            return
        why = self.take(client.client_id, str(controls.token.value))
        controls.token.value = ""  # type: ignore[misc]  # viser's setter
        if why:
            controls.note.content = f"{self._note_for(client.client_id)}  \n_{why}_"

    def _disconnected(self, client: viser.ClientHandle) -> None:
        self._clients.pop(client.client_id, None)
        with self._lock:
            was_controller = self._controller == client.client_id
            if was_controller:
                self._controller = None
        if was_controller:
            log.info("the controlling browser (client %d) disconnected; control is free", client.client_id)
            self._refresh_notes()

    def _refresh_notes(self) -> None:
        self.sync_viewers()
        for client_id, controls in list(self._clients.items()):
            try:
                is_controller = self.controller_id == client_id
                controls.note.content = self._note_for(client_id)
                controls.take.visible = not is_controller
                controls.token.visible = not is_controller
                controls.release.visible = is_controller
            except Exception:  # the client went away between the listing and the update
                log.debug("could not refresh the control note of client %d", client_id, exc_info=True)


def answer_gate(gate: ControlGate | None, event: Any) -> bool:
    """True if the GUI ``event`` (a viser GuiEvent) comes from a client allowed to decide."""
    if gate is None:
        return True
    client_id = getattr(event, "client_id", None)
    if gate.allows(client_id):
        return True
    gate.refuse(getattr(event, "client", None))
    return False


Gate = Callable[[Any], bool]
"""A panel's permission check: called with the viser event, True if it may answer."""
