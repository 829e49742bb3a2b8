"""Atomic artifact writes, and readers that skip a torn file (a kill mid-write) and say which."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from novaplan_core.atomic import (
    TornArtifact,
    atomic_open,
    atomic_save_npz,
    atomic_write_json,
    atomic_write_png,
    is_temporary,
    load_json,
    load_npz,
    load_rgb,
    read_jsonl,
)
from novaplan_core.episode import EpisodeLog, read_events


def _truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: max(1, int(len(data) * keep))])


def test_an_atomic_write_replaces_whole_or_not_at_all(tmp_path):
    path = tmp_path / "a.json"
    atomic_write_json(path, {"v": 1})
    with pytest.raises(RuntimeError, match="killed"):
        with atomic_open(path) as fh:
            fh.write(b'{"v": 2')  # half a file ...
            raise RuntimeError("killed")  # ... and the writer dies
    assert json.loads(path.read_text()) == {"v": 1}  # the old file stands, complete
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]  # no temporary left behind
    atomic_write_json(path, {"v": 3})
    assert load_json(path) == {"v": 3}
    assert is_temporary(Path(".a.json.x1y2.tmp")) and not is_temporary(path)


def test_object_arrays_are_refused(tmp_path):
    with pytest.raises(Exception, match="dtype object"):
        atomic_save_npz(tmp_path / "x.npz", a=np.array([{"code": 1}], dtype=object))
    assert not (tmp_path / "x.npz").exists()


def test_torn_files_raise_torn_artifact_naming_the_file(tmp_path):
    npz = atomic_save_npz(tmp_path / "t.npz", q=np.arange(2000.0).reshape(-1, 7 * 4 + 12))
    assert load_npz(npz)["q"].shape == (50, 40)
    png = atomic_write_png(tmp_path / "i.png", np.full((48, 64, 3), 120, np.uint8))
    assert load_rgb(png).shape == (48, 64, 3)
    js = atomic_write_json(tmp_path / "s.json", {"success": True, "steps": [1, 2, 3]})
    for path, load in ((npz, load_npz), (png, load_rgb), (js, load_json)):
        _truncate(path)
        with pytest.raises(TornArtifact, match=path.name):
            load(path)


def test_a_torn_event_line_is_skipped_and_reported(tmp_path):
    log = EpisodeLog(tmp_path, "ep")
    log.event("episode_started", 0, seed=0)
    log.event("proposal", 1, action="stack")
    log.close()
    with open(tmp_path / "ep" / "events.jsonl", "a", encoding="utf-8") as fh:
        fh.write('{"t": 1.0, "kind": "timing", "st')  # the kill came mid-line
    read = read_events(tmp_path / "ep")
    assert [e["kind"] for e in read.records] == ["episode_started", "proposal"]
    assert read.torn_lines == (3,) and "[3]" in (read.warning(tmp_path / "ep" / "events.jsonl") or "")
    # a resumed episode appends on a fresh line: the torn one stays alone and the next event parses
    again = EpisodeLog(tmp_path, "ep", reopen=True)
    again.event("episode_resumed", 1, from_step=2)
    again.close()
    read = read_jsonl(tmp_path / "ep" / "events.jsonl")
    assert [e["kind"] for e in read.records] == ["episode_started", "proposal", "episode_resumed"]
    assert read.torn_lines == (3,)


def test_reopening_needs_an_existing_log(tmp_path):
    with pytest.raises(FileNotFoundError, match="events.jsonl"):
        EpisodeLog(tmp_path, "missing", reopen=True)
    EpisodeLog(tmp_path, "ep").close()
    with pytest.raises(FileExistsError):
        EpisodeLog(tmp_path, "ep")  # a new episode never writes into an old directory


def _torn_run(root: Path) -> Path:
    """A one-step run directory whose every artifact but the start image and the log was cut short."""
    from novaplan_core.recording_artifacts import ObservationRecord, save_observation

    log = EpisodeLog(root, "20260101_000000_block_stacking_s0_abcdef")
    log.event("episode_started", 0, episode_id=log.episode_id, task="block_stacking", goal="stack", seed=0)
    log.event("observation", 1, time_s=0.1, q=[0.0, -0.7, 0.0, -2.3, 0.0, 1.6, 0.8])
    log.event("decision_made", 1, kind_="approve_motion", action="execute", rollout_id=0, note="", data={})
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[10:20, 10:20] = (200, 30, 30)
    log.write_image(1, "start.png", rgb)
    for name in ("grid_scored.png", "flow.png", "after.png"):
        _truncate(log.write_image(1, name, rgb), 0.3)
    sd = log.step_dir(1)
    save_observation(sd, ObservationRecord(depth=np.ones((48, 64), np.float32), K=np.array(
        [[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]), width=64, height=48, T_world_cam=np.eye(4), q=np.zeros(7),
        gripper=0.04, time_s=0.1))
    _truncate(sd / "observation.npz")
    _truncate(atomic_save_npz(sd / "trajectory.npz", times=np.linspace(0, 1, 30), q=np.zeros((30, 7)),
                              gripper=np.full(30, 0.04), Ts_world_tcp=np.tile(np.eye(4), (30, 1, 1))))
    _truncate(atomic_save_npz(sd / "executed.npz", t=np.linspace(0, 1, 20), q=np.zeros((20, 7))))
    _truncate(log.write_json(log.dir / "closed_loop_summary.json", {"success": False, "steps_completed": 0}))
    log.close()
    with open(log.dir / "events.jsonl", "a", encoding="utf-8") as fh:
        fh.write('{"kind": "tim')
    return log.dir


def test_export_rrd_skips_and_reports_every_torn_artifact(tmp_path):
    pytest.importorskip("rerun")
    from app.recording import export_rrd

    run = _torn_run(tmp_path / "runs")
    summary = export_rrd(run, tmp_path / "out.rrd")
    torn = "\n".join(summary["torn"])
    for name in ("events.jsonl", "grid_scored.png", "flow.png", "after.png", "observation.npz", "trajectory.npz",
                 "executed.npz", "closed_loop_summary.json"):
        assert name in torn, (name, summary["torn"])
    assert "start.png" not in torn and summary["steps"] == 1 and (tmp_path / "out.rrd").stat().st_size > 0
    assert "world/camera/rgb" in summary["entities"]  # what was whole is still exported


def test_replay_skips_and_reports_every_torn_artifact(tmp_path):
    from app.console.replay import RunReplay

    replay = RunReplay(_torn_run(tmp_path / "runs"))
    assert replay.steps == [1]
    assert any("events.jsonl" in line for line in replay.summary_lines())
    s = replay.step(1)
    assert set(s.images) == {"start.png"}
    assert s.points is None and s.planned_tcp is None and len(s.q) == 0
    skipped = "\n".join(s.torn)
    for name in ("grid_scored.png", "flow.png", "after.png", "observation.npz", "trajectory.npz", "executed.npz"):
        assert name in skipped
    assert any(line.startswith("skipped:") for line in s.lines)
    assert any("approve_motion: execute" in line for line in s.lines)
