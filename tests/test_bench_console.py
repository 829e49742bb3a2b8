"""``novaplan bench console`` in its quick mode: the JSON holds the four measurements and what was measured.

No timing thresholds: speed is the benchmark's output, not a test condition.
"""

from __future__ import annotations

import json
import math

import pytest

from app.bench_console import CONSOLE_REDRAW_HZ, TARGETS
from tests.helpers import CHROMIUM

pytestmark = [pytest.mark.browser, pytest.mark.slow]

KEYS = ("update_ms", "execution_hz", "click_ack_ms", "visible_ack_ms", "viewers10_hz")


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

    details = result["details"]
    # Each headline number is the detail it summarises, and each verdict is that number against its target.
    assert result["update_ms"] == details["update"]["update_ms"]
    assert result["execution_hz"] == details["execution"]["execution"]["hz"]
    assert result["click_ack_ms"] == details["click"]["click_ack_ms"]
    assert result["visible_ack_ms"] == details["click"]["visible_ack_ms"]
    assert len(details["click"]["visible_ack_all_ms"]) == cfg.clicks  # one page-side stamp pair per timed click
    assert result["viewers10_hz"] == details["viewers"]["viewers"]["hz"]
    for key in KEYS:
        value = result[key]
        assert isinstance(value, float | int) and math.isfinite(value) and value > 0, (key, value)
        at_most = key.endswith("_ms")
        assert result["targets_met"][key] is (value <= TARGETS[key] if at_most else value >= TARGETS[key]), key
    ref = result["reference"]
    for key, value in ref.items():
        assert math.isfinite(value) and value > 0, (key, value)
    assert result["ratios"]["execution_over_unthrottled"] == round(result["execution_hz"] / ref["execution_unthrottled_hz"], 3)
    assert result["ratios"]["viewers_over_one_viewer"] == round(result["viewers10_hz"] / ref["one_viewer_hz"], 3)
    # A median sits at or below its 90th percentile, and the update's parts are each at most their whole.
    update = details["update"]
    assert update["update_p90_ms"] >= update["update_ms"]
    assert max(update["update_parts_ms"].values()) <= update["update_p90_ms"]

    # The update carried the scene: 20k cloud points, 500 grasp meshes, a hand mesh and the robot.
    assert details["scene"]["cloud_points"] == 20_000
    assert details["scene"]["grasps"] == 500
    assert details["scene"]["hand_vertices"] > 0 and details["scene"]["robot_mesh_groups"] > 0
    assert set(details["update"]["update_parts_ms"]) == {"robot", "cloud", "grasps", "hand"}
    assert details["update"]["updates"] == cfg.updates
    # A real trajectory ran to completion while the pump redrew the robot.
    execution = details["execution"]["execution"]
    assert execution["completed"] and execution["redraws"] >= 2 and execution["sim_s"] > 0
    # The pump redraws only when a tick marked the scene dirty, and never faster than its cap allows.
    for run in (execution, details["execution"]["execution_fast_tick"]):
        assert run["redraws"] <= run["ticks"] + 1
        assert run["redraws"] <= math.ceil(run["wall_s"] * CONSOLE_REDRAW_HZ) + 2
    # Paced execution never runs ahead of wall-clock time (the pacer starts at the first tick, 1/60 s in).
    assert execution["wall_s"] >= execution["sim_s"] - 0.1
    assert details["execution"]["execution_unthrottled"]["completed"]
    # Every click was acknowledged and timed; every viewer received pushed updates.
    assert details["click"]["clicks"] == cfg.clicks
    assert details["viewers"]["viewers"]["viewers"] == cfg.viewers
    assert len(details["viewers"]["viewers"]["received_updates"]) == cfg.viewers
    assert min(details["viewers"]["viewers"]["received_updates"]) >= 2
    # No viewer can receive more distinct updates than the pump pushed while it recorded.
    pushed = details["viewers"]["viewers"]["pushed_hz"] * (cfg.viewer_seconds + 1.0)
    assert max(details["viewers"]["viewers"]["received_updates"]) <= pushed + 2
