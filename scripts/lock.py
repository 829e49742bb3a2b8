"""The dependency lock: which lock files exist, and whether they are current against pyproject.toml.

The locks are pip-tools' compiled requirement files (``requirements/<set>.txt``: every
package, direct and transitive, at one exact version with its hashes). Each lock set
is one combination of the package's extras. ``requirements/pyproject.sha256`` holds a
digest of the parts of ``pyproject.toml`` the locks were compiled from (dependencies,
extras, build requirements, Python range), so a stale lock is caught before anything
installs.

    python scripts/lock.py check          exit 1 with the command to run when stale
    python scripts/lock.py stamp          write the digest (scripts/lock.sh does this)
    python scripts/lock.py sets           print "name extras" per lock set
    python scripts/lock.py file EXTRAS    print the lock file for an extras list ("dev")
"""

from __future__ import annotations

import hashlib
import json
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PYPROJECT = ROOT / "pyproject.toml"
LOCK_DIR = ROOT / "requirements"
STAMP = LOCK_DIR / "pyproject.sha256"
REGENERATE = "bash scripts/lock.sh"

LOCK_SETS: dict[str, tuple[str, ...]] = {
    "base": (),
    "dev": ("dev",),
    "rerun": ("rerun",),
    "models": ("models",),
    "dev-models": ("dev", "models"),
    "ray": ("ray",),
}
"""Lock set name -> the extras it installs. One file each under requirements/."""


def digest() -> str:
    """SHA-256 of what the locks depend on in pyproject.toml, and of the lock sets themselves."""
    data = tomllib.loads(PYPROJECT.read_text())
    project = data.get("project", {})
    relevant = {
        "requires-python": project.get("requires-python"),
        "dependencies": project.get("dependencies", []),
        "optional-dependencies": project.get("optional-dependencies", {}),
        "build-system": data.get("build-system", {}).get("requires", []),
        "lock-sets": LOCK_SETS,
    }
    return hashlib.sha256(json.dumps(relevant, sort_keys=True).encode()).hexdigest()


def lock_file(extras: str) -> Path:
    """The lock file that installs exactly ``extras`` (comma-separated, order free)."""
    wanted = tuple(sorted(e.strip() for e in extras.split(",") if e.strip()))
    for name, ex in LOCK_SETS.items():
        if tuple(sorted(ex)) == wanted:
            return LOCK_DIR / f"{name}.txt"
    choices = ", ".join(f"{','.join(ex) or '(none)'}" for ex in LOCK_SETS.values())
    raise SystemExit(f"no lock set installs the extras {extras!r}; locked sets: {choices} "
                     f"(add one to LOCK_SETS in scripts/lock.py, then run {REGENERATE})")


def check() -> int:
    """0 when every lock file exists and matches pyproject.toml, else 1 with what to run."""
    missing = [name for name in LOCK_SETS if not (LOCK_DIR / f"{name}.txt").is_file()]
    if missing:
        print(f"[lock] missing lock files: {', '.join(missing)}; regenerate with: {REGENERATE}", file=sys.stderr)
        return 1
    recorded = STAMP.read_text().strip() if STAMP.is_file() else "(none)"
    if recorded != digest():
        print("[lock] requirements/*.txt are stale against pyproject.toml (dependencies, extras or build "
              f"requirements changed since they were compiled); regenerate with: {REGENERATE}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__, file=sys.stderr)
        return 2
    cmd = argv[0]
    if cmd == "check":
        return check()
    if cmd == "stamp":
        tmp = STAMP.with_suffix(".tmp")
        tmp.write_text(digest() + "\n")
        tmp.replace(STAMP)
        return 0
    if cmd == "sets":
        for name, ex in LOCK_SETS.items():
            print(name, ",".join(ex))
        return 0
    if cmd == "file" and len(argv) == 2:
        print(lock_file(argv[1]))
        return 0
    print(f"unknown command {' '.join(argv)!r}; choices: check, stamp, sets, file EXTRAS", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
