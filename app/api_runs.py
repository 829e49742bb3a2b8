"""What the API reads from run directories: episode summaries, event logs and artifacts.

Everything here treats ``<runs_root>/<episode_id>/`` as read-only input written by
``novaplan_core.episode.EpisodeLog`` (which may still be writing it), and rejects
any episode ID or artifact path that would reach outside it.
"""

from __future__ import annotations

import json
import logging
import os
import re
import threading
import uuid
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path, PurePosixPath
from typing import Any, Literal

from fastapi import HTTPException
from pydantic import BaseModel, Field

from novaplan_core.errors import NovaPlanError

log = logging.getLogger(__name__)

ARTIFACT_TYPES: dict[str, str] = {
    ".png": "image/png",
    ".json": "application/json",
    ".jsonl": "application/x-ndjson",
    ".npz": "application/octet-stream",
    ".npy": "application/octet-stream",
    ".mp4": "video/mp4",
    ".rrd": "application/octet-stream",
}
"""Run-directory files the API serves, by suffix."""
EPISODE_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")
EpisodeStatus = Literal["running", "succeeded", "failed", "aborted", "error", "incomplete"]


class EpisodeInfo(BaseModel):
    id: str
    task: str | None
    seed: int | None
    started: str | None = Field(description="ISO 8601 time (UTC) of the episode's first event.")
    status: EpisodeStatus
    steps: int = Field(description="Steps executed so far (recoveries included).")
    steps_completed: int | None = Field(description="Task steps achieved (from the summary, once written).")
    steps_total: int | None
    success: bool | None = Field(description="None until the episode has finished.")
    error: str | None
    thumbnail: str | None = Field(description="URL of the first step's start image (or grid), if any.")


class ArtifactInfo(BaseModel):
    path: str = Field(description="POSIX path relative to the run directory.")
    size: int = Field(description="Bytes.")
    media_type: str
    url: str


def read_events(path: Path) -> list[dict]:
    """The events of an ``events.jsonl``; a torn last line (being written) is skipped, NaN reads as None."""
    events = []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            if not line.strip():
                continue
            try:
                rec = json.loads(line, parse_constant=lambda _c: None)
            except json.JSONDecodeError:
                continue
            if isinstance(rec, dict):
                events.append(rec)
    return events


def _thumbnail(run_dir: Path, episode_id: str) -> str | None:
    for name in ("step_001/start.png", "step_001/grid.png"):
        if (run_dir / name).is_file():
            return f"/api/episodes/{episode_id}/artifacts/{name}"
    return None


def _iso(t: Any) -> str | None:
    """ISO 8601 (UTC) of a Unix time in seconds, None if it is not one."""
    if not isinstance(t, (int, float)) or isinstance(t, bool):
        return None
    try:
        return datetime.fromtimestamp(t, tz=UTC).isoformat()
    except (OverflowError, OSError, ValueError):
        return None


def episode_info(run_dir: Path, running: bool) -> EpisodeInfo:
    """What a run directory says about its episode."""
    events = read_events(run_dir / "events.jsonl")
    started = next((e for e in events if e.get("kind") == "episode_started"), {})
    steps = {e.get("step") for e in events if e.get("kind") == "step_done"}
    terminal = next((e.get("kind") for e in reversed(events) if e.get("kind") in ("aborted", "error")), None)
    summary: dict[str, Any] = {}
    summary_path = run_dir / "closed_loop_summary.json"
    if summary_path.is_file():
        try:
            loaded = json.loads(summary_path.read_text(encoding="utf-8"), parse_constant=lambda _c: None)
            summary = loaded if isinstance(loaded, dict) else {}
        except (OSError, json.JSONDecodeError):
            summary = {}
    t0 = started.get("t")
    error = summary.get("error")
    status: EpisodeStatus
    if running:
        status = "running"
    elif summary:
        status = "succeeded" if summary.get("success") else (
            "aborted" if str(error or "").startswith("EpisodeAborted") else "error" if error else "failed")
    else:
        status = "aborted" if terminal == "aborted" else "error" if terminal == "error" else "incomplete"

    def _int(v: Any) -> int | None:
        return v if isinstance(v, int) and not isinstance(v, bool) else None

    return EpisodeInfo(
        id=run_dir.name,
        task=started.get("task") if isinstance(started.get("task"), str) else summary.get("task"),
        seed=_int(started.get("seed", summary.get("seed"))),
        started=_iso(t0),
        status=status,
        steps=_int(summary.get("executed_steps")) or len(steps),
        steps_completed=_int(summary.get("steps_completed")),
        steps_total=_int(summary.get("steps_total")),
        success=bool(summary["success"]) if "success" in summary and not running else None,
        error=str(error) if error else None,
        thumbnail=_thumbnail(run_dir, run_dir.name),
    )


