"""The faster grounding paths decide exactly as the straightforward ones they replace (issue 17).

Each fast path has its plain reference here: the dense per-call slab contacts, ``np.nanmedian``
depth windows, a full timed plan as the reachability test, and per-sample pinocchio FK and
Jacobians. The end-to-end test grounds the ``novaplan bench core`` rollout twice, once with the
references patched in, and asserts the same chosen grasp (index, pose) and the same trajectory.
"""

from __future__ import annotations

import numpy as np
import pytest

from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import IKError
from novaplan_core.geometry import kabsch as kabsch_mod
from novaplan_core.grasping import footprint as footprint_mod
from novaplan_core.grasping.footprint import SIDE_BAND_M, Footprint, SlabContacts, cone_quality
from novaplan_core.grasping.proposer import AntipodalGraspProposer, estimate_normals
from novaplan_core.grasping.synthetic import benchmark_inputs
from novaplan_core.perception import object_flow as object_flow_mod
from novaplan_core.perception.pointcloud import sample_depth_median
from novaplan_core.planning import grasp_choice as grasp_choice_mod
from novaplan_core.robot.kinematics import Fr3Kinematics
from novaplan_core.robot.trajectory import check_ik_path, plan_joint_trajectory

TOL = 1e-6
"""Agreement required of poses (metres), joint angles (radians) and times (seconds)."""


# -- the straightforward references --------------------------------------------------------------

def _reference_slab_contacts(fp: Footprint, d, lat_seed, half_width_m, cos_mu, unseen_quality) -> SlabContacts:
    """The dense slab contacts, one candidate row at a time over every footprint point."""
    side = (np.abs(fp.normals[:, 2]) < 0.5).astype(float)
    n_xy = fp.normals[:, :2] * side[:, None]
    n_norm = np.linalg.norm(n_xy, axis=1)
    along = d @ fp.xy.T
    slab = np.abs(np.c_[-d[:, 1], d[:, 0]] @ fp.xy.T - lat_seed[:, None]) <= half_width_m
    lo = np.where(slab, along, np.inf).min(axis=1)
    hi = np.where(slab, along, -np.inf).max(axis=1)
    proj = np.abs(d @ n_xy.T)
    quality = np.ones(len(d))
    for edge in (lo, hi):
        face = (slab & (np.abs(along - edge[:, None]) <= SIDE_BAND_M)).astype(float)
        k = face @ side
        cos_a = np.sum(face * proj, axis=1) / np.maximum(face @ n_norm, 1e-12)
        quality = np.minimum(quality, np.where(k >= 3, cone_quality(cos_a, cos_mu), unseen_quality))
    return SlabContacts(lo=lo, hi=hi, count=slab.sum(axis=1), quality=quality)


def _reference_slab_contacts_and_extent(self, d, lat_seed, half_width_m, extent_half_width_m, cos_mu, unseen_quality):
    contacts = _reference_slab_contacts(self, d, lat_seed, half_width_m, cos_mu, unseen_quality)
    if extent_half_width_m is None:
        return contacts, None
    return contacts, _reference_slab_contacts(self, d, lat_seed, extent_half_width_m, cos_mu, 1.0)


def _reference_depth_median(depth, uv, mask, radius=2):
    """The masked window median with ``np.nanmedian``."""
    h, w = depth.shape
    u, v = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
    du, dv = np.meshgrid(np.arange(-radius, radius + 1), np.arange(-radius, radius + 1))
    uu, vv = u[:, None] + du.ravel()[None], v[:, None] + dv.ravel()[None]
    inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    uu, vv = np.clip(uu, 0, w - 1), np.clip(vv, 0, h - 1)
    vals = depth[vv, uu].astype(np.float64)
    good = inside & mask[vv, uu] & (vals > 0)
    vals[~good] = np.nan
    out = np.zeros(len(uv))
    has = good.any(axis=1)
    if has.any():
        out[has] = np.nanmedian(vals[has], axis=1)
    return out


def _reference_check_ik_path(kin, Ts, gripper, q0, cfg, **kwargs) -> None:
    """Reachability as the full timed plan (what ``check_ik_path`` replaces)."""
    plan_joint_trajectory(kin, Ts, gripper, q0, cfg, **kwargs)


def _reference_fk_batch(self, qs):
    return np.stack([self.fk(q) for q in qs])


def _reference_tcp_linear_velocities(self, qs, qds):
    return np.stack([self.jacobian(q)[:3] @ qd for q, qd in zip(qs, qds)])


