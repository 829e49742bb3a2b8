"""``novaplan bench core``: the grounding stages on one rendered rollout, with same-run references.

Every number is a median over ``repeats`` runs on this machine. References are
measured in the same run on the same data: scikit-learn's ``RANSACRegressor``
(same iterations and threshold) for the depth fit, and a per-frame
``scipy.spatial.transform.Rotation.align_vectors`` Kabsch for the rigid fits.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from novaplan_core.bench.machine import machine_record
from novaplan_core.bench.timing import median_seconds
from novaplan_core.config import NovaPlanConfig
from novaplan_core.geometry.kabsch import kabsch
from novaplan_core.grasping.proposer import AntipodalGraspProposer
from novaplan_core.grasping.selection import select_grasp
from novaplan_core.grasping.synthetic import benchmark_inputs
from novaplan_core.perception.depth_calibration import calibrate_depth, calibration_mask
from novaplan_core.perception.hand_flow import HandTrack, calibrate_hand_flow
from novaplan_core.perception.object_flow import object_flow
from novaplan_core.perception.rollout_analysis import RolloutAnalysis
from novaplan_core.perception.scene_state import perceive_blocks
from novaplan_core.perception.segmentation import masks_video
from novaplan_core.planning.grasp_choice import choose_grasp
from novaplan_core.planning.grounding import ground_object_flow
from novaplan_core.planning.images import flow_image
from novaplan_core.robot.kinematics import Fr3Kinematics
from novaplan_core.robot.trajectory import plan_joint_trajectory
from novaplan_core.sim.hand_estimator import SimHandEstimator
from novaplan_core.sim.video_model import FlawRates, SimVideoModel
from novaplan_core.sim.world import SimWorld
from novaplan_core.types import Proposal

TARGETS = {"grounding_total_s": 1.0, "ransac_speedup_vs_sklearn": 5.0, "grasp_selection_s": 0.2}
"""The issue's targets on a 2-core machine."""


def _sklearn_ransac(x: np.ndarray, y: np.ndarray, iterations: int, threshold: float):
    """scikit-learn's RANSACRegressor made to run all ``iterations`` trials, as ours does.

    Its adaptive stop cannot be switched off by parameters (with stop_probability=1 it
    still stops after one trial when nearly every pixel is an inlier), so the trial
    budget function is replaced for the duration of the fit.
    """
    from sklearn.linear_model import LinearRegression, RANSACRegressor, _ransac

    original = _ransac._dynamic_max_trials
    _ransac._dynamic_max_trials = lambda *args, **kwargs: float("inf")
    try:
        reg = RANSACRegressor(
            LinearRegression(), min_samples=2, residual_threshold=threshold, max_trials=iterations,
            stop_probability=1.0, random_state=0,
        )
        reg.fit(x[:, None], y)
    finally:
        _ransac._dynamic_max_trials = original
    return reg


