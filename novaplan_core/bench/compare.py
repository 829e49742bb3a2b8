"""``novaplan bench compare OLD.json NEW.json``: every timing both runs measured, and which got slower.

Which numbers are timings (seconds or milliseconds, lower is better), over the JSON's nested dicts:

- a number whose key ends in ``_s`` or ``_ms`` (``rollouts_8x41_640x480_s``, ``render_floor_s``,
  ``update_ms``) or holds ``_s_per_`` / ``_ms_per_`` (``wall_s_per_step``), or
- any number inside a dict whose key ends in ``_s`` or ``_ms`` or is ``median`` or ``stages``
  (``median_s.object_flow``, ``median_s.total``, ``segment_per_frame_s.batch_1``).

Never timings: booleans, lists, and everything under ``machine`` (the load average), ``targets``,
``target`` and ``config`` (thresholds and settings, not measurements), and rates (keys ending in
``_hz``, higher is better). Same-run references without a unit in their key (``bench core``'s
``reference.sklearn_ransac``) are not compared: they measure the machine, not the code. A key is its dotted path
(``median_s.grounding_total``); only paths present in both files are compared. A timing is flagged
when ``new / old > 1 + threshold`` (default 20 %); a zero old value is never flagged (no ratio).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from novaplan_core.bench.machine import IDENTITY_KEYS, same_machine
from novaplan_core.errors import ConfigError

SLOWER_THRESHOLD = 0.2
"""A timing more than this fraction slower than the old run's is flagged (0.2: 20 %)."""
TIMING_SUFFIXES = ("_s", "_ms")
"""Key endings that mark a number (or a dict of numbers) as a time."""
TIMING_INFIXES = ("_s_per_", "_ms_per_")
"""Key parts that mark a number as a time per something (``wall_s_per_step``)."""
TIMING_DICTS = ("median", "stages")
"""Dict keys whose numbers are all times, whatever their own keys."""
NOT_TIMINGS = ("machine", "targets", "target", "config")
"""Subtrees that hold no measured time."""


@dataclass(frozen=True)
class TimingRow:
    """One timing both runs measured."""

    key: str
    """Dotted path in the JSON, e.g. ``median_s.object_flow``."""
    old: float
    new: float
    ratio: float | None
    """new / old; None when old is 0."""
    slower: bool
    """ratio > 1 + threshold."""


def _is_timing_key(key: str) -> bool:
    return key.endswith(TIMING_SUFFIXES) or any(part in key for part in TIMING_INFIXES)


def timings(obj: object, prefix: str = "", inside: bool = False) -> Iterator[tuple[str, float]]:
    """(dotted key, value) of every timing in a benchmark JSON object, by the rules of the module docstring."""
    if not isinstance(obj, dict):
        return
    for key, value in obj.items():
        key = str(key)
        path = f"{prefix}.{key}" if prefix else key
        if key in NOT_TIMINGS:
            continue
        if isinstance(value, dict):
            yield from timings(value, path, inside or _is_timing_key(key) or key in TIMING_DICTS)
        elif isinstance(value, int | float) and not isinstance(value, bool) and not key.endswith("_hz"):
            if inside or _is_timing_key(key):
                yield path, float(value)


def compare(old: dict, new: dict, threshold: float = SLOWER_THRESHOLD) -> list[TimingRow]:
    """Every timing present in both, in the old file's order, with its ratio and whether it is flagged."""
    if threshold < 0:
        raise ConfigError(f"threshold={threshold!r} must be >= 0 (0.2 flags timings more than 20 % slower)")
    after = dict(timings(new))
    rows = []
    for key, a in timings(old):
        if key not in after:
            continue
        b = after[key]
        ratio = b / a if a > 0 else None
        rows.append(TimingRow(key, a, b, ratio, ratio is not None and ratio > 1.0 + threshold))
    return rows


def load_bench_json(path: Path) -> dict:
    """A benchmark JSON file: the object itself, or the last line of a ``--json`` run's stdout."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read benchmark JSON {str(path)!r}: {exc}") from exc
    for candidate in (text, *reversed([ln for ln in text.splitlines() if ln.strip()])):
        try:
            obj = json.loads(candidate)
        except ValueError:
            continue
        if isinstance(obj, dict):
            return obj
    raise ConfigError(f"{str(path)!r} holds no JSON object (a benchmark's --json output or a docs/bench/*.json file)")


def describe_machine(record: dict | None) -> str:
    """One line naming a machine record (or saying there is none)."""
    if not record:
        return "no machine record"
    load = record.get("load_average")
    note = f", load {load[0]:.2f}" if load else ""
    loaded = " (under load)" if record.get("under_load") else ""
    return f"{record.get('cpu_model')}, {record.get('logical_cores')} cores, Python {record.get('python')}{note}{loaded}"


def report(old: dict, new: dict, threshold: float = SLOWER_THRESHOLD, names: tuple[str, str] = ("old", "new"),
           ) -> tuple[list[str], list[str], list[TimingRow]]:
    """(stdout lines, warnings, flagged rows) of a comparison."""
    rows = compare(old, new, threshold)
    lines = [f"{names[0]}: {describe_machine(old.get('machine'))}", f"{names[1]}: {describe_machine(new.get('machine'))}"]
    warnings = []
    differ = same_machine(old.get("machine"), new.get("machine"))
    if differ:
        warnings.append(f"the runs' machines differ ({', '.join(differ)}; compared: {', '.join(IDENTITY_KEYS)}): "
                        "absolute times do not compare across machines")
    for name, rec in zip(names, (old.get("machine"), new.get("machine")), strict=True):
        if rec and rec.get("under_load"):
            warnings.append(f"{name} was measured under load (1-minute load average {rec['load_average'][0]})")
    if not rows:
        warnings.append("no timing is present in both files")
    width = max([len(r.key) for r in rows] + [6])
    lines.append(f"{'timing':<{width}}  {'old':>10}  {'new':>10}  {'new/old':>7}")
    for r in rows:
        ratio = f"{r.ratio:7.2f}" if r.ratio is not None else "    n/a"
        flag = f"  SLOWER by {100 * (r.ratio - 1):.0f} %" if r.slower and r.ratio is not None else ""
        lines.append(f"{r.key:<{width}}  {r.old:10.4g}  {r.new:10.4g}  {ratio}{flag}")
    flagged = [r for r in rows if r.slower]
    lines.append(f"{len(flagged)} of {len(rows)} timings more than {100 * threshold:.0f} % slower"
                 + (": " + ", ".join(r.key for r in flagged) if flagged else ""))
    return lines, warnings, flagged


__all__ = ["SLOWER_THRESHOLD", "TimingRow", "compare", "describe_machine", "load_bench_json", "report", "timings"]