def _patch_references(mp: pytest.MonkeyPatch) -> None:
    mp.setattr(footprint_mod.Footprint, "slab_contacts_and_extent", _reference_slab_contacts_and_extent)
    mp.setattr(kabsch_mod, "_triplet_kabsch", kabsch_mod._batched_kabsch)
    mp.setattr(object_flow_mod, "sample_depth_median", _reference_depth_median)
    mp.setattr(grasp_choice_mod, "check_ik_path", _reference_check_ik_path)
    mp.setattr(Fr3Kinematics, "fk_batch", _reference_fk_batch)
    mp.setattr(Fr3Kinematics, "tcp_linear_velocities", _reference_tcp_linear_velocities)


# -- unit equivalences ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def kin() -> Fr3Kinematics:
    from novaplan_core.sim.world import SimWorld

    return Fr3Kinematics(SimWorld(0).model)


def test_batched_fk_and_tcp_velocity_match_pinocchio(kin: Fr3Kinematics) -> None:
    rng = np.random.default_rng(3)
    qs = rng.uniform(kin.lower, kin.upper, (64, 7))
    qds = rng.normal(0.0, 1.0, (64, 7))
    np.testing.assert_allclose(kin.fk_batch(qs), _reference_fk_batch(kin, qs), atol=1e-12)
    np.testing.assert_allclose(kin.tcp_linear_velocities(qs, qds), _reference_tcp_linear_velocities(kin, qs, qds),
                               atol=1e-12)


def test_closed_form_triplet_kabsch_matches_the_svd() -> None:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    B = 4000
    P = rng.normal(0.0, 0.03, (B, 3, 3))
    R_true = Rotation.random(B, random_state=1).as_matrix()
    noise = rng.choice([0.0, 1e-4, 1e-2, 0.05], size=(B, 1, 1))
    Q = np.einsum("bij,bkj->bki", R_true, P) + rng.normal(0.0, 1.0, (B, 1, 3)) + rng.normal(0.0, 1.0, (B, 3, 3)) * noise
    P[:20, 1] = P[:20, 0]  # a repeated point
    P[20:40, 2] = 2.0 * P[20:40, 0] - P[20:40, 1]  # collinear
    R_ref, t_ref = kabsch_mod._batched_kabsch(P, Q)
    R, t = kabsch_mod._triplet_kabsch(P, Q)
    np.testing.assert_allclose(R, R_ref, atol=1e-9)
    np.testing.assert_allclose(t, t_ref, atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_depth_median_equals_nanmedian_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    for trial in range(40):
        levels = np.array([0.0, 0.5, 0.51, 0.52, 0.7], dtype=np.float32)  # ties and holes
        depth = (rng.choice(levels, size=(40, 50)) if trial % 2
                 else (rng.random((40, 50)) * (rng.random((40, 50)) > 0.3)).astype(np.float32))
        mask = rng.random((40, 50)) > rng.random()
        uv = rng.uniform(-4.0, 54.0, (200, 2))
        assert np.array_equal(sample_depth_median(depth, uv, mask), _reference_depth_median(depth, uv, mask))


def test_fused_slab_contacts_match_two_dense_calls() -> None:
    obj, _, _ = benchmark_inputs(0)
    fp = Footprint.build(obj, estimate_normals(obj), 1500, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    yaw = rng.uniform(0.0, 2.0 * np.pi, 700)
    d = np.c_[np.cos(yaw), np.sin(yaw)]
    lat = np.sum(fp.xy[rng.integers(0, len(fp.xy), 700)] * np.c_[-d[:, 1], d[:, 0]], axis=1)
    cos_mu = float(np.cos(np.radians(20.0)))
    got, wide = fp.slab_contacts_and_extent(d, lat, 0.011, 0.022, cos_mu, 0.85)
    ref = _reference_slab_contacts(fp, d, lat, 0.011, cos_mu, 0.85)
    ref_wide = _reference_slab_contacts(fp, d, lat, 0.022, cos_mu, 1.0)
    assert wide is not None
    for a, b in ((got, ref), (wide, ref_wide)):
        np.testing.assert_array_equal(a.lo, b.lo)
        np.testing.assert_array_equal(a.hi, b.hi)
        np.testing.assert_array_equal(a.count, b.count)
    np.testing.assert_allclose(got.quality, ref.quality, atol=1e-12)
    assert 0 < int((got.quality > 0.0).sum()) < len(d)  # the quality term is exercised both ways


def test_check_ik_path_raises_where_the_timed_plan_does(kin: Fr3Kinematics) -> None:
    cfg = NovaPlanConfig().motion
    q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])
    T = kin.fk(q0)
    near, far = T.copy(), T.copy()
    near[:3, 3] += [0.05, 0.05, -0.1]
    far[:3, 3] = [2.0, 0.0, 0.5]  # out of the arm's reach
    check_ik_path(kin, np.array([near]), np.zeros(1), q0, cfg)
    plan_joint_trajectory(kin, np.array([near]), np.zeros(1), q0, cfg)
    with pytest.raises(IKError):
        plan_joint_trajectory(kin, np.array([far]), np.zeros(1), q0, cfg)
    with pytest.raises(IKError):
        check_ik_path(kin, np.array([far]), np.zeros(1), q0, cfg)


