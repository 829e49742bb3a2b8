"""Shared pytest setup: offscreen GL and the offline FR3 model, before anything imports mujoco."""

import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
_shared = Path(__file__).resolve().parents[1].parent / "shared" / "menagerie"
if "MENAGERIE_ROOT" not in os.environ and (_shared / "franka_fr3").is_dir():
    os.environ["MENAGERIE_ROOT"] = str(_shared)
