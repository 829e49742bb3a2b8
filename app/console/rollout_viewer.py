"""The rollout viewer: every candidate of the pending rollout choice, large, playable, side by side.

The side panel's grid image is the VLM's view (1310x496 for eight candidates) squeezed to
the panel's width, where the tiles' text cannot be read. *Open rollout viewer* opens a
large floating window for that browser only (viser's modal is a fixed ~350 px column,
too narrow): the grid at full resolution, and one row per candidate with its score and
reason over one image holding its video frame and its flow image side by side, all
videos on one shared *Frame* scrubber (*Play* advances it), with *Pick* and *Rescore*
buttons per candidate that answer the pending rollout choice like the panel's own (the
controlling browser only; a viewer's are greyed out). A rescore's acknowledgement and
then its new score are written into the viewer and the panel.

The frames come from ``RecordingImaginer``, a pass-through around the episode's
imaginer that keeps what it imagined: the loop publishes scores and images of a batch
but not the videos. The last ``m`` rollouts imagined before a ``rollouts_scored`` event
are the batch's new candidates, in seed order, and take the highest ``m`` IDs of the
event (a first batch or a regeneration: all IDs; *More rollouts*: the appended IDs; a
rescore imagines nothing).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import viser

from app.console.rollout_panel import _field
from novaplan_core.supervisor import Decision

log = logging.getLogger(__name__)

TILE_WIDTH_PX = 320
"""Width each candidate's frame and flow image are sent at in the viewer, pixels."""
WINDOW_PX = (1180, 930)
"""Width and height of the floating viewer window, CSS pixels (the 1600x1000 page minus the side panel)."""
PLAY_FPS = 8.0
"""Frames per second of *Play* (the scrubber's rate; the rollouts are 16 fps), Hz."""
KEPT_BATCHES = 64
"""Most imagined rollouts the recorder keeps between two scored batches."""


def side_by_side_row(frame: np.ndarray | None, flow: np.ndarray | None, width_px: int = TILE_WIDTH_PX) -> np.ndarray:
    """(h, 2 * w + 8, 3) uint8: a candidate's video frame and its flow image side by side, grey where missing."""
    tiles = [_downscale(x, width_px) if x is not None else None for x in (frame, flow)]
    h, w = next(((t.shape[0], t.shape[1]) for t in tiles if t is not None), (240, width_px))
    out = np.full((h, 2 * w + 8, 3), 255, np.uint8)
    for k, t in enumerate(tiles):
        x0 = k * (w + 8)
        if t is None:
            out[:, x0:x0 + w] = 200
        else:
            out[: min(h, t.shape[0]), x0:x0 + min(w, t.shape[1])] = t[:h, :w]
    return out


def _downscale(image: np.ndarray, width_px: int = TILE_WIDTH_PX) -> np.ndarray:
    """(H, W, 3) uint8 reduced by an integer stride to about ``width_px`` wide (no resampling library)."""
    image = np.asarray(image)
    stride = max(1, int(round(image.shape[1] / width_px)))
    return np.ascontiguousarray(image[::stride, ::stride, :3])


class RecordingImaginer:
    """Pass-through ``Imaginer`` that keeps every rollout it imagines (see the module docstring)."""

    def __init__(self, inner: Any):
        self._inner = inner
        self._lock = threading.Lock()
        self._recent: list[Any] = []
        """Rollouts imagined since the last ``take_batch``, in finishing order."""
        self.name = getattr(inner, "name", "recorded")

    def __getattr__(self, name: str) -> Any:  # max_workers() and anything else the loop asks for
        return getattr(self._inner, name)

    def imagine(self, *args: Any, **kwargs: Any) -> Any:
        rollout = self._inner.imagine(*args, **kwargs)
        with self._lock:
            self._recent.append(rollout)
            del self._recent[:-KEPT_BATCHES]
        return rollout

    def take_batch(self, rollout_ids: Sequence[int]) -> dict[int, np.ndarray]:
        """Frames (T, H, W, 3) uint8 of the candidates imagined since the last call, by grid ID."""
        with self._lock:
            recent, self._recent = self._recent, []
        ids = sorted(int(i) for i in rollout_ids)
        m = min(len(recent), len(ids))
        if m == 0:
            return {}
        new = sorted(recent[-m:], key=lambda r: int(getattr(r, "seed", 0)))
        return {rid: np.asarray(r.frames) for rid, r in zip(ids[-m:], new, strict=True)}


class _ClientViewer:
    """One browser's open viewer window and its widgets."""

    def __init__(self, window: Any, frame: Any, play: Any, rows: dict[int, tuple[Any, Any, Any]], ack: Any):
        self.window, self.frame, self.play, self.rows, self.ack = window, frame, play, rows, ack
        self.closed = False