def inside(root: Path, run_dir: Path) -> bool:
    """True if ``run_dir`` and its ``events.jsonl``, links resolved, lie strictly inside ``root`` (resolved)."""
    try:
        top = Path(root).resolve(strict=True)
        d = run_dir.resolve(strict=True)
        events = (run_dir / "events.jsonl").resolve(strict=True)
    except (OSError, RuntimeError):  # missing, or a link loop
        return False
    return d != top and d.is_relative_to(top) and events.is_relative_to(d)


class RunIndex:
    """The episodes under ``runs_root``, re-read only when a run directory's files change."""

    def __init__(self, runs_root: Path):
        self.root = Path(runs_root)
        self._cache: dict[str, tuple[tuple, EpisodeInfo]] = {}
        self._lock = threading.Lock()

    def run_dir(self, episode_id: str) -> Path:
        """The run directory of ``episode_id``; HTTPException 400 for a malformed ID, 404 for an unknown one.

        A run directory (or its ``events.jsonl``) that is a link resolving outside the runs
        root is refused like an unknown one: nothing is read or written through it.
        """
        if not EPISODE_ID_RE.match(episode_id) or ".." in episode_id:
            raise HTTPException(400, f"episode id {episode_id!r} is malformed: expected letters, digits, "
                                     "'_', '-' and '.' (as GET /api/episodes lists them)")
        d = self.root / episode_id
        if not (d / "events.jsonl").is_file():
            raise HTTPException(404, f"no episode {episode_id!r} in the runs directory; GET /api/episodes lists them")
        if not inside(self.root, d):
            raise HTTPException(404, f"episode {episode_id!r} is a link that leaves the runs directory; refused")
        return d

    def list(self, running_id: str | None, limit: int) -> list[EpisodeInfo]:
        if not self.root.is_dir():
            return []
        dirs = [d for d in self.root.iterdir()
                if EPISODE_ID_RE.match(d.name) and (d / "events.jsonl").is_file() and inside(self.root, d)]
        infos = []
        for d in dirs:
            try:
                infos.append(self._info(d, d.name == running_id))
            except OSError as exc:  # a run directory removed while listing
                log.debug("skipping %s: %s", d, exc)
        infos.sort(key=lambda i: (i.started or "", i.id), reverse=True)
        return infos[:limit]

    def _info(self, d: Path, running: bool) -> EpisodeInfo:
        key_files = [d / "events.jsonl", d / "closed_loop_summary.json", d / "step_001"]
        key = (running, *((p.stat().st_mtime_ns, p.stat().st_size) if p.exists() else None for p in key_files))
        with self._lock:
            hit = self._cache.get(d.name)
        if hit is not None and hit[0] == key:
            return hit[1]
        info = episode_info(d, running)
        with self._lock:
            self._cache[d.name] = (key, info)
        return info


