"""Robot execution layer: kinematics, IK, trajectory planning, control and safety (offline)."""

from __future__ import annotations

import threading

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import novaplan_core.sim.scene as scene_mod
from novaplan_core.config import MotionConfig
from novaplan_core.errors import ConfigError, IKError, UnsafeTrajectory
from novaplan_core.robot import trajectory as traj_mod
from novaplan_core.robot.controller import SimArmController
from novaplan_core.robot.ik import pose_error, solve_ik
from novaplan_core.robot.kinematics import FRAME_NAMES, LINK_NAMES, Fr3Kinematics
from novaplan_core.robot.safety import check_trajectory, require_safe
from novaplan_core.robot.trajectory import JointTrajectory, hold, plan_joint_trajectory
from novaplan_core.robot_model import description as fr3
from novaplan_core.sim.fr3 import HOME_QPOS, JOINT_LOWER, JOINT_UPPER

CFG = MotionConfig()
OPEN = 0.0425
# Blocks parked far from where the tests move the arm.
CLEAR_BLOCKS = {
    "block_red": np.array([0.6, 0.35, 0.0254]),
    "block_blue": np.array([0.35, 0.4, 0.0254]),
    "block_green": np.array([0.6, -0.35, 0.0254]),
    "block_yellow": np.array([0.35, -0.4, 0.0254]),
}


@pytest.fixture(scope="module")
def scene():
    return scene_mod.compile_scene()


@pytest.fixture(scope="module")
def kin(scene):
    return Fr3Kinematics(scene.model)


@pytest.fixture()
def data(scene):
    d = mujoco.MjData(scene.model)
    scene_mod.reset_data(scene, d, CLEAR_BLOCKS)
    return d


def _down(kin: Fr3Kinematics, p) -> np.ndarray:
    """TCP pose at p (m) with the approach axis pointing straight down (home orientation)."""
    T = np.eye(4)
    T[:3, :3] = kin.fk(HOME_QPOS)[:3, :3]
    T[:3, 3] = p
    return T


def _fk_mismatch(scene, kin: Fr3Kinematics, q: np.ndarray) -> float:
    m = scene.model
    d = mujoco.MjData(m)
    d.qpos[scene.arm_qpos_adr] = q
    mujoco.mj_kinematics(m, d)
    worst = 0.0
    for name in FRAME_NAMES:
        T = kin.fk_frame(q, name)
        if name in ("tcp", "attachment_site"):
            sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, name)
            p, R = d.site_xpos[sid], d.site_xmat[sid].reshape(3, 3)
        else:
            bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
            p, R = d.xpos[bid], d.xmat[bid].reshape(3, 3)
        worst = max(worst, float(np.abs(T[:3, 3] - p).max()), float(np.abs(T[:3, :3] - R).max()))
    return worst


# --- kinematics ---------------------------------------------------------------------------

@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=7, max_size=7))
def test_fk_matches_mujoco_all_frames(scene, kin, u):
    q = JOINT_LOWER + np.array(u) * (JOINT_UPPER - JOINT_LOWER)
    assert _fk_mismatch(scene, kin, q) < 1e-9
    assert np.allclose(kin.fk(q), kin.fk_frame(q, "tcp"), atol=0.0)


def test_jacobian_matches_mujoco(scene, kin):
    m, d = scene.model, mujoco.MjData(scene.model)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(kin.lower, kin.upper)
        d.qpos[scene.arm_qpos_adr] = q
        mujoco.mj_forward(m, d)
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, scene.tcp_site_id)
        J_mj = np.vstack([jp, jr])[:, scene.arm_dof_adr]
        assert np.abs(kin.jacobian(q) - J_mj).max() < 1e-9


def test_fk_matches_builtin_fallback(monkeypatch):
    monkeypatch.setattr(scene_mod, "load_fr3_spec", lambda: (fr3._builtin_spec(), "builtin"))
    sc = scene_mod.compile_scene()
    assert sc.info.robot_source == "builtin"
    k = Fr3Kinematics(sc.model)
    rng = np.random.default_rng(5)
    for _ in range(20):
        assert _fk_mismatch(sc, k, rng.uniform(k.lower, k.upper)) < 1e-9


