"""The safety check's per-sample limits: steps, qd consistency, acceleration, jerk, non-finite values."""

from __future__ import annotations

import numpy as np
import pytest

import novaplan_core.sim.scene as scene_mod
from novaplan_core.config import FR3_JOINT_ACCELERATION_LIMITS, MotionConfig, SafetyConfig
from novaplan_core.errors import ConfigError, UnsafeTrajectory
from novaplan_core.robot.kinematics import Fr3Kinematics
from novaplan_core.robot.safety import check_motion, require_safe
from novaplan_core.robot.safety_fuzz import raw_trajectory
from novaplan_core.robot.trajectory import GRIPPER_MAX, JointTrajectory, plan_joint_trajectory
from novaplan_core.robot_model.fr3 import HOME_QPOS

MOTION = MotionConfig()
SAFETY = SafetyConfig()


@pytest.fixture(scope="module")
def kin():
    return Fr3Kinematics(scene_mod.compile_scene().model)


@pytest.fixture(scope="module")
def planned(kin) -> JointTrajectory:
    T = kin.fk(HOME_QPOS)
    T2 = T.copy()
    T2[:3, 3] += [0.15, 0.2, -0.25]
    return plan_joint_trajectory(kin, np.array([T2, T]), np.array([GRIPPER_MAX, 0.0]), HOME_QPOS, MOTION)


def test_planned_motion_passes_and_keeps_within_the_planner_share_of_the_acceleration_limit(kin, planned):
    rep = check_motion(kin, planned, MOTION, SAFETY, None)
    assert rep.ok, rep.violations
    acc = np.abs(np.diff(planned.qd, axis=0) / np.diff(planned.times)[:, None])
    assert acc.max() <= MOTION.acceleration_scale * max(FR3_JOINT_ACCELERATION_LIMITS) * 1.01, acc.max()
    assert acc.max() > 0.5  # it does accelerate: the bound is not met by standing still


def test_a_position_jump_with_qd_unchanged_is_refused_naming_the_implied_speed(kin, planned):
    q = planned.q.copy()
    k = len(q) // 2
    q[k:, 2] += 0.2
    bad = raw_trajectory(planned.times, q, planned.qd, planned.gripper, np.stack([kin.fk(qi) for qi in q]))
    rep = check_motion(kin, bad, MOTION, SAFETY, None)
    step = next(v for v in rep.details if v.kind == "step")
    assert (step.sample, step.joint) == (k - 1, "fr3_joint3")
    assert step.value == pytest.approx(abs(q[k, 2] - q[k - 1, 2]), abs=1e-9) and step.value > 0.19
    assert step.value / (planned.times[k] - planned.times[k - 1]) > 15.0  # ~20 rad/s implied
    assert step.limit == pytest.approx(2.62 * (planned.times[k] - planned.times[k - 1]), rel=1e-5)
    assert any(v.kind == "qd_consistency" and v.joint == "fr3_joint3" for v in rep.details)
    with pytest.raises(UnsafeTrajectory, match="fr3_joint3 moves") as err:
        require_safe(rep)
    assert err.value.violations == rep.details


def test_a_small_jump_under_the_speed_limit_is_still_caught_by_qd(kin, planned):
    """5 mrad in one sample is within 2.62 rad/s x 10 ms: only qd's integral shows it."""
    q = planned.q.copy()
    q[40:, 0] += 0.005
    rep = check_motion(kin, raw_trajectory(planned.times, q, planned.qd, planned.gripper,
                                 np.stack([kin.fk(qi) for qi in q])), MOTION, SAFETY, None)
    assert {v.kind for v in rep.details} == {"qd_consistency"}
    assert rep.details[0].sample == 39 and rep.details[0].value == pytest.approx(0.005, abs=2e-4)


@pytest.mark.parametrize("array, index", [("q", (10, 3)), ("qd", (5, 6)), ("times", (7,)), ("gripper", (3,)),
                                          ("Ts_world_tcp", (12, 0, 3))])
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_every_non_finite_value_is_refused_with_its_place(kin, planned, array, index, value):
    arrs = {n: np.array(getattr(planned, n), copy=True) for n in ("times", "q", "qd", "gripper", "Ts_world_tcp")}
    arrs[array][index] = value
    rep = check_motion(kin, raw_trajectory(**{"Ts": arrs.pop("Ts_world_tcp"), **arrs}), MOTION, SAFETY, None)
    assert not rep.ok
    v = next(v for v in rep.details if v.kind == "non_finite")
    assert v.sample == index[0] and (np.isnan(v.value) if np.isnan(value) else v.value == value)
    assert array in v.message


def test_the_limits_are_validated():
    with pytest.raises(ConfigError, match="joint_jerk_limits"):
        SafetyConfig(joint_jerk_limits=(1.0,) * 6)
    with pytest.raises(ConfigError, match="fixtures"):
        SafetyConfig(fixtures=((0.0, 0.0, 0.0, 0.1, 0.1, 0.0),))