def run_core_benchmark(repeats: int = 5, seed: int = 0, progress: Callable[[str], None] | None = None) -> dict:
    """Time each grounding stage and its reference; returns the JSON-ready result."""
    say = progress or (lambda _m: None)
    machine = machine_record()
    cfg = NovaPlanConfig()
    world = SimWorld(seed)
    video = SimVideoModel(world, FlawRates.none())
    obs = world.observe()
    proposal = Proposal(
        action="Reach to the blue block, grasp it from the top, lift it, move it above the red block, "
               "center it, and lower until seated.",
        track_object="blue block", target_object="red block",
    )
    say("rendering one 41-frame rollout")
    r = video.generate(world.copy_data(), proposal, seed=seed)
    K = obs.intrinsics
    out: dict = {"machine": machine, "repeats": repeats, "seed": seed, "image": [K.width, K.height], "frames": len(r.frames)}
    medians: dict[str, float] = {}
    refs: dict[str, float] = {}

    say("depth calibration")
    medians["depth_calibration"], cal = median_seconds(lambda: calibrate_depth(r.depth[0], obs.depth, cfg.depth), repeats)
    mask = calibration_mask(r.depth[0], obs.depth, cfg.depth)
    x = r.depth[0][mask].astype(np.float64)
    y = obs.depth[mask].astype(np.float64)
    say("reference: scikit-learn RANSACRegressor")
    refs["sklearn_ransac"], reg = median_seconds(
        lambda: _sklearn_ransac(x, y, cfg.depth.ransac_iterations, cfg.depth.inlier_threshold_m), repeats, warmup=0,
    )
    ours_inl = np.abs(cal.s * x + cal.t - y) < cfg.depth.inlier_threshold_m
    ref_inl = reg.inlier_mask_
    out["depth_fit"] = {
        "ours": {"s": cal.s, "t": cal.t, "inliers": int(ours_inl.sum())},
        "sklearn": {"s": float(reg.estimator_.coef_[0]), "t": float(reg.estimator_.intercept_),
                    "inliers": int(ref_inl.sum()), "trials": int(reg.n_trials_)},
        "inlier_sets_equal": bool(np.array_equal(ours_inl, ref_inl)),
        "inlier_agreement": float((ours_inl == ref_inl).mean()),
        "pixels": int(mask.sum()),
    }

    depth = cal.apply(r.depth)
    say("segmentation + object flow")
    medians["segmentation"], masks = median_seconds(lambda: masks_video(r.frames, proposal.track_object), repeats)
    medians["object_flow"], flow = median_seconds(lambda: object_flow(r.frames, depth, masks, K, cfg.object_flow), repeats)

    pairs = [(flow.points[t - 1, flow.visible[t - 1] & flow.visible[t]], flow.points[t, flow.visible[t - 1] & flow.visible[t]])
             for t in range(1, len(flow.points))]
    pairs = [(a, b) for a, b in pairs if len(a) >= 3]

    def ours_kabsch() -> None:
        for a, b in pairs:
            kabsch(a, b)

    def scipy_kabsch() -> None:
        from scipy.spatial.transform import Rotation

        for a, b in pairs:
            ca, cb = a.mean(axis=0), b.mean(axis=0)
            rot, _ = Rotation.align_vectors(b - cb, a - ca)
            rot.as_matrix()

    say("Kabsch per frame pair vs scipy align_vectors")
    medians["kabsch_per_frame_pairs"], _ = median_seconds(ours_kabsch, repeats)
    refs["scipy_align_vectors"], _ = median_seconds(scipy_kabsch, repeats)

    say("grasp selection (5000 candidates, 20k scene points)")
    obj_pts, scene_pts, contacts = benchmark_inputs(seed)
    grasps = AntipodalGraspProposer.from_config(cfg.grasp).propose(obj_pts, num_candidates=cfg.grasp.num_candidates)
    medians["grasp_proposal"], _ = median_seconds(
        lambda: AntipodalGraspProposer.from_config(cfg.grasp).propose(obj_pts, num_candidates=cfg.grasp.num_candidates),
        repeats)
    medians["grasp_selection"], _ = median_seconds(
        lambda: select_grasp(grasps, obj_pts, scene_pts, cfg.grasp, contact_points=contacts), repeats)
    out["grasp_inputs"] = {"candidates": len(grasps), "object_points": len(obj_pts), "scene_points": len(scene_pts)}

    say("hand calibration (simulated HaMeR-like hand, wrong scale and drift)")
    hands = SimHandEstimator().estimate(r, obs.T_world_cam, seed=seed)
    track = HandTrack(joints=np.nan_to_num(hands.joints), valid=hands.valid)
    medians["hand_calibration"], hand = median_seconds(
        lambda: calibrate_hand_flow(track, masks, depth, K, cfg.hand), repeats)
    out["hand_calibration"] = {"valid": hand.valid, "contact_finger": hand.contact_finger,
                               "s_start": hand.s_start, "s_true": float(1.0 / hands.scale_truth[hand.t_start])
                               if hand.valid and hands.scale_truth is not None else None}

    kin = Fr3Kinematics(world.model)
    blocks = perceive_blocks(obs)

    def grounding_total():
        c = calibrate_depth(r.depth[0], obs.depth, cfg.depth)
        d = c.apply(r.depth)
        m = masks_video(r.frames, proposal.track_object)
        f = object_flow(r.frames, d, m, K, cfg.object_flow)
        a = RolloutAnalysis(rollout_id=0, calibration=c, depth_metric=d, masks=m, flow=f,
                            flow_image=flow_image(r.frames[0], f.tracks))
        choice = choose_grasp(obs, blocks["blue"], cfg, kin, x_ref=kin.fk(obs.q)[:3, 0])
        g = ground_object_flow(a, obs, blocks["blue"], cfg, choice.grasp, support=blocks.get("red"))
        return plan_joint_trajectory(kin, g.Ts_world_tcp, g.gripper, obs.q, cfg.motion)

    say("grounding total (one rollout: depth, masks, object flow, 5000 grasps + selection, EE path, IK)")
    medians["grounding_total"], traj = median_seconds(grounding_total, repeats)
    out["trajectory_samples"] = int(len(traj.times))

    out["median_s"] = {k: round(v, 5) for k, v in medians.items()}
    out["reference"] = {k: round(v, 5) for k, v in refs.items()}
    out["ratios"] = {
        "sklearn_ransac_over_ours": round(refs["sklearn_ransac"] / medians["depth_calibration"], 2),
        "scipy_align_vectors_over_ours_kabsch": round(refs["scipy_align_vectors"] / medians["kabsch_per_frame_pairs"], 2),
    }
    out["targets"] = TARGETS
    out["targets_met"] = {
        "grounding_total_s": medians["grounding_total"] <= TARGETS["grounding_total_s"],
        "ransac_speedup_vs_sklearn": out["ratios"]["sklearn_ransac_over_ours"] >= TARGETS["ransac_speedup_vs_sklearn"]
        and out["depth_fit"]["inlier_agreement"] > 0.999,
        "grasp_selection_s": medians["grasp_selection"] <= TARGETS["grasp_selection_s"],
    }
    return out
