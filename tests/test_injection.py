"""Failure injection: each injected failure happens in the physics, and the critic notices it."""

import json

import mujoco
import numpy as np
import pytest

from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import ConfigError
from novaplan_core.planning.loop import EpisodeRunner
from novaplan_core.sim.injection import Injection, Injector, parse_injections
from novaplan_core.sim.scene import BLOCK_SIZE
from novaplan_core.sim.tasks import make_task
from novaplan_core.sim.world import SimWorld
from novaplan_core.supervisor import AutoSupervisor


def test_parse_injections_names_the_bad_spec():
    assert parse_injections(["slip@2", "jam@3"]) == (Injection("slip", 2), Injection("jam", 3))
    for bad in ("slip", "melt@2", "slip@0", "slip@x"):
        with pytest.raises(ConfigError, match=f"--inject '{bad}'"):
            parse_injections([bad])
    with pytest.raises(ConfigError, match="at most one failure per step"):
        parse_injections(["slip@2", "misplace@2"])


def test_misplace_and_jam_move_the_object_in_the_physics():
    world = SimWorld(0)
    red, _ = world.block_pose("block_red")
    inj = Injector(world, (Injection("misplace", 1), Injection("jam", 2)), seed=3)
    rec = inj.after_step(1, "block_red", None)
    p, _ = world.block_pose("block_red")
    assert rec["failure"] == "misplace" and 0.05 - 1e-6 <= rec["moved_m"] <= 0.08 + 1e-6
    assert abs(p[2] - BLOCK_SIZE / 2) < 0.005  # it lies on the table
    # jam: put blue on red, then jam it: it stays tilted on the rim
    bp, _ = world.block_pose("block_blue")
    adr = world.scene.block_qpos_adr["block_blue"]
    world.data.qpos[adr:adr + 3] = p + np.array([0.0, 0.0, BLOCK_SIZE])
    world.data.qpos[adr + 3:adr + 7] = [1, 0, 0, 0]
    rec = inj.after_step(2, "block_blue", "block_red")
    _, q = world.block_pose("block_blue")
    tilt = np.degrees(2 * np.arccos(min(1.0, abs(q[0]))))
    assert rec["failure"] == "jam" and tilt > 5.0


@pytest.mark.slow
def test_a_slip_is_caught_by_the_critic_and_recovered(tmp_path):
    world = SimWorld(0)
    runner = EpisodeRunner(world, make_task("block_stacking", 0), AutoSupervisor(), NovaPlanConfig(),
                           runs_root=tmp_path, seed=0, injections=parse_injections(["slip@1"]))
    res = runner.run(max_steps=2)
    events = [json.loads(line) for line in (runner.log.dir / "events.jsonl").read_text().splitlines()]
    slip = [e for e in events if e["kind"] == "injected"]
    assert len(slip) == 1 and slip[0]["body"] == "block_blue" and slip[0]["at_height_m"] > BLOCK_SIZE / 2 + 0.03
    verdicts = [e for e in events if e["kind"] == "verified"]
    assert verdicts[0]["success"] is False and verdicts[0]["ground_truth_steps"] == 0
    assert verdicts[1]["success"] is True and verdicts[1]["ground_truth_steps"] == 1
    assert res.recoveries == 1 and res.recoveries_succeeded == 1 and res.executed_steps == 2
    # NovaPlan's layout: the executed rollout of each step, as video, end frame and metric depth
    from novaplan_core.backends.media import decode_mp4

    sel = runner.log.dir / "step_002" / "selected_rollout"
    video = decode_mp4((sel / "rgb_video_16fps.mp4").read_bytes(), what="selected rollout")
    assert video.shape == (41, 480, 640, 3)
    depth = np.load(sel / "end_frame_depth_m.npy")
    assert depth.shape == (480, 640) and 0.5 < float(np.nanmedian(depth[depth > 0])) < 1.5


@pytest.mark.slow
def test_a_block_left_off_centre_is_pushed_back_with_the_index_finger(tmp_path):
    world = SimWorld(0)
    runner = EpisodeRunner(world, make_task("block_stacking", 0), AutoSupervisor(), NovaPlanConfig(),
                           runs_root=tmp_path, seed=0, injections=parse_injections(["misplace@1"]))
    res = runner.run(max_steps=2)
    events = [json.loads(line) for line in (runner.log.dir / "events.jsonl").read_text().splitlines()]
    inj = next(e for e in events if e["kind"] == "injected")
    assert inj["failure"] == "misplace" and 0.02 - 1e-6 <= inj["moved_m"] <= 0.03 + 1e-6
    verdicts = [e for e in events if e["kind"] == "verified"]
    assert verdicts[0]["success"] is False
    mode = next(e for e in events if e["kind"] == "recovery_mode")
    assert mode["mode"] == "non_prehensile" and mode["finger"] == "index"
    assert mode["prompt_P"].rstrip().endswith("CONTACT FINGER: index")
    attempt = runner.log.dir / "step_002" / "recovery" / "attempt_001"
    assert (attempt / "annotated.png").exists() and (attempt / "recovery.json").exists()
    grounded = [e for e in events if e["kind"] == "grounded"]
    assert grounded[-1]["mode"] == "non_prehensile"
    # the push put it back: ground truth says blue rests on red again
    assert verdicts[1]["ground_truth_steps"] == 1, verdicts[1]
    assert res.recoveries_succeeded == 1


def test_a_jammed_kit_part_stays_caught_at_its_socket_instead_of_being_thrown():
    """A seated U set tilted overlaps its socket's walls; it is raised clear first, so it comes to rest
    on the board's rim next to the socket (not seated, within 5 cm), not flung across the table."""
    from novaplan_core.sim.props import FmbBase, part_bottom
    from novaplan_core.sim.tasks import make_world
    from novaplan_core.sim.tasks.fmb_assembly import BASE, FmbAssembly, U
    from novaplan_core.sim.tasks.layouts import pose
    from novaplan_core.sim.tasks.predicates import part_seated

    task = FmbAssembly(0)
    world = make_world(task, 0)
    base = next(p for p in task.props() if isinstance(p, FmbBase))
    sx, sy = base.socket_xy("u")
    yaw = np.radians(base.yaw_deg)
    socket = np.array(base.xy) + [np.cos(yaw) * sx - np.sin(yaw) * sy, np.sin(yaw) * sx + np.cos(yaw) * sy]
    adr = world.scene.free_qpos_adr[U]
    world.data.qpos[adr:adr + 7] = pose(*socket, base.socket_bottom_z - part_bottom("u"), base.yaw_deg)
    mujoco.mj_forward(world.model, world.data)
    assert part_seated(world, U, BASE)
    rec = Injector(world, (Injection("jam", 1),), seed=0).after_step(1, U, None)
    assert rec["failure"] == "jam" and rec["raised_m"] > 0.005
    p = world.data.qpos[adr:adr + 3]
    assert not part_seated(world, U, BASE)
    assert np.linalg.norm(p[:2] - socket) < 0.05 and p[2] > base.socket_bottom_z - part_bottom("u") + 0.01