def test_proposer_candidates_unchanged_by_the_fused_slab() -> None:
    obj, _, _ = benchmark_inputs(0)
    cfg = NovaPlanConfig()
    fast = AntipodalGraspProposer.from_config(cfg.grasp).propose(obj, num_candidates=1200)
    with pytest.MonkeyPatch.context() as mp:
        _patch_references(mp)
        ref = AntipodalGraspProposer.from_config(cfg.grasp).propose(obj, num_candidates=1200)
    np.testing.assert_allclose(fast.Ts_world_tcp, ref.Ts_world_tcp, atol=1e-12)
    np.testing.assert_allclose(fast.widths_m, ref.widths_m, atol=1e-12)
    np.testing.assert_allclose(fast.confidence, ref.confidence, atol=1e-12)


# -- end to end: the benchmark's rollout -----------------------------------------------------------

def _ground_bench_rollout():
    """``novaplan bench core``'s grounding_total on its seed-0 rollout: (choice, trajectory, flow)."""
    from novaplan_core.perception.depth_calibration import calibrate_depth
    from novaplan_core.perception.object_flow import object_flow
    from novaplan_core.perception.rollout_analysis import RolloutAnalysis
    from novaplan_core.perception.scene_state import perceive_blocks
    from novaplan_core.perception.segmentation import masks_video
    from novaplan_core.planning.grasp_choice import choose_grasp
    from novaplan_core.planning.grounding import ground_object_flow
    from novaplan_core.planning.images import flow_image
    from novaplan_core.sim.video_model import FlawRates, SimVideoModel
    from novaplan_core.sim.world import SimWorld
    from novaplan_core.types import Proposal

    cfg = NovaPlanConfig()
    world = SimWorld(0)
    obs = world.observe()
    proposal = Proposal(
        action="Reach to the blue block, grasp it from the top, lift it, move it above the red block, "
               "center it, and lower until seated.",
        track_object="blue block", target_object="red block",
    )
    r = SimVideoModel(world, FlawRates.none()).generate(world.copy_data(), proposal, seed=0)
    kin = Fr3Kinematics(world.model)
    blocks = perceive_blocks(obs)
    c = calibrate_depth(r.depth[0], obs.depth, cfg.depth)
    d = c.apply(r.depth)
    m = masks_video(r.frames, proposal.track_object)
    f = object_flow(r.frames, d, m, obs.intrinsics, cfg.object_flow)
    a = RolloutAnalysis(rollout_id=0, calibration=c, depth_metric=d, masks=m, flow=f,
                        flow_image=flow_image(r.frames[0], f.tracks))
    choice = choose_grasp(obs, blocks["blue"], cfg, kin, x_ref=kin.fk(obs.q)[:3, 0])
    g = ground_object_flow(a, obs, blocks["blue"], cfg, choice.grasp, support=blocks.get("red"))
    return choice, plan_joint_trajectory(kin, g.Ts_world_tcp, g.gripper, obs.q, cfg.motion), f


@pytest.mark.slow
def test_bench_rollout_grounds_to_the_same_grasp_and_trajectory() -> None:
    fast_choice, fast_traj, fast_flow = _ground_bench_rollout()
    with pytest.MonkeyPatch.context() as mp:
        _patch_references(mp)
        ref_choice, ref_traj, ref_flow = _ground_bench_rollout()
    assert fast_choice.method == ref_choice.method == "proposer"
    assert fast_choice.index == ref_choice.index
    np.testing.assert_allclose(fast_choice.grasp.T_world_tcp, ref_choice.grasp.T_world_tcp, atol=TOL)
    assert fast_choice.grasp.width_m == pytest.approx(ref_choice.grasp.width_m, abs=TOL)
    np.testing.assert_allclose(fast_flow.Ts_motion, ref_flow.Ts_motion, atol=TOL)
    np.testing.assert_array_equal(fast_flow.visible, ref_flow.visible)
    assert fast_traj.times.shape == ref_traj.times.shape
    np.testing.assert_allclose(fast_traj.times, ref_traj.times, atol=TOL)
    np.testing.assert_allclose(fast_traj.q, ref_traj.q, atol=TOL)
    np.testing.assert_allclose(fast_traj.qd, ref_traj.qd, atol=TOL)
    np.testing.assert_allclose(fast_traj.Ts_world_tcp, ref_traj.Ts_world_tcp, atol=TOL)
    np.testing.assert_array_equal(fast_traj.gripper, ref_traj.gripper)