def artifact_file(run_dir: Path, path: str) -> Path:
    """``path`` inside ``run_dir``; HTTPException 400 for anything that leaves it or is not an artifact."""
    pure = PurePosixPath(path)
    if "\\" in path or "\x00" in path or any(not p or p.startswith(".") for p in path.split("/")):
        raise HTTPException(400, f"artifact path {path!r} must be relative inside the run directory: "
                                 "'/'-separated names, none empty or starting with '.'")
    if pure.suffix.lower() not in ARTIFACT_TYPES:
        raise HTTPException(400, f"artifact {path!r} has an unsupported type; allowed: {sorted(ARTIFACT_TYPES)}")
    root = run_dir.resolve()
    missing = HTTPException(404, f"no artifact {path!r}; GET /api/episodes/{run_dir.name}/artifacts lists them")
    try:
        target = (root / pure).resolve()
        if not target.is_relative_to(root):  # a symlink pointing out of the run directory
            raise HTTPException(400, f"artifact path {path!r} leaves the run directory")
        if not target.is_file():
            raise missing
    except OSError as exc:  # e.g. a name longer than the filesystem allows
        raise missing from exc
    return target


def list_artifacts(run_dir: Path) -> list[ArtifactInfo]:
    """The files ``artifact_file`` would serve (links pointing out of the run directory are left out)."""
    out = []
    root = run_dir.resolve()
    for p in sorted(run_dir.rglob("*")):
        rel = p.relative_to(run_dir)
        if (not p.is_file() or p.suffix.lower() not in ARTIFACT_TYPES
                or any(part.startswith(".") for part in rel.parts) or not p.resolve().is_relative_to(root)):
            continue
        out.append(ArtifactInfo(path=rel.as_posix(), size=p.stat().st_size,
                                media_type=ARTIFACT_TYPES[p.suffix.lower()],
                                url=f"/api/episodes/{run_dir.name}/artifacts/{rel.as_posix()}"))
    return out


def export_recording(run_dir: Path) -> Path:
    """``run_dir/recording.rrd``, exported again when the event log is newer; 501 without the exporter."""
    try:
        from app.recording import export_rrd
    except ImportError as exc:
        raise HTTPException(501, f"rerun recordings are not available: app.recording could not be imported "
                                 f"({exc})") from exc
    out = run_dir / "recording.rrd"
    events = run_dir / "events.jsonl"
    if out.is_file() and out.stat().st_mtime_ns >= events.stat().st_mtime_ns:
        return out
    tmp = run_dir / f".recording.{uuid.uuid4().hex}.rrd"
    try:
        export_rrd(run_dir, tmp)
        os.replace(tmp, out)
    except ImportError as exc:  # the exporter is there, the rerun SDK is not
        raise HTTPException(501, f"rerun recordings are not available: {exc}") from exc
    except NovaPlanError as exc:
        raise HTTPException(409, f"could not export the recording of {run_dir.name}: {exc}") from exc
    finally:
        tmp.unlink(missing_ok=True)
    return out


class RecordingCache:
    """Rerun recordings built at most once per run and event-log version, one build per run at a time.

    Args:
        export: ``export(run_dir) -> path`` that (re)builds ``run_dir/recording.rrd``.
    """

    def __init__(self, export: Callable[[Path], Path] = export_recording):
        self._export = export
        self._locks: dict[str, threading.Lock] = {}
        self._guard = threading.Lock()
        self.builds = 0
        """Exports started (concurrent requests for one run share one)."""

    @staticmethod
    def fresh(run_dir: Path) -> Path | None:
        """``run_dir/recording.rrd`` if it is there and not older than the event log, else None."""
        out = run_dir / "recording.rrd"
        try:
            if out.is_file() and out.stat().st_mtime_ns >= (run_dir / "events.jsonl").stat().st_mtime_ns:
                return out
        except OSError:
            return None
        return None

    def build(self, run_dir: Path) -> Path:
        """The recording of ``run_dir``, exported under the run's lock unless a fresh one appeared meanwhile."""
        key = str(run_dir.resolve())
        with self._guard:
            lock = self._locks.setdefault(key, threading.Lock())
        with lock:
            out = self.fresh(run_dir)
            if out is not None:
                return out
            with self._guard:
                self.builds += 1
            return self._export(run_dir)