class RolloutViewer:
    """The per-browser rollout viewer window (``open`` it from a button's click event).

    Args:
        server: the viser server.
        answer: ``answer(event, decision)``: submits ``decision`` for the pending rollout choice
            if the clicking client may decide (the panel's gate); returns True when submitted.
        on_ack: called with a line to show in the panel too (e.g. the rescore acknowledgement).
    """

    def __init__(self, server: viser.ViserServer, answer: Callable[[Any, Decision], bool],
                 on_ack: Callable[[str], None] | None = None, may_decide: Callable[[int], bool] | None = None):
        self._server = server
        self._may_decide = may_decide or (lambda _client_id: True)
        self._answer = answer
        self._on_ack = on_ack
        self._lock = threading.Lock()
        self.grid: np.ndarray | None = None
        self.flows: dict[int, np.ndarray] = {}
        self.frames: dict[int, np.ndarray] = {}
        self.scores: dict[int, tuple[float, bool, str]] = {}
        """rollout ID -> (score, success, reason) of the current batch."""
        self.step: int | None = None
        self._clients: dict[int, _ClientViewer] = {}
        self._rescoring: dict[int, float] = {}
        """rollout ID -> its score before a rescore the operator asked for."""
        self.last_ack = ""
        """The latest acknowledgement line (rescore requested / rescored)."""
        self._stop = threading.Event()
        self._player = threading.Thread(target=self._play_loop, name="rollout-viewer-play", daemon=True)
        self._player.start()

    # -- data ------------------------------------------------------------------------------------

    def new_step(self, step: int) -> None:
        """Forget the last step's candidates and close every open viewer."""
        with self._lock:
            self.step, self.grid, self.flows, self.frames, self.scores = step, None, {}, {}, {}
            self._rescoring = {}
            clients, self._clients = self._clients, {}
        for viewer in clients.values():
            _close(viewer)

    def show_scored(self, step: int, grid: np.ndarray, flow_images: Sequence[np.ndarray], scores: Sequence[object],
                    frames: dict[int, np.ndarray]) -> None:
        """A scored batch (``rollouts_scored``): remember it, refresh open viewers, acknowledge rescores."""
        acks = []
        with self._lock:
            self.step = step
            self.grid = np.asarray(grid)
            self.frames.update(frames)
            new_scores = {}
            for i, s in enumerate(scores):
                rid = int(_field(s, "rollout_id", i))
                new_scores[rid] = (float(_field(s, "score", 0.0)), bool(_field(s, "success", False)),
                                   str(_field(s, "reason", "")))
                if i < len(flow_images):
                    self.flows[rid] = _downscale(flow_images[i])
            for rid, before in list(self._rescoring.items()):
                if rid in new_scores:
                    acks.append(f"Rescored rollout {rid}: {before:.2f} → {new_scores[rid][0]:.2f} "
                                f"({new_scores[rid][2][:80]})")
                    del self._rescoring[rid]
            self.scores = new_scores
            clients = list(self._clients.items())
        for line in acks:
            self._acknowledge(line)
        for client_id, viewer in clients:
            client = self._server.get_clients().get(client_id)
            if client is not None:
                _close(viewer)
                self.open(client)

    def close_all(self) -> None:
        """Close every open viewer (the rollout choice is over: the next panels need the 3D view)."""
        with self._lock:
            clients, self._clients = self._clients, {}
        for viewer in clients.values():
            _close(viewer)

    def frame_count(self) -> int:
        """Frames on the shared scrubber (the longest candidate video; 1 when none is recorded)."""
        with self._lock:
            return max([len(f) for f in self.frames.values()] or [1])

    # -- the window ------------------------------------------------------------------------------

    def open(self, client: Any) -> None:
        """Open (or reopen) the viewer in ``client``'s browser (a viser ClientHandle)."""
        with self._lock:
            old = self._clients.pop(client.client_id, None)
            grid, scores, flows = self.grid, dict(self.scores), dict(self.flows)
            frames = {k: v for k, v in self.frames.items()}
            step = self.step
        if old is not None:
            _close(old)
        gui = client.gui
        n_frames = max([len(f) for f in frames.values()] or [1])
        locked = not self._may_decide(client.client_id)
        window = gui.add_panel()
        with window.add_tab(f"Rollouts of step {step}" if step is not None else "Rollouts"):
            gui.add_button("Close rollout viewer").on_click(lambda _: self._closed(client.client_id))
            if grid is None:
                gui.add_markdown("_No rollouts for this step yet._")
                ack = gui.add_markdown(self.last_ack or "")
                self._float(window)
                with self._lock:
                    self._clients[client.client_id] = _ClientViewer(window, None, None, {}, ack)
                return
            gui.add_markdown(f"**Grid at full resolution** ({grid.shape[1]}×{grid.shape[0]} px): "
                             "per tile the flow image on top, the last frame below, `ID: k`.")
            gui.add_image(np.ascontiguousarray(grid[..., :3]), format="jpeg", jpeg_quality=90)
            ack = gui.add_markdown(self.last_ack or (
                "_Viewer — read only: only the controlling browser picks or rescores._" if locked
                else "_Pick or rescore a candidate below; the panel's Rollout ID follows._"))
            frame = gui.add_slider("Frame", min=0, max=max(n_frames - 1, 1), step=1, initial_value=0,
                                   hint="One scrubber for every candidate's video.")
            play = gui.add_checkbox("Play", False, hint=f"Advance the frame at {PLAY_FPS:.0f} fps, looping.")
            rows: dict[int, tuple[Any, Any, Any]] = {}
            for rid in sorted(scores, key=lambda r: -scores[r][0]):
                score, ok, reason = scores[rid]
                video = frames.get(rid)
                gui.add_markdown(f"**ID {rid}** — score **{score:.2f}** ({'passes' if ok else 'fails'}) — {reason}"
                                 + ("" if video is not None else "  \n_(video not recorded)_"))
                img = gui.add_image(side_by_side_row(video[0] if video is not None else None, flows.get(rid)),
                                    label=f"ID {rid}: video | flow", format="jpeg", jpeg_quality=80)
                pick = gui.add_button(f"Pick rollout {rid}", color="green", disabled=locked)
                rescore = gui.add_button(f"Rescore rollout {rid}", disabled=locked)
                pick.on_click(lambda e, r=rid: self._pick(e, r))
                rescore.on_click(lambda e, r=rid: self._rescore(e, r))
                rows[rid] = (img, pick, rescore)
        self._float(window)
        viewer = _ClientViewer(window, frame, play, rows, ack)
        frame.on_update(lambda _: self._show_frame(viewer))
        with self._lock:
            self._clients[client.client_id] = viewer

    def _show_frame(self, viewer: _ClientViewer) -> None:
        t = int(viewer.frame.value)
        with self._lock:
            frames = dict(self.frames)
        with self._lock:
            flows = dict(self.flows)
        for rid, (img, _pick, _rescore) in viewer.rows.items():
            video = frames.get(rid)
            if video is not None:
                img.image = side_by_side_row(video[min(t, len(video) - 1)], flows.get(rid))

    def _play_loop(self) -> None:
        while not self._stop.wait(1.0 / PLAY_FPS):
            with self._lock:
                viewers = list(self._clients.values())
            for viewer in viewers:
                try:
                    if viewer.play is not None and viewer.play.value and viewer.frame is not None:
                        top = int(viewer.frame.max)
                        viewer.frame.value = (int(viewer.frame.value) + 1) % (top + 1)
                except Exception:  # the client went away
                    log.debug("rollout viewer playback skipped a closed viewer", exc_info=True)

    @staticmethod
    def _float(window: Any) -> None:
        window.float(x=12, y=12, width=WINDOW_PX[0], height=WINDOW_PX[1])

    def _closed(self, client_id: int) -> None:
        with self._lock:
            viewer = self._clients.pop(client_id, None)
        if viewer is not None:
            _close(viewer)

    def close(self) -> None:
        """Stop playback (console shutdown)."""
        self._stop.set()
        self._player.join(timeout=2.0)

    # -- answers ---------------------------------------------------------------------------------

    def _pick(self, event: Any, rid: int) -> None:
        if self._answer(event, Decision("pick", rollout_id=rid, note="console: picked in the rollout viewer")):
            self._acknowledge(f"Picked rollout {rid}: sent.")

    def _rescore(self, event: Any, rid: int) -> None:
        with self._lock:
            before = self.scores.get(rid, (0.0, False, ""))[0]
        if self._answer(event, Decision("rescore", rollout_id=rid, note="console: rescored in the rollout viewer")):
            with self._lock:
                self._rescoring[rid] = before
            self._acknowledge(f"Rescore of rollout {rid} requested (score {before:.2f}); scoring again…")

    def request_rescore_ack(self, rid: int) -> None:
        """Acknowledge a rescore sent from the panel (so its new score is reported here too)."""
        with self._lock:
            before = self.scores.get(rid, (0.0, False, ""))[0]
            self._rescoring[rid] = before
        self._acknowledge(f"Rescore of rollout {rid} requested (score {before:.2f}); scoring again…")

    def _acknowledge(self, line: str) -> None:
        self.last_ack = line
        with self._lock:
            viewers = list(self._clients.values())
        for viewer in viewers:
            try:
                viewer.ack.content = f"**{line}**"
            except Exception:
                log.debug("could not update a closed viewer", exc_info=True)
        if self._on_ack is not None:
            self._on_ack(line)


def _close(viewer: _ClientViewer) -> None:
    if viewer.closed:
        return
    viewer.closed = True
    try:
        viewer.window.remove()
    except Exception:  # already gone with its client
        log.debug("rollout viewer window already removed", exc_info=True)
