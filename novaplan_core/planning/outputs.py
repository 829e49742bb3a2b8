"""NovaPlan-format execution outputs (contract section 5), written next to ours."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from novaplan_core.atomic import atomic_save_npy, atomic_save_npz, atomic_write_json
from novaplan_core.planning.grounding import GroundedMotion

TRANSFORM_CONVENTION = (
    "delta[t] = T[t] @ inv(T[t-1]), left-multiplying, camera frame, metres; entry 0 identity; "
    "base-frame delta = T_base_camera @ delta @ T_camera_base"
)


def write_execution_step(out_dir: Path, grounded: GroundedMotion, T_world_cam: np.ndarray) -> Path:
    """Write relative_ee_transforms.npy, relative_ee_frame_indices.npy, execution_step.npz/.json."""
    out_dir.mkdir(parents=True, exist_ok=True)
    rel = grounded.relative_ee_transforms.astype(np.float64)
    idx = grounded.frame_indices.astype(np.int64)
    atomic_save_npy(out_dir / "relative_ee_transforms.npy", rel)
    atomic_save_npy(out_dir / "relative_ee_frame_indices.npy", idx)
    atomic_save_npz(
        out_dir / "execution_step.npz", relative_ee_transforms=rel, relative_ee_frame_indices=idx,
        selected_flow=np.array(grounded.flow_source), object_motion_transforms=grounded.Ts_motion_cam,
        object_motion_relative_transforms=rel,
    )
    atomic_save_npy(out_dir / "ee_trajectory_world.npy", grounded.Ts_world_tcp)
    is_hand = grounded.flow_source == "hand"
    if is_hand:  # the hand pose track the gripper follows, relative to the motion onset
        atomic_save_npz(out_dir / "hand_poses.npz", T_camera_from_hand=grounded.Ts_motion_cam, frame_indices=idx)
    obj = grounded.switch_record["object_flow"]
    gaps = np.diff(idx).tolist()
    record = {
        "selected_flow": grounded.flow_source,
        "num_relative_transforms": int(len(rel)),
        "relative_transform_shape": list(rel.shape),
        "frame_indices": idx.tolist(),
        "frame_gaps": gaps,
        "transform_convention": TRANSFORM_CONVENTION,
        "flow_switch": grounded.switch_record,
        "has_hand_poses": is_hand,
        "artifact_paths": {"hand_poses": "hand_poses.npz"} if is_hand else {},
        "object_motion": {
            "valid": obj["valid"],
            "num_frames": int(len(obj["rotation_degrees"]) + 1),
            "has_relative_transforms": True,
            "methods": None,
            "valid_point_counts": obj["valid_point_counts"],
            "inlier_ratios": obj["inlier_ratios"],
            "rmse_by_step": [None if not np.isfinite(x) else x for x in obj["rmse_by_step"]],
            "failed_frames": obj["failed_steps"],
        },
        "metadata": {
            "pipeline": "flow_only",
            "paper_rule": "switch to hand flow when any adjacent-pair rotation exceeds theta_max",
            "flow_switch_theta_deg": obj["flow_switch_theta_deg"],
            "min_visible_points": 6,
            "visibility_threshold": 0.5,
            "object_motion_estimator": "adjacent_ransac_kabsch",
            "object_motion_temporal_smoothing": False,
            "flow_source": grounded.flow_source,
            "coordinate_frame": "metric_camera",
            "translation_units": "meters",
            "source_frame_indices": idx.tolist(),
            "source_frame_gaps": gaps,
            "T_world_camera": T_world_cam.tolist(),
        },
    }
    atomic_write_json(out_dir / "execution_step.json", record)
    return out_dir
