"""The core stands without the simulator: outside sim/ and bench/ only the backend registry imports it."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

from novaplan_core.sim.tasks import TASKS, make_task
from novaplan_core.tasks import DECLARATIONS

CORE = Path(__file__).resolve().parents[1] / "novaplan_core"
ALLOWED = {"backends/registry.py"}
"""The composition root's one file in the core that picks the simulated implementations."""


def _imports_sim(path: Path) -> bool:
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("novaplan_core.sim"):
            return True
        if isinstance(node, ast.Import) and any(a.name.startswith("novaplan_core.sim") for a in node.names):
            return True
    return False


def test_only_the_backend_registry_imports_the_simulator():
    offenders = sorted(
        str(p.relative_to(CORE)) for p in CORE.rglob("*.py")
        if p.relative_to(CORE).parts[0] not in ("sim", "bench") and _imports_sim(p)
    )
    assert set(offenders) <= ALLOWED, offenders


def test_the_loop_planner_and_perception_load_no_simulator_module():
    code = ("import sys, novaplan_core.planning.loop, novaplan_core.planning.planner, novaplan_core.perception.hand_flow, "
            "novaplan_core.robot.safety, novaplan_core.tasks; "
            "print(sorted(m for m in sys.modules if m.startswith('novaplan_core.sim')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"


def test_the_simulated_tasks_read_their_goals_from_the_declarations():
    assert set(DECLARATIONS) == set(TASKS)
    for name in TASKS:
        assert make_task(name, 0).goal == DECLARATIONS[name].goal
    assert DECLARATIONS["fmb_assembly"].uses_fmb_kit and not DECLARATIONS["block_stacking"].uses_fmb_kit
