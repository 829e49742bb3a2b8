"""``novaplan bench console`` in its quick mode: the JSON holds the four measurements and what was measured.

No timing thresholds: speed is the benchmark's output, not a test condition.
"""

from __future__ import annotations

import json
import math

import pytest

from tests.helpers import CHROMIUM

pytestmark = [pytest.mark.browser, pytest.mark.slow]

KEYS = ("update_ms", "execution_hz", "click_ack_ms", "viewers10_hz")


def test_cli_registers_the_console_suite() -> None:
    from app.cli import build_parser

    args = build_parser().parse_args(["bench", "console", "--json"])
    assert args.suite == "console" and args.json


def test_quick_console_benchmark_reports_the_four_numbers() -> None:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing")
    from app.bench_console import ConsoleBenchConfig, run_console_benchmark

    cfg = ConsoleBenchConfig.quick()
    result = json.loads(json.dumps(run_console_benchmark(cfg)))  # what --json prints must round-trip

    for key in KEYS:
        value = result[key]
        assert isinstance(value, float | int) and math.isfinite(value) and value > 0, (key, value)
        assert result["targets_met"][key] in (True, False)
    for key, value in result["reference"].items():
        assert math.isfinite(value) and value > 0, (key, value)

    details = result["details"]
    # The update carried the scene: 20k cloud points, 500 grasp meshes, a hand mesh and the robot.
    assert details["scene"]["cloud_points"] == 20_000
    assert details["scene"]["grasps"] == 500
    assert details["scene"]["hand_vertices"] > 0 and details["scene"]["robot_mesh_groups"] > 0
    assert set(details["update"]["update_parts_ms"]) == {"robot", "cloud", "grasps", "hand"}
    assert details["update"]["updates"] == cfg.updates
    # A real trajectory ran to completion while the pump redrew the robot.
    execution = details["execution"]["execution"]
    assert execution["completed"] and execution["redraws"] >= 2 and execution["sim_s"] > 0
    # Every click was acknowledged and timed; every viewer received pushed updates.
    assert details["click"]["clicks"] == cfg.clicks
    assert details["viewers"]["viewers"]["viewers"] == cfg.viewers
    assert len(details["viewers"]["viewers"]["received_updates"]) == cfg.viewers
    assert min(details["viewers"]["viewers"]["received_updates"]) >= 2
