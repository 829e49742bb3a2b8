"""Loop stage: ground the chosen rollout (flow switch, hand flow, grasp) and plan a validated motion."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from novaplan_core.atomic import atomic_save_npy, atomic_save_npz, atomic_write_bytes
from novaplan_core.backends.media import encode_mp4
from novaplan_core.errors import (
    IKError,
    PerceptionError,
    TrackingError,
)
from novaplan_core.geometry.rotations import rot_z
from novaplan_core.perception.can import can_attachment_points, is_can, perceive_track_object
from novaplan_core.perception.fmb import FLAT_SPREAD_M, PerceivedPart, perceive_part
from novaplan_core.perception.hand_flow import HandFlowResult, HandTrack, calibrate_hand_flow
from novaplan_core.perception.hand_frames import hand_track_from_frames
from novaplan_core.perception.pointcloud import depth_to_points, transform_points
from novaplan_core.perception.props import PerceivedReceptacle, perceive_receptacle, receptacle_kind
from novaplan_core.perception.receptacle_map import ReceptacleMap
from novaplan_core.perception.rollout_analysis import RolloutAnalysis, analyze_rollout
from novaplan_core.perception.scene_state import PerceivedObject, perceive_blocks
from novaplan_core.perception.segmentation import colour_of
from novaplan_core.planning import decisions
from novaplan_core.planning.assembly_plan import AssemblyPlan
from novaplan_core.planning.grasp_choice import GraspChoice, choose_grasp, operator_grasp
from novaplan_core.planning.grounding import GroundedMotion, ground_object_flow, half_turned
from novaplan_core.planning.hand_grounding import contact_points_world, ground_hand_flow, motion_onset
from novaplan_core.planning.loop_base import LoopBase
from novaplan_core.planning.outputs import write_execution_step
from novaplan_core.planning.part_seating import PartPlace
from novaplan_core.planning.poke_grounding import ground_poke
from novaplan_core.planning.switching import flow_switch_record, object_flow_evaluation
from novaplan_core.recording_artifacts import write_grounding
from novaplan_core.robot.collision_model import CollisionModel, PerceivedCollisionModel, RobotGeometry
from novaplan_core.robot.safety import SafetyReport, check_motion
from novaplan_core.robot.trajectory import JointTrajectory, plan_joint_trajectory
from novaplan_core.robot_model.fr3 import HOME_QPOS
from novaplan_core.supervisor import Decision
from novaplan_core.types import Observation, Proposal, Rollout


def _support(obs: Observation, blocks: dict[str, PerceivedObject], target: str | None,
             receptacles: ReceptacleMap | None = None) -> tuple[PerceivedObject | None, PerceivedReceptacle | None]:
    """What the carried object is set on: the named block, or a container's / slot's floor; and the
    receptacle itself (its remembered pose from ``receptacles`` while a block covers it)."""
    if not target:
        return None, None
    if receptacle_kind(target) is None:
        return blocks.get(colour_of(target)), None
    rec = receptacles.see(obs, target, blocks) if receptacles is not None else perceive_receptacle(obs, target)
    if rec is None:
        raise PerceptionError(f"the {target} is not visible in the live observation")
    floor = rec.points[rec.points[:, 2] < rec.floor_z + 0.005]
    return PerceivedObject(name=target, centroid=rec.centre, top_z=rec.floor_z, num_pixels=len(rec.points),
                           points=floor if len(floor) else rec.points), rec



WRIST_CENTRE_TURN_RAD = np.radians(60.0)
"""A carry that turns the object by at least this about the vertical picks its grasp yaw so the wrist
(joint 7) is mid-range halfway through the turn, not at the grasp (a U turned back 180 deg would
otherwise run the wrist into its limit), radians."""


def _carry_turn_rad(Ts_motion: np.ndarray, T_world_cam: np.ndarray) -> float:
    """Net turn of the object's tracked motion about the world vertical, following it frame by frame
    (a half turn keeps its sign), radians."""
    R_wc = T_world_cam[:3, :3]
    Rs = [R_wc @ M[:3, :3] @ R_wc.T for M in Ts_motion if np.all(np.isfinite(M))]
    yaws = [float(np.arctan2(R[1, 0], R[0, 0])) for R in Rs]
    return float(np.unwrap(yaws)[-1] - yaws[0]) if len(yaws) >= 2 else 0.0


def _part_seat(obs: Observation, proposal: Proposal, assembly: AssemblyPlan | None
               ) -> tuple[PerceivedPart, PartPlace] | None:
    """The kit part a step carries (perceived now) and where the assembly puts it, or None.

    Only the offline planner's assembly branch knows a part's place; with another planner the
    flow's end is executed as imagined.
    """
    if assembly is None:
        return None
    step = assembly.step_of(proposal)
    place = assembly.place_for(obs, proposal) if step is not None else None
    if step is None or place is None:
        return None
    part = perceive_part(obs, step.shape, step.colour)
    # a tilted part's perceived pose is only its top's (a U seen as a strip of top has neither its centre
    # nor its turn): its carry is executed as imagined
    return None if part is None or part.tilt_spread_m >= FLAT_SPREAD_M or part.yaw_ambiguous else (part, place)


class GroundingStage(LoopBase):
    """``_ground`` / ``_hand_flow`` / ``_review_grasp`` / ``_plan_motion`` / ``_write_selected`` of ``EpisodeRunner``."""

    def _ground(self, step: int, obs: Observation, proposal: Proposal, chosen: Rollout) -> tuple[RolloutAnalysis, GroundedMotion]:
        """Re-ground: imagine the chosen rollout again from the live observation, then ground it."""
        t0 = time.perf_counter()
        live = self.imaginer.imagine(
            obs, self.world.copy_data(), proposal, chosen.seed, num_frames=self.cfg.planner.num_frames,
            fps=self.cfg.planner.fps, rollout_id=chosen.rollout_id,
        )
        self._stage_s["regenerate_s"] = time.perf_counter() - t0
        analysis = analyze_rollout(live, obs, self.cfg, segmenter=self.segmenter)
        self._write_selected(step, live, analysis)
        blocks = perceive_blocks(obs)
        target = perceive_track_object(obs, proposal.track_object, blocks)
        if target is None:
            raise PerceptionError(f"the {proposal.track_object} is not visible in the live observation")
        # by the step's name ("purple U-shaped part", not the colour blob's "purple block"): grasping
        # knows a kit part by its name
        target = dataclasses.replace(target, name=proposal.track_object)
        support, seat = _support(obs, blocks, proposal.target_object, self.planner.receptacles)
        attached = None  # a can's spout is another colour: still the can, no obstacle where the can stood
        if is_can(proposal.track_object):
            cfg_s = self.cfg.safety
            attached = can_attachment_points(obs, proposal.track_object, cfg_s.table_top_z_m + cfg_s.table_band_m)
        # what the motion's collision world is built from
        self._safety_perception = (obs, target, support, seat, attached)
        theta = self.cfg.switch.theta_max_deg
        evaluation = object_flow_evaluation(analysis.flow, theta, self.cfg.switch.min_rotation_points)
        hand: HandFlowResult | None = None
        track: HandTrack | None = None
        simulated_hand = live.sidecar is not None and live.sidecar.get("hand_joints_world") is not None
        poke = proposal.mode == "non_prehensile"
        if poke and not (simulated_hand or self.hand_backend is not None):
            raise TrackingError("a push is grounded through hand flow, and no hand estimator is available")
        hand_possible = simulated_hand or self.hand_backend is not None
        if poke or ((evaluation["should_switch_to_hand"] or not evaluation["valid"]) and hand_possible):
            track, hand = self._hand_flow(live, obs, analysis, proposal, chosen.seed)
        record = flow_switch_record(analysis.flow, theta, hand.record() if hand is not None else None,
                                    min_rotation_points=self.cfg.switch.min_rotation_points)
        if not poke:  # the operator may override the switch (a push is hand flow by definition)
            d = self._decide(decisions.flow_request(step, chosen.rollout_id, record, hand_possible=hand_possible))
            if d.action == "force_hand":
                if hand is None:
                    track, hand = self._hand_flow(live, obs, analysis, proposal, chosen.seed)
                if not hand.valid:
                    raise TrackingError(f"rollout {chosen.rollout_id}: hand flow was forced but is rejected: "
                                        f"{hand.rejection_reason}")
                record = {**record, "hand_flow": hand.record(), "selected_flow": "hand", "selected_is_hand": True,
                          "selected_is_object": False, "forced_by_operator": True,
                          "reason": f"operator forced hand flow ({d.note or 'no note'})"}
            elif d.action == "force_object":
                record = {**record, "selected_flow": "object", "selected_is_hand": False, "selected_is_object": True,
                          "forced_by_operator": True, "reason": f"operator forced object flow ({d.note or 'no note'})"}
        if poke:  # non-prehensile mode: the pushing fingertip is the motion, whatever the object flow says
            if hand is None or not hand.valid:
                why = hand.rejection_reason if hand is not None else "no hand estimate"
                raise TrackingError(f"push rollout {chosen.rollout_id}: hand flow rejected: {why}")
            record = {**record, "selected_flow": "hand", "selected_is_hand": True, "selected_is_object": False,
                      "reason": "non-prehensile recovery: the contact finger's calibrated path is the push"}
        selected = record["selected_flow"]
        self.log.event("flow_switch", step, rollout_id=chosen.rollout_id, **record)
        if selected == "none":
            raise TrackingError(f"no usable flow for rollout {chosen.rollout_id}: {record['reason']}"
                                + (f"; hand flow: {hand.rejection_reason}" if hand is not None else ""))
        # Prefer the grasp yaw that leaves the wrist (joint 7) mid-range, away from its limits.
        q_mid = obs.q.copy()
        q_mid[6] = 0.5 * (self.kin.lower[6] + self.kin.upper[6])
        x_ref = self.kin.fk(q_mid)[:3, 0]
        park = self.kin.fk(HOME_QPOS)
        if poke and hand is not None:  # (a push without valid hand flow was refused above)
            shift = None
            c0 = analysis.object_surface_centroid(0, obs.T_world_cam, obs.intrinsics)
            c1 = analysis.object_surface_centroid(len(analysis.masks) - 1, obs.T_world_cam, obs.intrinsics)
            # the object's own shift over the video (its visible surface at rest, before and after) is a
            # steadier push length than the fingertip's travel, which runs on after the contact ends
            if c0 is not None and c1 is not None:
                shift = c1 - c0
            grounded = ground_poke(hand, obs, target, self.cfg, record, T_world_park=park, x_ref=x_ref,
                                   object_shift=shift)
            self.log.write_image(step, "flow.png", analysis.flow_image)
            self._emit("grounded", step,
                       {"flow_source": "hand", "mode": "non_prehensile", "flow_switch": record,
                        "hand_flow": hand.record(), "depth_calibration": analysis.calibration.__dict__},
                       flow_image=analysis.flow_image, Ts_world_tcp=grounded.Ts_world_tcp, hand_flow=hand,
                       hand_track=track, analysis=analysis)
            return analysis, grounded
        use = hand if selected == "hand" else None
        contact = contact_points_world(use, obs.T_world_cam, motion_onset(analysis, use)) if use is not None else None
        turn = _carry_turn_rad(analysis.flow.Ts_motion, obs.T_world_cam) if use is None and analysis.flow.valid else 0.0
        if abs(turn) >= WRIST_CENTRE_TURN_RAD:  # the wrist turns with the object: mid-range halfway through
            x_ref = rot_z(-0.5 * turn) @ x_ref
        choice = choose_grasp(obs, target, self.cfg, self.kin, x_ref=x_ref, contact_points=contact,
                              seed=chosen.seed, proposer=self.grasp_proposer)
        choice = self._review_grasp(step, choice, x_ref, contact)
        part_seat = _part_seat(obs, proposal, self.planner.assembly)
        if use is not None:
            grounded = ground_hand_flow(analysis, use, obs, target, self.cfg, choice.grasp, record,
                                        T_world_park=park, support=support, seat=seat, part_seat=part_seat)
        else:
            grounded = ground_object_flow(analysis, obs, target, self.cfg, choice.grasp, T_world_park=park,
                                          support=support, switch_record=record, seat=seat, part_seat=part_seat)
        self.log.event("grasp", step, method=choice.method, index=choice.index, T_world_tcp=choice.grasp.T_world_tcp,
                       width_m=choice.grasp.width_m, score=choice.grasp.confidence,
                       filters=choice.selection.counts if choice.selection is not None else None)
        write_grounding(self.log.step_dir(step), analysis, choice, hand, track)
        self.log.write_image(step, "flow.png", analysis.flow_image)
        pts, uv = depth_to_points(obs.depth, obs.intrinsics, stride=3)
        self._emit(
            "grounded", step,
            {"flow_source": grounded.flow_source, "flow_switch": grounded.switch_record,
             "hand_flow": hand.record() if hand is not None else None,
             "depth_calibration": analysis.calibration.__dict__, "object_motion": analysis.flow.record(),
             "grasp_T_world_tcp": grounded.grasp.T_world_tcp, "part_seat": grounded.part_seat},
            flow_image=analysis.flow_image, Ts_world_tcp=grounded.Ts_world_tcp,
            points_world=transform_points(obs.T_world_cam, pts), colors=obs.rgb[uv[:, 1], uv[:, 0]],
            hand_flow=hand, hand_track=track, grasp_choice=choice, analysis=analysis,
        )
        return analysis, grounded

    def _hand_flow(self, live: Rollout, obs: Observation, analysis: RolloutAnalysis, proposal: Proposal,
                   seed: int) -> tuple[HandTrack, HandFlowResult]:
        """Hand estimate of the live rollout (service or simulated estimator), calibrated (dual anchor)."""
        poke = proposal.mode == "non_prehensile"
        if self.hand_backend is not None:
            track = hand_track_from_frames(self.hand_backend.estimate(live.frames, obs.intrinsics), len(live.frames))
        else:
            est = self.hand_estimator.estimate(live, obs.T_world_cam, seed=seed)
            track = HandTrack(joints=np.nan_to_num(est.joints), valid=est.valid)
        hand = calibrate_hand_flow(track, analysis.masks, analysis.depth_metric, obs.intrinsics, self.cfg.hand,
                                   mode="non_prehensile" if poke else "grasp",
                                   contact_finger=proposal.contact_finger if poke else None)
        return track, hand

    def _review_grasp(self, step: int, choice: GraspChoice, x_ref: np.ndarray,
                      contact: np.ndarray | None) -> GraspChoice:
        """Show the candidates (coloured by score, filtered ones marked) and let the operator pick one."""
        self._emit("grasps_proposed", step, None, grasp_choice=choice, contact_points=contact)

        def check(d: Decision) -> None:
            operator_grasp(choice, decisions.picked_grasp_index(d), x_ref)

        d = self._decide(decisions.grasp_request(step, choice, check))
        if d.action == "pick":
            return operator_grasp(choice, decisions.picked_grasp_index(d), x_ref)
        return choice

    def _plan_motion(self, step: int, obs: Observation, proposal: Proposal, grounded: GroundedMotion) -> tuple[JointTrajectory, SafetyReport]:
        # Straight Cartesian segments first. The two free-space ends can cross an IK branch flip from a
        # turned wrist: then the approach from the current pose to the first waypoint, and the retreat
        # to park, go in joint space instead (the safety check below covers the swept arm). A carry the
        # grasp's yaw cannot follow (a joint limit, a branch flip mid-carry) is planned again with the
        # jaws a half turn about their approach: the same object path, the wrist turning the other way.
        variants: list[tuple[bool, np.ndarray | None]] = [(False, None), (True, None)]
        if grounded.labels[-1] == "park":
            variants += [(False, HOME_QPOS), (True, HOME_QPOS)]
        motions = [("grasp", grounded)]
        if proposal.mode != "non_prehensile":  # a push's contact finger is not interchangeable
            motions.append(("half-turned grasp", half_turned(grounded)))
        errors: list[str] = []
        planned: tuple[JointTrajectory, GroundedMotion] | None = None
        for jaws, motion in motions:
            for approach_joint, q_last in variants:
                try:
                    planned = (plan_joint_trajectory(self.kin, motion.Ts_world_tcp, motion.gripper, obs.q,
                                                     self.cfg.motion, q_last=q_last,
                                                     approach_in_joint_space=approach_joint), motion)
                    break
                except IKError as e:
                    how = (f"{jaws}, {'joint-space' if approach_joint else 'straight'} approach"
                           + (", joint-space retreat to park" if q_last is not None else ""))
                    errors.append(f"{how}: {e}")
            if planned is not None:
                break
        if planned is None:  # every variant's reason: the straight plan's alone hides why the others failed
            raise IKError(f"no motion plan for the {len(errors)} variants tried; " + "; ".join(errors))
        traj, used = planned
        if used is not grounded:
            self.log.event("grasp_half_turned", step, T_world_tcp=used.grasp.T_world_tcp,
                           reason="; ".join(errors))
        report = check_motion(self.kin, traj, self.cfg.motion, self.cfg.safety,
                              self._collision_model(obs, proposal, used))
        sd = self.log.step_dir(step)
        atomic_save_npz(sd / "trajectory.npz", times=traj.times, q=traj.q, qd=traj.qd, gripper=traj.gripper,
                 Ts_world_tcp=traj.Ts_world_tcp, waypoints_world_tcp=used.Ts_world_tcp)
        write_execution_step(sd / "execution_step", used, obs.T_world_cam)
        self._emit("trajectory_planned", step,
                   {"duration_s": traj.duration, "safety": {"ok": report.ok, "violations": list(report.violations)}},
                   traj=traj, safety=report)
        return traj, report

    def _collision_model(self, obs: Observation, proposal: Proposal, grounded: GroundedMotion) -> CollisionModel:
        """The safety check's world, from perception only: the static cell (config), the observation's
        points without the grasped object (nor a can's spout), the support's points apart, and the grasped
        object's points carried with the grasp (not for a push, nor for a drawer, which its slide guides)."""
        seen = getattr(self, "_safety_perception", None)
        if seen is None or seen[0] is not obs:
            raise PerceptionError("the motion's collision world needs the grounding's perception of this observation")
        _, target, support, seat, attached = seen
        if getattr(self, "_robot_geometry", None) is None:
            self._robot_geometry = RobotGeometry(self.world.scene.model)  # the robot's own model, not the cell's
        pts_cam, _ = depth_to_points(obs.depth, obs.intrinsics, stride=self.cfg.safety.cloud_stride_px)
        support_pts = seat.points if seat is not None else (support.points if support is not None else None)
        carried = proposal.mode != "non_prehensile" and "drawer" not in proposal.track_object.lower().split()
        release = grounded.Ts_world_tcp[grounded.labels.index("release")] if "release" in grounded.labels else None
        return PerceivedCollisionModel.from_observation(
            self._robot_geometry, self.cfg.safety, transform_points(obs.T_world_cam, pts_cam), obs.q, obs.gripper,
            grasped_points=target.points, support_points=support_pts,
            T_world_tcp_grasp=grounded.grasp.T_world_tcp if carried else None,
            T_world_tcp_release=release if carried else None, attached_points=attached,
        )

    def _write_selected(self, step: int, rollout: Rollout, analysis: RolloutAnalysis) -> None:
        """NovaPlan's ``step_NNN/selected_rollout/``: the executed rollout's video, end frame and depth."""
        out = self.log.step_dir(step) / "selected_rollout"
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(out / f"rgb_video_{rollout.fps}fps.mp4", encode_mp4(rollout.frames, fps=rollout.fps))
        self.log.write_image(step, "selected_rollout/end_frame_rgb.png", rollout.frames[-1])
        atomic_save_npy(out / "end_frame_depth_m.npy", analysis.depth_metric[-1].astype(np.float32))
        self.log.write_json(out / "rollout.json", {
            "rollout_id": rollout.rollout_id, "seed": rollout.seed, "backend": rollout.backend, "fps": rollout.fps,
            "num_frames": int(len(rollout.frames)), "proposal": rollout.proposal.record(),
            "depth_calibration": analysis.calibration.__dict__})