def test_kinematics_limits_and_bad_input(kin):
    assert kin.lower.shape == kin.upper.shape == kin.velocity_limits.shape == (7,)
    assert np.all(kin.lower < kin.upper)
    assert set(LINK_NAMES) < set(kin.frame_ids)
    with pytest.raises(ConfigError, match="expected \\(7,\\)"):
        kin.fk(np.zeros(6))
    with pytest.raises(ConfigError, match="unknown"):
        kin.fk_frame(HOME_QPOS, "fr3_link9")


# --- IK -------------------------------------------------------------------------------------

def _reachable_targets(kin: Fr3Kinematics, n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out: list[np.ndarray] = []
    while len(out) < n:
        T = kin.fk(rng.uniform(kin.lower, kin.upper))
        x, y, z = T[:3, 3]
        if 0.3 < x < 0.7 and abs(y) < 0.3 and 0.05 < z < 0.4 and T[2, 2] < -0.9:
            out.append(T)
    return out


def test_ik_round_trip(kin):
    for T in _reachable_targets(kin, 25, seed=11):
        q = solve_ik(kin, T, HOME_QPOS, CFG)
        assert np.all(q >= kin.lower) and np.all(q <= kin.upper)
        dp, dr = pose_error(kin.fk(q), T)
        assert dp <= 1e-4 and dr <= 1e-3


def test_ik_position_only_and_failure(kin):
    T = _down(kin, [0.5, 0.1, 0.2])
    T[:3, :3] = np.eye(3)  # orientation ignored
    q = solve_ik(kin, T, HOME_QPOS, CFG, position_only=True)
    assert np.linalg.norm(kin.fk(q)[:3, 3] - T[:3, 3]) <= 1e-4
    far = _down(kin, [1.6, 0.0, 0.3])
    with pytest.raises(IKError, match=r"p=\[1\.6.*residual"):
        solve_ik(kin, far, HOME_QPOS, CFG, restarts=1)


# --- trajectory -----------------------------------------------------------------------------

def test_planned_trajectory_respects_limits(kin):
    wps = np.array([
        _down(kin, [0.45, -0.15, 0.25]), _down(kin, [0.55, 0.15, 0.25]), _down(kin, [0.55, 0.15, 0.06]),
        _down(kin, [0.55, 0.15, 0.06]), _down(kin, [0.55, 0.15, 0.25]),
    ])
    grip = np.array([OPEN, OPEN, OPEN, 0.0, 0.0])
    tr = plan_joint_trajectory(kin, wps, grip, HOME_QPOS, CFG)
    vmax = CFG.velocity_scale * kin.velocity_limits
    assert np.all(np.abs(tr.qd) <= vmax + 1e-6)
    ee = [np.linalg.norm(kin.jacobian(q)[:3] @ qd) for q, qd in zip(tr.q, tr.qd)]
    assert max(ee) <= CFG.max_ee_speed_mps * 1.02
    assert np.all(tr.q >= kin.lower) and np.all(tr.q <= kin.upper)
    assert np.allclose(tr.q[0], HOME_QPOS) and np.allclose(tr.qd[[0, -1]], 0.0)
    assert np.all(np.diff(tr.times) > 0) and np.allclose(np.diff(tr.times), 1.0 / traj_mod.SAMPLE_RATE_HZ, atol=1e-3)
    assert np.linalg.norm(tr.Ts_world_tcp[-1, :3, 3] - wps[-1, :3, 3]) < 1e-4
    assert np.allclose(tr.Ts_world_tcp[10], kin.fk(tr.q[10]))
    # The closing happens at rest and its segment lasts >= 0.6 s.
    closed = np.flatnonzero(tr.gripper == 0.0)
    t_close = tr.times[closed[0]]
    at_grasp = np.linalg.norm(tr.Ts_world_tcp[:, :3, 3] - wps[2, :3, 3], axis=1) < 1e-4
    assert tr.times[at_grasp].max() - t_close >= traj_mod.GRIPPER_SETTLE_S - 0.02
    # Straight TCP lines between the waypoints (checked on the descent).
    descent = (tr.times > 0) & (tr.Ts_world_tcp[:, 2, 3] < 0.24) & (tr.times < t_close)
    assert np.abs(tr.Ts_world_tcp[descent, :2, 3] - wps[2, :2, 3]).max() < 2e-3


def test_branch_flip_is_rejected(kin, monkeypatch):
    calls = {"n": 0}
    real = traj_mod.solve_ik

    def flipping(k, T, q0, cfg, **kw):
        calls["n"] += 1
        q = real(k, T, q0, cfg, **kw)
        return q + (np.array([0, 0, 0, 0, 0, 0, 0.8]) if calls["n"] == 5 else 0.0)

    monkeypatch.setattr(traj_mod, "solve_ik", flipping)
    wps = np.array([_down(kin, [0.5, -0.1, 0.2]), _down(kin, [0.5, 0.1, 0.2])])
    with pytest.raises(IKError, match="branch flip.*fr3_joint7"):
        plan_joint_trajectory(kin, wps, np.full(2, OPEN), HOME_QPOS, CFG)


def test_the_last_waypoint_in_joint_space_ends_at_q_last(kin):
    """From a wrist turned 60 deg the park is reached by joint interpolation: the last sample is
    HOME_QPOS, each joint stays between its start and end values on that segment, within its limits."""
    R = np.diag([1.0, -1.0, -1.0])
    c, s = np.cos(np.radians(60)), np.sin(np.radians(60))
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ R
    T[:3, 3] = [0.45, 0.2, 0.2]
    park = kin.fk(HOME_QPOS)
    tr = plan_joint_trajectory(kin, np.array([T, park]), np.full(2, OPEN), HOME_QPOS, CFG, q_last=HOME_QPOS)
    assert np.allclose(tr.q[-1], HOME_QPOS, atol=1e-6)
    assert np.linalg.norm(tr.Ts_world_tcp[-1, :3, 3] - park[:3, 3]) < 1e-4
    at_T = int(np.argmin(np.linalg.norm(tr.Ts_world_tcp[:, :3, 3] - T[:3, 3], axis=1)))
    back = tr.q[at_T:]
    # joint interpolation: every joint stays between its value at T and home (spline overshoot < 2 mrad)
    lo, hi = np.minimum(back[0], HOME_QPOS) - 2e-3, np.maximum(back[0], HOME_QPOS) + 2e-3
    assert np.all(back >= lo) and np.all(back <= hi)
    assert np.all(tr.q >= kin.lower - 1e-9) and np.all(tr.q <= kin.upper + 1e-9)
    with pytest.raises(ConfigError, match="q_last="):
        plan_joint_trajectory(kin, np.array([T, park]), np.full(2, OPEN), HOME_QPOS, CFG, q_last=np.full(7, 9.0))


def test_an_approach_in_joint_space_avoids_the_flip_of_a_straight_one(kin):
    """A grasp turned -176 deg and tilted 12.5 deg: the straight Cartesian approach from home flips the
    wrist; the approach in joint space reaches the pre-grasp (each joint between its start and end
    values) and the straight descent then ends on the grasp."""
    from novaplan_core.sim.imagined_motion import rot

    R = rot([np.cos(np.radians(-151.7)), np.sin(np.radians(-151.7)), 0.0], np.radians(12.5)) \
        @ rot([0.0, 0.0, 1.0], np.radians(-176.4)) @ kin.fk(HOME_QPOS)[:3, :3]
    G = np.eye(4)
    G[:3, :3], G[:3, 3] = R, [0.528, -0.136, 0.079]
    pre = G.copy()
    pre[:3, 3] -= 0.1 * R[:, 2]
    with pytest.raises(IKError, match="branch flip on the way to waypoint 0"):
        plan_joint_trajectory(kin, np.array([pre, G]), np.full(2, OPEN), HOME_QPOS, CFG)
    tr = plan_joint_trajectory(kin, np.array([pre, G]), np.full(2, OPEN), HOME_QPOS, CFG, approach_in_joint_space=True)
    assert np.linalg.norm(tr.Ts_world_tcp[-1, :3, 3] - G[:3, 3]) < 1e-4
    assert pose_error(tr.Ts_world_tcp[-1], G)[1] < 1e-3
    at_pre = int(np.argmin(np.linalg.norm(tr.Ts_world_tcp[:, :3, 3] - pre[:3, 3], axis=1)))
    approach = tr.q[:at_pre + 1]
    lo, hi = np.minimum(HOME_QPOS, approach[-1]) - 2e-3, np.maximum(HOME_QPOS, approach[-1]) + 2e-3
    assert np.all(approach >= lo) and np.all(approach <= hi)


def test_hold_and_validation(kin):
    h = hold(HOME_QPOS, OPEN, 0.5, kin=kin)
    assert h.duration == pytest.approx(0.5) and np.allclose(h.qd, 0.0)
    q, _qd, g = h.sample(0.25)
    assert np.allclose(q, HOME_QPOS) and g == OPEN
    with pytest.raises(ConfigError, match="gripper"):
        hold(HOME_QPOS, 0.06, 0.5)
    with pytest.raises(ConfigError, match="shape"):
        JointTrajectory(times=np.arange(3.0), q=np.zeros((2, 7)), qd=np.zeros((3, 7)),
                        gripper=np.zeros(3), Ts_world_tcp=np.zeros((3, 4, 4)))
    with pytest.raises(ValueError):
        h.q[0, 0] = 1.0  # read-only arrays


# --- controller -----------------------------------------------------------------------------

def test_controller_tracks_straight_line(scene, kin, data):
    ctl = SimArmController(scene, data, kin)
    start, end = np.array([0.5, -0.15, 0.15]), np.array([0.5, 0.15, 0.15])
    r0 = ctl.execute(plan_joint_trajectory(kin, _down(kin, start)[None], np.array([OPEN]), ctl.q, CFG))
    assert r0.completed and r0.final_tcp_error_m < 2e-3
    line = np.array([_down(kin, start + s * (end - start)) for s in np.linspace(0.0, 1.0, 16)])
    tr = plan_joint_trajectory(kin, line, np.full(16, OPEN), ctl.q, CFG)
    ticks: list[float] = []
    r = ctl.execute(tr, on_tick=ticks.append)
    assert r.completed and not r.stopped
    assert r.final_tcp_error_m < 2e-3
    assert r.max_tracking_error_rad < 0.02
    assert r.duration_s == pytest.approx(tr.duration + 0.3, abs=0.01)
    assert len(ticks) == pytest.approx(r.duration_s / 0.05, abs=1.5)
    assert r.q_log.shape[1] == 7 and len(r.t_log) == len(r.q_log)
    assert np.median(np.diff(r.t_log)) == pytest.approx(0.05, abs=1e-6)
    tcp = np.array([kin.fk(q)[:3, 3] for q in r.q_log])
    assert np.abs(tcp[:, 0] - 0.5).max() < 3e-3 and np.abs(tcp[:, 2] - 0.15).max() < 3e-3
    assert np.linalg.norm(data.site_xpos[scene.tcp_site_id] - end) < 2e-3


def test_estop_and_gripper(scene, kin, data):
    ctl = SimArmController(scene, data, kin)
    wps = np.array([_down(kin, [0.5, -0.2, 0.3])])
    tr = plan_joint_trajectory(kin, wps, np.array([OPEN]), ctl.q, CFG)
    stop = threading.Event()
    ticks: list[float] = []

    def on_tick(t: float) -> None:
        ticks.append(t)
        if len(ticks) == 6:  # 0.3 s into the motion
            stop.set()

    r = ctl.execute(tr, stop_event=stop, on_tick=on_tick)
    assert r.stopped and not r.completed and r.duration_s < tr.duration
    assert np.abs(data.qvel[scene.arm_dof_adr]).max() < 0.05
    g = ctl.set_gripper(0.0, settle_s=0.6)
    assert g.completed and np.all(data.qpos[scene.finger_qpos_adr] < 2e-3)
    with pytest.raises(ConfigError, match="half_opening"):
        ctl.set_gripper(0.05)
    far = hold(HOME_QPOS + 0.3, OPEN, 0.2)
    with pytest.raises(UnsafeTrajectory, match="away from"):
        ctl.execute(far)


# --- safety ---------------------------------------------------------------------------------

def test_safety_flags_table_collision(scene, kin, data):
    wps = np.array([_down(kin, [0.55, -0.1, 0.2]), _down(kin, [0.55, -0.1, -0.05])])
    tr = plan_joint_trajectory(kin, wps, np.full(2, OPEN), HOME_QPOS, CFG)
    rep = check_trajectory(scene, kin, tr, CFG, base_data=data)
    assert not rep.ok and rep.checked_samples == len(tr.times)
    assert any("table" in v and "collision" in v for v in rep.violations)
    assert any("TCP z=" in v and "workspace" in v for v in rep.violations)
    assert rep.min_clearance_m < 0.0
    with pytest.raises(UnsafeTrajectory, match="table"):
        require_safe(rep)


def test_safety_flags_joint_and_velocity_limits(scene, kin, data):
    q = HOME_QPOS.copy()
    q[3] = JOINT_UPPER[3] + 0.05
    rep = check_trajectory(scene, kin, hold(q, OPEN, 0.3, kin=kin), CFG, base_data=data)
    assert not rep.ok
    assert any("fr3_joint4" in v and "upper limit" in v and "t=0.000s" in v for v in rep.violations)
    fast = hold(HOME_QPOS, OPEN, 0.3, kin=kin)
    qd = np.zeros_like(fast.qd)
    qd[5, 0] = 3.0
    fast = JointTrajectory(times=fast.times, q=fast.q, qd=qd, gripper=fast.gripper, Ts_world_tcp=fast.Ts_world_tcp)
    rep = check_trajectory(scene, kin, fast, CFG, base_data=data)
    assert rep.violations[0] == "t=0.050s: fr3_joint1 |qd|=3.000 rad/s exceeds limit 2.62 rad/s"
    # the spike also breaks the positions' integral and the acceleration limit, at the same joint only
    assert {v.kind for v in rep.details} == {"velocity", "qd_consistency", "acceleration", "jerk"}
    assert {v.joint for v in rep.details} == {"fr3_joint1"}


def test_held_block_may_stay_as_deep_as_it_rests_but_not_be_pushed_deeper(scene, kin, data):
    """A block that rests pressed 1.5 mm into the table (as the simulator can leave a fallen one) is
    grasped and lifted: accepted. Pushed 2 mm further down while held: flagged, naming the depths."""
    from novaplan_core.robot.safety import CarriedObject
    from novaplan_core.sim.scene import BLOCK_SIZE

    p = np.array([0.6, -0.35, BLOCK_SIZE / 2 - 0.0015])
    d = mujoco.MjData(scene.model)
    scene_mod.reset_data(scene, d, {**CLEAR_BLOCKS, "block_green": p})
    mujoco.mj_forward(scene.model, d)

    def lift(dip_m: float) -> JointTrajectory:
        wps = np.array([_down(kin, p + [0, 0, 0.12]), _down(kin, p), _down(kin, p),
                        _down(kin, p - [0, 0, dip_m]), _down(kin, p + [0, 0, 0.12])])
        return plan_joint_trajectory(kin, wps, np.array([OPEN, OPEN, 0.0, 0.0, 0.0]), HOME_QPOS, CFG)

    T_obj = np.eye(4)
    T_obj[:3, 3] = p
    held = CarriedObject(body="block_green", T_tcp_obj=np.linalg.inv(_down(kin, p)) @ T_obj)
    rep = check_trajectory(scene, kin, lift(0.0), CFG, base_data=d, ignore_bodies=["block_green"], carried=held)
    assert rep.ok, rep.violations
    rep = check_trajectory(scene, kin, lift(0.002), CFG, base_data=d, ignore_bodies=["block_green"], carried=held)
    assert any("carried block_green <-> table" in v and "allowed 2.5 mm" in v for v in rep.violations), rep.violations


def test_safety_passes_and_ignores_bodies(scene, kin, data):
    tr = plan_joint_trajectory(kin, np.array([_down(kin, [0.5, 0.0, 0.2])]), np.array([OPEN]), HOME_QPOS, CFG)
    rep = check_trajectory(scene, kin, tr, CFG, base_data=data)
    assert rep.ok and rep.violations == () and rep.min_clearance_m > 0.01
    require_safe(rep)
    # Lower onto a block: flagged, unless the block is ignored (it is the one being grasped).
    blk = CLEAR_BLOCKS["block_red"]
    wps = np.array([_down(kin, blk + [0, 0, 0.15]), _down(kin, blk + [0, 0, 0.02])])
    tr = plan_joint_trajectory(kin, wps, np.full(2, 0.0), HOME_QPOS, CFG)
    assert any("block_red" in v for v in check_trajectory(scene, kin, tr, CFG, base_data=data).violations)
    assert check_trajectory(scene, kin, tr, CFG, base_data=data, ignore_bodies=["block_red"]).ok
    with pytest.raises(ConfigError, match="not in the scene"):
        check_trajectory(scene, kin, tr, CFG, ignore_bodies=["no_such_body"])
