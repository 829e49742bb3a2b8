"""Files a reader never sees half-written, and readers that report a torn file and go on.

Every artifact of a run directory (PNG, JSON, NPZ, NPY, MP4) goes through ``atomic_write_bytes``:
the bytes go to a temporary name in the same directory, are fsynced, and the temporary file
is renamed over the target with ``os.replace`` (atomic on POSIX within one file system), then
the directory is fsynced so the rename itself survives a power cut. A ``kill -9`` at any
moment leaves either the old file, the new file, or no file, plus at worst a stale
``.<name>.<random>.tmp`` that readers ignore.

The event log (``events.jsonl``) is append-only instead: one fsynced line per event, so a
kill can tear only its last line; ``read_jsonl`` skips unparseable lines and says which.

Files written before this module existed (or by other tools) can still be torn, so the
``read_*`` helpers turn a truncated or corrupt file into ``TornArtifact`` (a ``NovaPlanError``)
naming the file, instead of ``zipfile.BadZipFile``, ``json.JSONDecodeError`` or ``None`` from
OpenCV.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from novaplan_core.errors import NovaPlanError

TMP_SUFFIX = ".tmp"
"""Suffix of in-flight temporary files (``.<name>.<random>.tmp``); listings skip them."""


class TornArtifact(NovaPlanError):
    """A run-directory file is truncated or corrupt (e.g. written in place when a process was killed)."""

    def __init__(self, path: Path, reason: str):
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"{path}: torn or corrupt file ({reason}); skipped")


def is_temporary(path: Path) -> bool:
    """True for an atomic writer's in-flight temporary file (never a finished artifact)."""
    name = Path(path).name
    return name.startswith(".") and name.endswith(TMP_SUFFIX)


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # some file systems do not open directories; the rename is still atomic
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextmanager
def atomic_open(path: Path) -> Iterator[IO[bytes]]:
    """A binary file handle whose contents appear at ``path`` only when the block ends without error."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=TMP_SUFFIX)
    try:
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def atomic_write_bytes(path: Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a fsynced temporary file and a rename; returns ``path``."""
    with atomic_open(path) as fh:
        fh.write(data)
    return Path(path)


def atomic_write_text(path: Path, text: str) -> Path:
    """``atomic_write_bytes`` of UTF-8 text."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: Path, obj: Any, *, indent: int | None = 2) -> Path:
    """``atomic_write_bytes`` of JSON (``json.dumps`` rules: NaN is written as ``NaN``)."""
    return atomic_write_text(path, json.dumps(obj, indent=indent))


def atomic_save_npz(path: Path, **arrays: Any) -> Path:
    """``np.savez`` to ``path`` atomically (no pickled objects: object arrays are refused)."""
    for name, value in arrays.items():
        if np.asarray(value).dtype.kind == "O":
            raise NovaPlanError(f"{path}: array {name!r} has dtype object; only numeric, bool and string arrays "
                                "are written")
    with atomic_open(path) as fh:
        np.savez(fh, **arrays)
    return Path(path)


def atomic_save_npy(path: Path, array: Any) -> Path:
    """``np.save`` to ``path`` atomically, without pickle."""
    buf = io.BytesIO()
    np.save(buf, np.asarray(array), allow_pickle=False)
    return atomic_write_bytes(path, buf.getvalue())


def atomic_write_png(path: Path, rgb: np.ndarray) -> Path:
    """Encode an (H, W, 3) uint8 RGB image as PNG and write it atomically."""
    import cv2

    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise NovaPlanError(f"{path}: expected an (H, W, 3) uint8 RGB image, got {a.shape} {a.dtype}")
    ok, buf = cv2.imencode(Path(path).suffix or ".png", cv2.cvtColor(a, cv2.COLOR_RGB2BGR))
    if not ok:
        raise NovaPlanError(f"{path}: OpenCV could not encode the image ({a.shape})")
    return atomic_write_bytes(path, buf.tobytes())


# -- readers ----------------------------------------------------------------------------------------


def load_npz(path: Path) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` file, loaded eagerly (no pickle).

    Raises:
        FileNotFoundError: there is no such file.
        TornArtifact: the file is truncated or corrupt.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise
    except (zipfile.BadZipFile, EOFError, ValueError, OSError, KeyError) as exc:
        raise TornArtifact(path, f"{type(exc).__name__}: {exc}") from exc


def load_npy(path: Path) -> np.ndarray:
    """An ``.npy`` array (no pickle); ``TornArtifact`` when truncated or corrupt."""
    path = Path(path)
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise
    except (EOFError, ValueError, OSError) as exc:
        raise TornArtifact(path, f"{type(exc).__name__}: {exc}") from exc


def load_json(path: Path) -> Any:
    """Parsed JSON of a file; ``TornArtifact`` when it is truncated or not JSON."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise
    except (ValueError, UnicodeDecodeError) as exc:
        raise TornArtifact(path, f"{type(exc).__name__}: {exc}") from exc


def load_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file; ``TornArtifact`` when OpenCV cannot decode all of it.

    A PNG truncated after its header decodes in OpenCV to a partly grey image with a warning, so
    the PNG's IEND chunk is checked first.
    """
    import cv2

    path = Path(path)
    data = path.read_bytes()
    if path.suffix.lower() == ".png" and not data.endswith(b"IEND\xaeB`\x82"):
        raise TornArtifact(path, f"PNG without its IEND chunk ({len(data)} bytes)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise TornArtifact(path, f"not a decodable image ({len(data)} bytes)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


@dataclass(frozen=True)
class JsonlRead:
    """The records of a JSON-lines file and the lines that were not JSON objects."""

    records: list[dict]
    torn_lines: tuple[int, ...]
    """1-based numbers of the skipped lines (a kill tears at most the last one)."""

    def warning(self, path: Path) -> str | None:
        """One line naming the skipped lines, or None when every line parsed."""
        if not self.torn_lines:
            return None
        return f"{path}: skipped {len(self.torn_lines)} torn or corrupt line(s): {list(self.torn_lines)}"


def read_jsonl(path: Path) -> JsonlRead:
    """Every JSON object line of ``path``; torn or corrupt lines are skipped and listed, never raised."""
    records: list[dict] = []
    torn: list[int] = []
    with open(path, "rb") as fh:
        for n, raw in enumerate(fh, start=1):
            if not raw.strip():
                continue
            try:
                rec = json.loads(raw.decode("utf-8"))
            except (ValueError, UnicodeDecodeError):
                torn.append(n)
                continue
            if isinstance(rec, dict):
                records.append(rec)
            else:
                torn.append(n)
    return JsonlRead(records, tuple(torn))


def skip_torn(load: Callable[[Path], Any], path: Path, warn: Callable[[str], None]) -> Any | None:
    """``load(path)``, or None after ``warn`` names the file when it is missing or torn."""
    try:
        return load(path)
    except FileNotFoundError:
        return None
    except TornArtifact as exc:
        warn(str(exc))
        return None
