"""Run directory of one episode: append-only JSONL event log and per-step artifacts.

Layout::

    <runs_root>/<episode_id>/
        events.jsonl                 one JSON object per line, fsynced per event (append-only)
        closed_loop_summary.json     written at the end (and on failure)
        resume_state.npz             what ``novaplan resume`` needs, saved after every completed step
        step_NNN/grid.png, flow.png, scores.json, trajectory.npz, sidecar_truth.json
        step_NNN/execution_step/     NovaPlan's relative_ee_transforms.npy & co.
"""

from __future__ import annotations

import json
import os
import time
import uuid
from pathlib import Path

import numpy as np

from novaplan_core.atomic import JsonlRead, atomic_write_json, atomic_write_png, read_jsonl


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def new_episode_id(task: str, seed: int) -> str:
    return f"{time.strftime('%Y%m%d_%H%M%S')}_{task}_s{seed}_{uuid.uuid4().hex[:6]}"


EVENTS_FILE = "events.jsonl"


def read_events(run_dir: Path) -> JsonlRead:
    """The records of ``run_dir/events.jsonl``; a torn line (a kill mid-write) is skipped and listed."""
    return read_jsonl(Path(run_dir) / EVENTS_FILE)


class EpisodeLog:
    """Writes an episode's events and artifacts; every event is on disk before the next starts.

    Artifacts are written atomically (``novaplan_core.atomic``); events are appended and fsynced.
    """

    def __init__(self, runs_root: Path, episode_id: str, *, reopen: bool = False):
        """Args:
            reopen: append to an existing run directory (``novaplan resume``) instead of creating it.
        """
        self.dir = Path(runs_root) / episode_id
        if reopen:
            if not (self.dir / EVENTS_FILE).is_file():
                raise FileNotFoundError(f"{self.dir} has no {EVENTS_FILE} to append to")
        else:
            self.dir.mkdir(parents=True, exist_ok=False)
        self.episode_id = episode_id
        path = self.dir / EVENTS_FILE
        if reopen and path.stat().st_size > 0:
            with open(path, "rb") as fh:
                fh.seek(-1, os.SEEK_END)
                torn_tail = fh.read(1) != b"\n"
        else:
            torn_tail = False
        self._events = open(path, "a", encoding="utf-8")
        if torn_tail:  # keep the torn line on a line of its own: readers skip it, the next event parses
            self._events.write("\n")
            self._events.flush()

    def event(self, kind: str, step: int, **data) -> dict:
        rec = {"t": time.time(), "kind": kind, "step": step, **_jsonable(data)}
        self._events.write(json.dumps(rec) + "\n")
        self._events.flush()
        os.fsync(self._events.fileno())
        return rec

    def step_dir(self, step: int) -> Path:
        d = self.dir / f"step_{step:03d}"
        d.mkdir(exist_ok=True)
        return d

    def write_image(self, step: int, name: str, rgb: np.ndarray) -> Path:
        """Write ``step_NNN/<name>`` (an (H, W, 3) uint8 RGB image, PNG) atomically."""
        return atomic_write_png(self.step_dir(step) / name, rgb)

    def write_json(self, path: Path, data) -> Path:
        """Write ``data`` (numpy values converted) as indented JSON at ``path``, atomically."""
        return atomic_write_json(Path(path), _jsonable(data))

    def close(self) -> None:
        if not self._events.closed:
            self._events.close()
