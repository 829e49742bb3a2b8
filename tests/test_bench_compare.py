"""``novaplan bench compare``: which keys are timings, the 20 % flag, the exit code, the machine warning."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from app.cli import main
from novaplan_core.bench.compare import compare, load_bench_json, timings
from novaplan_core.bench.machine import machine_record, same_machine

MACHINE = {"cpu_model": "Test CPU", "logical_cores": 2, "python": "3.11.7", "platform": "Linux-test",
           "load_average": [0.5, 0.5, 0.5], "under_load": False}


def _core(**median: float) -> dict:
    base = {"depth_calibration": 0.10, "object_flow": 1.00, "grasp_proposal": 0.50, "grounding_total": 2.00}
    return {"machine": MACHINE, "repeats": 5, "frames": 41, "median_s": {**base, **median},
            "reference": {"sklearn_ransac": 12.3}, "targets": {"grounding_total_s": 1.0},
            "targets_met": {"grounding_total_s": False}, "ratios": {"sklearn_ransac_over_ours": 123.0},
            "rollouts_8x41_640x480_s": 6.9, "viewers10_hz": 37.2, "tasks": {"a": {"wall_s_per_step": 10.0}}}


def _write(tmp_path: Path, name: str, obj: dict) -> str:
    path = tmp_path / name
    path.write_text(json.dumps(obj))
    return str(path)


def test_timing_keys_are_the_medians_and_unit_suffixed_numbers_only() -> None:
    keys = dict(timings(_core()))
    assert set(keys) == {"median_s.depth_calibration", "median_s.object_flow", "median_s.grasp_proposal",
                         "median_s.grounding_total", "rollouts_8x41_640x480_s", "tasks.a.wall_s_per_step"}
    assert keys["median_s.object_flow"] == 1.0
    # thresholds, the load average, ratios, rates, counts and unitless references are not timings
    assert not any(k.startswith(("targets", "machine", "ratios", "reference")) for k in keys)


def test_flags_exactly_the_stages_more_than_20_percent_slower() -> None:
    rows = compare(_core(), _core(object_flow=1.21, grasp_proposal=0.60, depth_calibration=0.05,
                                  grounding_total=2.60))
    by = {r.key: r for r in rows}
    assert sorted(r.key for r in rows if r.slower) == ["median_s.grounding_total", "median_s.object_flow"]
    assert by["median_s.grasp_proposal"].ratio == pytest.approx(1.2)  # exactly 20 %: not flagged
    assert not by["median_s.grasp_proposal"].slower
    assert by["median_s.depth_calibration"].ratio == pytest.approx(0.5)
    assert by["median_s.grounding_total"].ratio == pytest.approx(1.3)


def test_keys_in_one_file_only_are_skipped_and_zero_old_is_never_flagged() -> None:
    old = {"median_s": {"a": 0.0, "b": 1.0}}
    new = {"median_s": {"a": 5.0, "c": 9.0}}
    rows = compare(old, new)
    assert [(r.key, r.ratio, r.slower) for r in rows] == [("median_s.a", None, False)]


def test_cli_exit_1_names_the_slower_stages(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    old = _write(tmp_path, "old.json", _core())
    new = _write(tmp_path, "new.json", _core(object_flow=1.5, rollouts_8x41_640x480_s=1.0))
    assert main(["bench", "compare", old, new]) == 1
    out = capsys.readouterr().out
    flagged = [ln.split()[0] for ln in out.splitlines() if "SLOWER" in ln]
    assert flagged == ["median_s.object_flow"]
    assert "SLOWER by 50 %" in out
    assert "1 of 6 timings more than 20 % slower: median_s.object_flow" in out


def test_cli_exit_0_when_nothing_is_slower_and_threshold_is_an_option(tmp_path: Path) -> None:
    old = _write(tmp_path, "old.json", _core())
    faster = _write(tmp_path, "faster.json", _core(object_flow=0.4, grounding_total=1.0))
    assert main(["bench", "compare", old, faster]) == 0
    slightly = _write(tmp_path, "slightly.json", _core(object_flow=1.1))
    assert main(["bench", "compare", old, slightly]) == 0
    assert main(["bench", "compare", old, slightly, "--threshold", "0.05"]) == 1


def test_cli_prints_both_machines_and_warns_when_they_differ(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    other = {**MACHINE, "cpu_model": "Other CPU", "logical_cores": 8, "load_average": [3.0, 2.0, 1.0],
             "under_load": True}
    old = _write(tmp_path, "old.json", _core())
    new = _write(tmp_path, "new.json", {**_core(), "machine": other})
    assert main(["bench", "compare", old, new]) == 0
    cap = capsys.readouterr()
    assert "Test CPU, 2 cores" in cap.out and "Other CPU, 8 cores" in cap.out
    assert "machines differ (cpu_model, logical_cores" in cap.err
    assert "under load" in cap.err


def test_reads_a_json_runs_stdout_and_refuses_a_file_without_json(tmp_path: Path) -> None:
    log = tmp_path / "run.log"
    log.write_text("[12:00:00] progress\n" + json.dumps({"median_s": {"x": 1.0}}) + "\n")
    assert load_bench_json(log) == {"median_s": {"x": 1.0}}
    bad = _write(tmp_path, "bad.json", {})
    (tmp_path / "bad.json").write_text("not json\n")
    assert main(["bench", "compare", bad, bad]) == 2
    assert main(["bench", "compare", bad]) == 2


def test_machine_record_names_this_machine() -> None:
    m = machine_record()
    assert isinstance(m["logical_cores"], int) and m["logical_cores"] >= 1
    assert m["cpu_model"] and m["python"].count(".") == 2
    assert "numpy" in m["packages"] and m["packages"]["numpy"]
    assert same_machine(m, dict(m)) == []
    assert same_machine(m, {**m, "logical_cores": m["logical_cores"] + 1}) == ["logical_cores"]
