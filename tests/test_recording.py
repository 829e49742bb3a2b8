"""The rerun recording of a real two-step episode, read back from the .rrd and checked against the run directory.

One block-stacking episode (seed 0, two rollouts per proposal, two steps) runs with
the per-step recording artifacts written by a listener (the call the loop makes),
the live streamer writing to a file, and then ``export_rrd``. The checks read the
recordings back with ``rerun.chunk.RrdReader`` and compare them with the numbers
the run directory holds, and the robot poses with MuJoCo's own forward kinematics.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import mujoco
import numpy as np
import pyarrow as pa
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rerun.chunk import RrdReader
from scipy.spatial.transform import Rotation

from app.cli import main as cli_main
from app.recording import (
    LiveRerunStreamer,
    RecordingError,
    event_text,
    export_rrd,
    pose_columns,
    quat_wxyz_to_xyzw,
)
from novaplan_core.config import NovaPlanConfig
from novaplan_core.planning.loop import EpisodeEvent, EpisodeRunner
from novaplan_core.recording_artifacts import (
    calibrated_hand_mesh,
    read_grounding,
    read_observation,
    save_grounding,
    write_grounding,
    write_observation,
)
from novaplan_core.sim.tasks import make_task
from novaplan_core.sim.world import SimWorld
from novaplan_core.supervisor import AutoSupervisor

STEPS = 2
EXPECTED = (
    "world", "world/camera", "world/camera/rgb", "world/camera/depth", "world/camera/tracks", "world/points",
    "world/tracks", "world/robot/fr3_link0/mesh", "world/robot/fr3_link4", "world/robot/gripper/mesh",
    "world/robot/finger_left_body", "world/robot/tcp", "world/ee_path", "world/ee_path/waypoints",
    "world/ee_path/executed", "world/grasps/candidates", "world/grasps/candidates/approach",
    "world/grasps/chosen", "world/grasps/chosen/gripper", "images/grid", "images/flow", "images/after",
    "decisions", "events", "episode",
)


# -- reading an .rrd back -------------------------------------------------------------------------------


def read_rrd(path: Path) -> dict[str, list[pa.RecordBatch]]:
    """Entity path (no leading slash) -> its chunks as Arrow record batches."""
    out: dict[str, list[pa.RecordBatch]] = defaultdict(list)
    for chunk in RrdReader(path).stream():
        out[chunk.entity_path.lstrip("/")].append(chunk.to_record_batch())
    return out


def rows(rrd: dict, entity: str, component: str) -> Iterator[tuple[dict, object]]:
    """(indexes, value) per row of one component; sim_time in seconds, static rows have no indexes."""
    for rb in rrd.get(entity, []):
        if component not in rb.schema.names:
            continue
        idx = {}
        for name in ("step", "frame"):
            if name in rb.schema.names:
                idx[name] = rb.column(name).to_pylist()
        if "sim_time" in rb.schema.names:
            idx["sim_time"] = [ns * 1e-9 for ns in rb.column("sim_time").cast(pa.int64()).to_pylist()]
        for i, value in enumerate(rb.column(component).to_pylist()):
            if value is not None:
                yield {k: v[i] for k, v in idx.items()}, value


def at_step(rrd: dict, entity: str, component: str, step: int) -> list:
    return [v for i, v in rows(rrd, entity, component) if i.get("step") == step]


def step_values(rrd: dict) -> set[int]:
    return {s for batches in rrd.values() for rb in batches if "step" in rb.schema.names
            for s in rb.column("step").to_pylist()}


# -- the episode ----------------------------------------------------------------------------------------


def artifact_writer(runner: EpisodeRunner):
    """What ``planning.loop`` calls at the observation and grounding stages, as a listener."""
    def on_event(ev: EpisodeEvent) -> None:
        if ev.kind == "observation":
            write_observation(runner.log.step_dir(ev.step), ev.data["obs"])
        elif ev.kind == "grounded":
            write_grounding(runner.log.step_dir(ev.step), ev.data["analysis"], ev.data["grasp_choice"],
                            ev.data.get("hand_flow"), ev.data.get("hand_track"))
    return on_event


@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    root = tmp_path_factory.mktemp("recording")
    cfg = NovaPlanConfig()
    cfg = dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner, rollouts_per_proposal=2))
    world = SimWorld(0)
    runner = EpisodeRunner(world, make_task("block_stacking", 0), AutoSupervisor(), cfg, runs_root=root / "runs",
                           seed=0)
    live = LiveRerunStreamer(path=root / "live.rrd", world=world, run_dir=runner.log.dir)
    runner.listeners[:0] = [artifact_writer(runner), live]
    res = runner.run(max_steps=STEPS)
    live.close()
    assert res.error is None and res.executed_steps == STEPS, res
    run = runner.log.dir
    summary = export_rrd(run, root / "episode.rrd")
    events = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]
    return SimpleNamespace(root=root, run=run, world=world, summary=summary, events=events,
                           rrd=read_rrd(root / "episode.rrd"), live=read_rrd(root / "live.rrd"))


# -- tests ----------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_export_has_the_entities_and_one_step_per_episode_step(episode):
    s = episode.summary
    assert s["steps"] == STEPS and s["step_ids"] == [1, 2] and s["missing"] == []
    assert s["episode_id"] == episode.run.name and s["bytes"] == (episode.root / "episode.rrd").stat().st_size
    missing = [e for e in EXPECTED if e not in episode.rrd]
    assert not missing, f"not in the .rrd: {missing}; has {sorted(episode.rrd)}"
    assert set(s["entities"]) <= set(episode.rrd)
    assert step_values(episode.rrd) == {1, 2}


@pytest.mark.slow
def test_ee_path_and_waypoints_equal_the_planned_trajectory(episode):
    for step in (1, 2):
        traj = np.load(episode.run / f"step_{step:03d}" / "trajectory.npz")
        (strips,) = at_step(episode.rrd, "world/ee_path", "LineStrips3D:strips", step)
        np.testing.assert_allclose(np.array(strips[0]), traj["Ts_world_tcp"][:, :3, 3], atol=1e-6)
        (way,) = at_step(episode.rrd, "world/ee_path/waypoints", "Points3D:positions", step)
        np.testing.assert_allclose(np.array(way), traj["waypoints_world_tcp"][:, :3, 3], atol=1e-6)
        (live,) = at_step(episode.live, "world/ee_path", "LineStrips3D:strips", step)
        np.testing.assert_allclose(np.array(live[0]), traj["Ts_world_tcp"][:, :3, 3], atol=1e-6)


@pytest.mark.slow
def test_robot_poses_match_mujoco_and_the_executed_log(episode):
    model = episode.world.model
    scene = episode.world.scene
    data = mujoco.MjData(model)
    for step in (1, 2):
        sd = episode.run / f"step_{step:03d}"
        obs = read_observation(sd)
        assert obs is not None
        data.qpos[scene.arm_qpos_adr] = obs.q
        data.qpos[scene.finger_qpos_adr] = obs.gripper
        mujoco.mj_kinematics(model, data)
        for body, tol in (("fr3_link2", 1e-5), ("fr3_link7", 1e-5), ("gripper", 1e-5), ("finger_right_body", 1e-3)):
            entity = f"world/robot/{body}"
            trans = [v for i, v in rows(episode.rrd, entity, "Transform3D:translation")
                     if i["step"] == step and abs(i["sim_time"] - obs.time_s) < 1e-9]
            quats = [v for i, v in rows(episode.rrd, entity, "Transform3D:quaternion")
                     if i["step"] == step and abs(i["sim_time"] - obs.time_s) < 1e-9]
            assert len(trans) == 2 == len(quats)  # the observation and the first executed sample
            b = model.body(body).id
            for t, q in zip(trans, quats):
                np.testing.assert_allclose(t[0], data.xpos[b], atol=tol)
                np.testing.assert_allclose(Rotation.from_quat(q[0]).as_matrix(), data.xmat[b].reshape(3, 3),
                                           atol=max(tol, 1e-5))
        executed = np.load(sd / "executed.npz")
        tcp = [(i["sim_time"], v[0]) for i, v in rows(episode.rrd, "world/robot/tcp", "Transform3D:translation")
               if i["step"] == step]
        assert len(tcp) == len(executed["t"]) + 1
        np.testing.assert_allclose(sorted(t for t, _ in tcp)[1:], obs.time_s + executed["t"], atol=1e-9)
        # the arm ends where the plan ends (the controller reports its final TCP error)
        final_err = next(e["final_tcp_error_m"] for e in episode.events if e["kind"] == "executed" and e["step"] == step)
        traj = np.load(sd / "trajectory.npz")
        last = max(tcp, key=lambda p: p[0])[1]
        assert abs(np.linalg.norm(np.array(last) - traj["Ts_world_tcp"][-1, :3, 3]) - final_err) < 3e-3


def test_quaternion_order_is_converted_once():
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)  # 90 degrees about +z
    np.testing.assert_allclose(quat_wxyz_to_xyzw(np.array([c, 0.0, 0.0, s])), [0.0, 0.0, s, c])
    T = np.eye(4)
    T[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [0.1, -0.2, 0.3]
    t, q = pose_columns(T)
    np.testing.assert_allclose(t[0], [0.1, -0.2, 0.3])
    np.testing.assert_allclose(np.abs(q[0]), [0.0, 0.0, s, c], atol=1e-12)
    with pytest.raises(RecordingError, match=r"shape \(3,\); expected \(\.\.\., 4\)"):
        quat_wxyz_to_xyzw(np.zeros(3))


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 0.1))
def test_pose_columns_round_trip_through_scipy(v):
    R = Rotation.from_quat(np.array(v) / np.linalg.norm(v)).as_matrix()  # scipy is scalar-last (xyzw)
    T = np.eye(4)
    T[:3, :3] = R
    _, q = pose_columns(T)
    np.testing.assert_allclose(Rotation.from_quat(q[0]).as_matrix(), R, atol=1e-9)


@pytest.mark.slow
def test_grasp_and_camera_rotations_read_back(episode):
    for step in (1, 2):
        grasp = [e for e in episode.events if e["kind"] == "grasp" and e["step"] == step][-1]
        T = np.array(grasp["T_world_tcp"])
        (q,) = at_step(episode.rrd, "world/grasps/chosen", "Transform3D:quaternion", step)
        (t,) = at_step(episode.rrd, "world/grasps/chosen", "Transform3D:translation", step)
        np.testing.assert_allclose(Rotation.from_quat(q[0]).as_matrix(), T[:3, :3], atol=1e-6)
        np.testing.assert_allclose(t[0], T[:3, 3], atol=1e-6)
        obs = read_observation(episode.run / f"step_{step:03d}")
        (qc,) = at_step(episode.rrd, "world/camera", "Transform3D:quaternion", step)
        np.testing.assert_allclose(Rotation.from_quat(qc[0]).as_matrix(), obs.T_world_cam[:3, :3], atol=1e-6)
        (K,) = at_step(episode.rrd, "world/camera", "Pinhole:image_from_camera", step)
        np.testing.assert_allclose(np.array(K).reshape(3, 3).T, obs.K, atol=1e-4)  # rerun stores column-major


@pytest.mark.slow
def test_depth_cloud_tracks_and_candidates_equal_the_artifacts(episode):
    for step in (1, 2):
        sd = episode.run / f"step_{step:03d}"
        obs, g = read_observation(sd), read_grounding(sd)
        assert obs is not None and g is not None
        (buf,) = at_step(episode.rrd, "world/camera/depth", "DepthImage:buffer", step)
        depth = np.frombuffer(bytes(buf[0]), np.float32).reshape(obs.height, obs.width)
        np.testing.assert_array_equal(depth, obs.depth)
        (pts,) = at_step(episode.rrd, "world/points", "Points3D:positions", step)
        assert len(pts) == np.count_nonzero(obs.depth[::3, ::3] > 0)
        (cands,) = at_step(episode.rrd, "world/grasps/candidates", "Points3D:positions", step)
        assert len(g.grasp_Ts_world_tcp) > 0
        np.testing.assert_allclose(np.array(cands), g.grasp_Ts_world_tcp[:, :3, 3], atol=1e-6)
        (strips,) = at_step(episode.rrd, "world/camera/tracks", "LineStrips2D:strips", step)
        assert len(strips) == int(np.sum(g.tracks_visible.sum(axis=0) > 1)) > 0


@pytest.mark.slow
def test_decisions_are_logged_as_text_live_and_exported(episode):
    expected = {event_text(e)[2] for e in episode.events if e["kind"] in ("decision_pending", "decision_made")}
    assert len(expected) >= 4 * STEPS  # choose_rollout and approve_motion, asked and answered, per step
    exported = {v[0] for _, v in rows(episode.rrd, "decisions", "TextLog:text")}
    live = {v[0] for _, v in rows(episode.live, "decisions", "TextLog:text")}
    assert exported == expected == live
    assert "step 1 approve_motion: execute (auto: safety check passed)" in exported
    verdicts = [v[0] for _, v in rows(episode.rrd, "events", "TextLog:text") if "verified" in v[0]]
    assert len(verdicts) == STEPS and all("success" in v for v in verdicts)


@pytest.mark.slow
def test_live_stream_logs_the_same_scene(episode):
    for entity in ("world/camera/depth", "world/points", "world/grasps/candidates", "world/grasps/chosen",
                   "world/ee_path/executed", "world/robot/fr3_link4/mesh", "decisions", "episode"):
        assert entity in episode.live, entity
    ticks = [i for i, _ in rows(episode.live, "world/robot/tcp", "Transform3D:translation") if i["step"] == 1]
    assert len(ticks) > 20  # moved on every tick, not only at the observation


@pytest.mark.slow
def test_hand_mesh_is_exported_in_the_world_frame(episode, tmp_path):
    from novaplan_core.perception.hand_flow import calibrate_hand_flow, scaled_vertices
    from tests.test_hand_flow import CFG, K, estimate, grasp_base, track_of

    base = grasp_base()
    est, _ = estimate(base["true"], 1.3, 0.15, seed=2)
    track = track_of(est)
    hand = calibrate_hand_flow(track, base["masks"], base["depth"], K, CFG)
    assert hand.valid
    run = tmp_path / episode.run.name
    shutil.copytree(episode.run, run)
    sd = run / "step_001"
    frames, verts, faces, Ts = calibrated_hand_mesh(hand, track)
    save_grounding(sd, dataclasses.replace(read_grounding(sd), hand_frames=frames, hand_vertices_cam=verts,
                                           hand_faces=faces, Ts_cam_hand=Ts))
    export_rrd(run, tmp_path / "hand.rrd")
    rrd = read_rrd(tmp_path / "hand.rrd")
    T_world_cam = read_observation(sd).T_world_cam
    meshes = {i["frame"]: v for i, v in rows(rrd, "world/hand/mesh", "Mesh3D:vertex_positions") if i["step"] == 1}
    assert sorted(meshes) == frames.tolist() and len(frames) == len(track)
    for t in (frames[0], frames[len(frames) // 2], frames[-1]):
        V = scaled_vertices(hand, track, int(t), "calibrated")
        np.testing.assert_allclose(np.array(meshes[t]), V @ T_world_cam[:3, :3].T + T_world_cam[:3, 3], atol=1e-5)
    palm = {i["frame"]: v[0] for i, v in rows(rrd, "world/hand/palm", "Transform3D:translation")}
    np.testing.assert_allclose(palm[frames[-1]], (T_world_cam @ Ts[-1])[:3, 3], atol=1e-6)


@pytest.mark.slow
def test_run_without_recording_artifacts_exports_what_it_has(episode, tmp_path):
    run = tmp_path / episode.run.name
    shutil.copytree(episode.run, run)
    for name in ("observation.npz", "grounding.npz"):
        for f in run.glob(f"step_*/{name}"):
            f.unlink()
    s = export_rrd(run, tmp_path / "old.rrd")
    assert s["missing"] == ["step_001/observation.npz", "step_001/grounding.npz",
                            "step_002/observation.npz", "step_002/grounding.npz"]
    rrd = read_rrd(tmp_path / "old.rrd")
    assert "world/camera/depth" not in rrd and "world/grasps/candidates" not in rrd
    assert {"world/camera/rgb", "world/ee_path", "world/grasps/chosen", "decisions"} <= set(rrd)


@pytest.mark.slow
def test_a_trajectory_the_loop_did_not_write_is_skipped_by_name(episode, tmp_path):
    run = tmp_path / episode.run.name
    shutil.copytree(episode.run, run)
    np.savez(run / "step_001" / "trajectory.npz", times=np.zeros(3))
    summary = export_rrd(run, tmp_path / "bad.rrd")  # the rest of the run is still exported
    assert any("trajectory.npz" in t and "no Ts_world_tcp" in t for t in summary["torn"]), summary["torn"]
    assert summary["steps"] == STEPS and (tmp_path / "bad.rrd").stat().st_size == summary["bytes"]


@pytest.mark.slow
def test_cli_export_rrd(episode, tmp_path, capsys):
    out = tmp_path / "cli.rrd"
    assert cli_main(["export-rrd", str(episode.run), str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["steps"] == STEPS and out.is_file() and summary["bytes"] == out.stat().st_size
    assert cli_main(["export-rrd", str(tmp_path / "nope"), str(out)]) == 2
    assert f"run directory {tmp_path / 'nope'} does not exist" in capsys.readouterr().err


def test_bad_inputs_name_the_problem(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (tmp_path / "file.txt").write_text("x")
    with pytest.raises(RecordingError, match="does not exist"):
        export_rrd(tmp_path / "missing", tmp_path / "o.rrd")
    with pytest.raises(RecordingError, match="is not a directory"):
        export_rrd(tmp_path / "file.txt", tmp_path / "o.rrd")
    with pytest.raises(RecordingError, match="is not a run directory: it has no events.jsonl"):
        export_rrd(run, tmp_path / "o.rrd")
    (run / "events.jsonl").write_text('{"kind": "episode_started", "step": 0, "t": 0}\n')
    with pytest.raises(RecordingError, match="does not exist or is not a directory"):
        export_rrd(run, tmp_path / "no_such_dir" / "o.rrd")
    with pytest.raises(RecordingError, match="does not exist or is not a directory"):
        export_rrd(run, tmp_path / "file.txt" / "o.rrd")
    with pytest.raises(RecordingError, match="is a directory"):
        (tmp_path / "d.rrd").mkdir()
        export_rrd(run, tmp_path / "d.rrd")
    with pytest.raises(RecordingError, match=r"must end in \.rrd"):
        export_rrd(run, tmp_path / "o.txt")
    (run / "events.jsonl").write_text('{"kind": "proposal", "step": 1}\nnot json\n{"kind": "tick", "step": 1}\n')
    # a line torn by a kill (then appended after by a resume) is skipped and named, not fatal
    summary = export_rrd(run, tmp_path / "o.rrd")
    assert any("events.jsonl" in t and "[2]" in t for t in summary["torn"]), summary["torn"]
    assert summary["step_ids"] == [1]
    with pytest.raises(RecordingError, match=r"exactly one of spawn=True, url=\.\.\., path=\.\.\.; got none"):
        LiveRerunStreamer()
    with pytest.raises(RecordingError, match=r"got \['spawn', 'path'\]"):
        LiveRerunStreamer(spawn=True, path=tmp_path / "x.rrd")
