"""Property test of the safety check: corrupted valid trajectories are refused before execution."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import novaplan_core.sim.scene as scene_mod
from novaplan_core.config import MotionConfig, SafetyConfig
from novaplan_core.robot.kinematics import Fr3Kinematics
from novaplan_core.robot.safety import check_motion
from novaplan_core.robot.safety_fuzz import KINDS, FuzzCase, corrupt, run_fuzz, synthetic_cases

MOTION = MotionConfig()
SAFETY = SafetyConfig()


@functools.cache
def _setup() -> tuple[Fr3Kinematics, tuple[FuzzCase, ...]]:
    scene = scene_mod.compile_scene()
    kin = Fr3Kinematics(scene.model)
    return kin, tuple(synthetic_cases(scene.model, kin, MOTION, SAFETY))


def _refused_as_expected(case_index: int, kind: str | None, seed: int) -> None:
    kin, cases = _setup()
    case = cases[case_index % len(cases)]
    c = corrupt(case, np.random.default_rng(seed), kind=kind, kin=kin)
    # the collision check runs on every trajectory; skipping it once refused only saves time, except where
    # the collision is what the corruption is about
    rep = check_motion(kin, c.traj, MOTION, SAFETY, case.collision, collide_when_refused="collision" in c.expected)
    assert not rep.ok, f"{case.name}: {c.kind}: {c.detail} was accepted"
    kinds = {v.kind for v in rep.details}
    assert kinds & c.expected, f"{case.name}: {c.kind}: {c.detail}: refused as {sorted(kinds)}, expected {set(c.expected)}"
    assert all(v.message and v.sample >= -1 for v in rep.details)


def test_valid_planner_trajectories_pass():
    """The planner's transit, pick (carry) and place motions in the perceived world: all accepted."""
    kin, cases = _setup()
    for case in cases:
        rep = check_motion(kin, case.traj, MOTION, SAFETY, case.collision)
        assert rep.ok, (case.name, rep.violations)
        assert rep.min_clearance_m > 0.0


@pytest.mark.parametrize("kind", KINDS)
def test_every_corruption_kind_is_refused_by_its_check(kind):
    for case_index in range(3):
        _refused_as_expected(case_index, kind, seed=17 + case_index)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case_index=st.integers(0, 2), kind=st.sampled_from(KINDS), seed=st.integers(0, 2**32 - 1))
def test_random_corruptions_are_refused(case_index, kind, seed):
    _refused_as_expected(case_index, kind, seed)


@pytest.mark.slow
@settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case_index=st.integers(0, 2), kind=st.sampled_from(KINDS), seed=st.integers(0, 2**32 - 1))
def test_1000_random_corruptions_are_refused(case_index, kind, seed):
    _refused_as_expected(case_index, kind, seed)


def test_run_fuzz_counts_what_the_benchmark_reports():
    """The counter a benchmark calls: every corrupted trajectory refused, every valid one passed."""
    kin, cases = _setup()
    res = run_fuzz(kin, cases, MOTION, SAFETY, n=44, seed=3)
    assert (res.trajectories_corrupted, res.trajectories_refused, res.refused_as_expected) == (44, 44, 44), \
        (res.accepted, res.unexpected)
    assert (res.valid_checked, res.valid_passed) == (3, 3)
    assert sum(c for c, _ in res.by_kind.values()) == 44
    assert res.record()["trajectories_refused"] == 44
