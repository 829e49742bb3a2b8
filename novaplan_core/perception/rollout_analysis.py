"""Everything measured on one generated video: metric depth, masks, object flow, flow image."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from novaplan_core.backends.protocols import Segmenter
from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import PerceptionError
from novaplan_core.perception.depth_calibration import DepthCalibration, calibrate_depth
from novaplan_core.perception.object_flow import ObjectFlow, object_flow
from novaplan_core.perception.pointcloud import depth_to_points, transform_points
from novaplan_core.perception.segmentation import masks_video
from novaplan_core.planning.images import flow_image
from novaplan_core.types import Observation, Rollout


@dataclass(frozen=True)
class RolloutAnalysis:
    """Measurements of one rollout, all from its pixels and the frame-0 sensor depth."""

    rollout_id: int
    calibration: DepthCalibration
    depth_metric: np.ndarray
    """(T, H, W) float32 calibrated depth, metres."""
    masks: np.ndarray
    """(T, H, W) bool masks of the tracked object."""
    flow: ObjectFlow
    flow_image: np.ndarray
    """(H, W, 3) uint8 tracks over the first frame."""

    def object_points(self, t: int, T_world_cam: np.ndarray, intrinsics, erode_px: int = 0) -> np.ndarray | None:
        """(N, 3) visible surface points of the tracked object at frame t, world frame, silhouette strays dropped.

        Args:
            erode_px: first shrink the mask by this many pixels: generated depth is smeared
                across silhouettes, which dominate a mostly hidden object's few pixels.
        """
        mask = self.masks[t]
        if erode_px > 0:
            k = np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8)
            mask = cv2.erode(mask.astype(np.uint8), k) > 0
        pts, _ = depth_to_points(self.depth_metric[t], intrinsics, mask=mask)
        if len(pts) < 20:
            return None
        pts = transform_points(T_world_cam, pts)
        med = np.median(pts, axis=0)
        return pts[np.linalg.norm(pts - med, axis=1) < 0.06]

    def object_top_z(self, t: int, T_world_cam: np.ndarray, intrinsics) -> float | None:
        """Height of the tracked object's top at frame t (90th percentile of its visible points), or None."""
        pts = self.object_points(t, T_world_cam, intrinsics)
        return None if pts is None else float(np.percentile(pts[:, 2], 90))

    def object_surface_centroid(self, t: int, T_world_cam: np.ndarray, intrinsics, erode_px: int = 0) -> np.ndarray | None:
        """Mean visible surface point of the tracked object at frame t, world frame (or None); see ``object_points``."""
        pts = self.object_points(t, T_world_cam, intrinsics, erode_px)
        return None if pts is None else pts.mean(axis=0)


def analyze_rollout(rollout: Rollout, obs: Observation, cfg: NovaPlanConfig, *,
                    segmenter: Segmenter | None = None) -> RolloutAnalysis:
    """Calibrate depth against ``obs`` and track the proposal's object through the video.

    Args:
        segmenter: masks the tracked object in every frame (``--segmenter``); None is the palette.
    """
    cal = calibrate_depth(rollout.depth[0], obs.depth, cfg.depth)
    depth = cal.apply(rollout.depth)
    if segmenter is None:
        masks = masks_video(rollout.frames, rollout.proposal.track_object)
    else:
        masks = segmenter.masks(rollout.frames, rollout.proposal.track_object)
        if masks.shape != rollout.frames.shape[:3] or masks.dtype != np.bool_:
            raise PerceptionError(f"segmenter {segmenter.name!r} returned {masks.shape} {masks.dtype} masks; "
                                  f"expected {rollout.frames.shape[:3]} bool")
    flow = object_flow(rollout.frames, depth, masks, obs.intrinsics, cfg.object_flow)
    return RolloutAnalysis(
        rollout_id=rollout.rollout_id, calibration=cal, depth_metric=depth, masks=masks, flow=flow,
        flow_image=flow_image(rollout.frames[0], flow.tracks),
    )
