"""Run directory of one episode: append-only JSONL event log and per-step artifacts.

Layout::

    <runs_root>/<episode_id>/
        events.jsonl                 one JSON object per line, flushed per event
        closed_loop_summary.json     written at the end (and on failure)
        step_NNN/grid.png, flow.png, scores.json, trajectory.npz, sidecar_truth.json
        step_NNN/execution_step/     NovaPlan's relative_ee_transforms.npy & co.
"""

from __future__ import annotations

import json
import os
import time
import uuid
from pathlib import Path

import cv2
import numpy as np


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


class EpisodeLog:
    """Writes an episode's events and artifacts; every event is on disk before the next starts."""

    def __init__(self, runs_root: Path, episode_id: str):
        self.dir = Path(runs_root) / episode_id
        self.dir.mkdir(parents=True, exist_ok=False)
        self.episode_id = episode_id
        self._events = open(self.dir / "events.jsonl", "a", encoding="utf-8")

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
        path = self.step_dir(step) / name
        cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        return path

    def write_json(self, path: Path, data) -> Path:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(_jsonable(data), indent=2))
        os.replace(tmp, path)
        return path

    def close(self) -> None:
        if not self._events.closed:
            self._events.close()
