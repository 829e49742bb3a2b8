"""Which machine a benchmark ran on: CPU, cores, Python, platform, key package versions, load.

Every benchmark JSON carries this record under ``"machine"``, so a number is never read
without the machine it came from (``novaplan bench compare`` warns when two records differ).
"""

from __future__ import annotations

import os
import platform
import sys
from importlib import metadata

PACKAGES = ("numpy", "scipy", "mujoco", "torch")
"""Packages whose installed version the record names (``None`` when one is not installed)."""
LOADED_ABOVE = 1.5
"""1-minute load average above which a run counts as measured under load (``"under_load": true``)."""
IDENTITY_KEYS = ("cpu_model", "logical_cores", "python", "platform")
"""The fields that say two records are the same machine (load and versions may differ between runs)."""


def cpu_model() -> str:
    """The CPU's model name (from ``/proc/cpuinfo`` on Linux), else ``platform.processor()`` or "unknown"."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() in ("model name", "Hardware", "Processor") and value.strip():
                    return value.strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def load_average() -> list[float] | None:
    """The 1, 5 and 15-minute load averages, or None where the OS has none."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def machine_record() -> dict:
    """The JSON-ready record of this machine and its load now (call it when the benchmark starts).

    Returns:
        {"cpu_model", "logical_cores", "python", "platform", "packages": {name: version | None},
        "load_average": [1, 5, 15 min] | None, "under_load": bool (1-minute load > LOADED_ABOVE)}.
    """
    load = load_average()
    return {
        "cpu_model": cpu_model(),
        "logical_cores": os.cpu_count(),
        "python": platform.python_version(),
        "implementation": sys.implementation.name,
        "platform": platform.platform(),
        "packages": {name: _version(name) for name in PACKAGES},
        "load_average": load,
        "under_load": bool(load is not None and load[0] > LOADED_ABOVE),
    }


def same_machine(a: dict | None, b: dict | None) -> list[str]:
    """The identity fields on which two machine records differ (all of them when either is missing)."""
    if not a or not b:
        return list(IDENTITY_KEYS)
    return [k for k in IDENTITY_KEYS if a.get(k) != b.get(k)]
