"""Every tunable number of the pipeline, with the paper's defaults, in one place.

Each field says what it is and its unit. Library code takes these dataclasses as
plain arguments; the CLI builds them (and may override fields). Validation raises
``ConfigError`` naming the bad value and what is allowed.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from novaplan_core.errors import ConfigError


def _check_range(name: str, value: float, lo: float, hi: float) -> None:
    if not (lo <= value <= hi):
        raise ConfigError(f"{name}={value!r} is out of range; allowed: [{lo}, {hi}]")


@dataclass(frozen=True)
class DepthCalibrationConfig:
    """Affine calibration of generated depth against the frame-0 sensor depth."""

    ransac_iterations: int = 1000
    """RANSAC iterations for (s, t) in D_metric = s * D_gen + t."""
    inlier_threshold_m: float = 0.15
    """tau: absolute residual below which a pixel is an inlier, metres."""
    valid_depth_min_m: float = 0.3
    """Sensor depths below this are ignored, metres (the D455 minimum range is ~0.4 m)."""
    valid_depth_max_m: float = 6.0
    """Sensor depths above this are ignored, metres."""
    min_region_size_px: int = 50
    """Connected components of the valid mask smaller than this are 'pepper noise', pixels."""
    min_calib_pixels: int = 500
    """Fewer valid pixels than this after filtering is a CalibrationError."""
    seed: int = 0
    """RNG seed for the RANSAC samples."""

    def __post_init__(self) -> None:
        if self.ransac_iterations < 1:
            raise ConfigError(f"ransac_iterations={self.ransac_iterations} must be >= 1")
        _check_range("inlier_threshold_m", self.inlier_threshold_m, 1e-6, 10.0)
        if not self.valid_depth_min_m < self.valid_depth_max_m:
            raise ConfigError(
                f"valid_depth_min_m={self.valid_depth_min_m} must be below "
                f"valid_depth_max_m={self.valid_depth_max_m}"
            )


@dataclass(frozen=True)
class ObjectFlowConfig:
    """2D tracking, 3D lifting and per-frame-pair rigid fitting of the target object."""

    num_keypoints: int = 512
    """K: keypoints sampled in the first-frame object mask."""
    lk_window_px: int = 15
    """Lucas-Kanade window side, pixels."""
    lk_pyramid_levels: int = 3
    """Pyramid levels for Lucas-Kanade."""
    fb_max_error_px: float = 1.0
    """Forward-backward consistency: a track point is visible if it returns within this, pixels."""
    change_threshold: int = 12
    """Grey-level change between frames that marks a pixel as moving, 0-255."""
    max_foreign_share: float = 0.2
    """A point is dropped when more than this share of its LK window is other moving content."""
    kabsch_ransac_iterations: int = 1000
    """RANSAC iterations over minimal 3-point subsets per frame pair."""
    kabsch_inlier_threshold_m: float = 0.01
    """Point residual below which a point is a Kabsch inlier, metres (the reference uses 0.02 m; our blocks are 5 cm)."""
    reacquire_depth_tol_m: float = 0.01
    """A lost point is re-acquired where its predicted depth matches the observed depth within this, metres."""
    min_visible_points: int = 6
    """A frame pair needs at least this many points visible in both frames."""
    min_points_for_rotation: int = 12
    """Below this many points a frame pair gets a translation-only step (rotation is unreliable)."""
    static_px: float = 0.25
    """Median track displacement below which a frame pair counts as static (pose kept), pixels."""
    anchor_refinement: bool = True
    """Re-fit each frame's motion directly against frame 0 on points that keep their frame-0 position."""
    seed: int = 0
    """RNG seed for keypoint sampling and RANSAC."""


@dataclass(frozen=True)
class SubtleChecksConfig:
    """Thresholds of the rollout scorer's checks for subtle video-model failures (``planning/scorer.py``).

    Each reads the rollout's pixels and calibrated depth only (``perception/rollout_checks.py``
    says what and how); the margins over clean rollouts were measured at 320x240.
    """

    stack_tolerance_m: float = 0.011
    """A block set onto a block may end at most this far across the table from the block below (their side
    faces either side of the joint, last frame), metres: clean stacks are set within 3 mm (s.d., per axis)."""
    rest_drift_max_m: float = 0.006
    """Once no hand is near it, the object may shift at most this (its visible-surface centroid across the
    trailing hand-free frames, horizontal), metres: it rests; clean <= 1 mm."""
    hand_slip_m: float = 0.02
    """During the carry the hand (median of its skin points) keeps its offset from the held object within this
    of the carry's median offset, metres: clean <= 1.2 cm; a hand passing into the object moves >= 3.4 cm."""
    hand_slip_frames: int = 2
    """Fewest carry frames beyond hand_slip_m that make the hand pass through the object."""
    grip_gap_max_m: float = 0.024
    """While the object is lifted, the lower quartile over carry frames of the gap between its visible surface
    and the nearest visible skin (GRIP_GAP_RANK-th nearest point) may be at most this, metres."""
    tilt_max_deg: float = 5.0
    """A block that started flat may end with its top face turned at most this from its first-frame top face
    (both read in the video's own depth), degrees; a block landing tilted 8-15 degrees rests on an edge."""
    shape_error_max_m: float = 0.0012
    """RMS shape error of the generated first-frame depth on the tracked object against the live sensor depth
    (after the affine calibration, a fitted plane removed, smoothed) may be at most this, metres: clean
    <= 0.5 mm, a surface bent by 1.5-3 cm >= 2 mm."""
    end_skin_max_m2: float = 2e-4
    """Skin within 1.5 cm of the object in the last frame at least this large (2 cm^2) hides its end pose:
    the rollout cannot show where it ends, square metres at the object's depth."""

    def __post_init__(self) -> None:
        for name in ("stack_tolerance_m", "rest_drift_max_m", "hand_slip_m", "grip_gap_max_m", "tilt_max_deg",
                     "shape_error_max_m", "end_skin_max_m2"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0):
                raise ConfigError(f"SubtleChecksConfig.{name}={v!r} must be a positive number")
        n = self.hand_slip_frames
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigError(f"SubtleChecksConfig.hand_slip_frames={n!r} must be an int >= 1")


@dataclass(frozen=True)
class SwitchConfig:
    """Object-flow / hand-flow switching (contract section 6)."""

    theta_max_deg: float = 45.0
    """theta_max: switch to hand flow when any adjacent-pair rotation exceeds this, degrees."""
    min_rotation_points: int = 12
    """A moving adjacent pair tracked on fewer points than this cannot verify its rotation (a watering can
    tilting 40-55 deg keeps 6-11 points, whose fit reports 26-34 deg): the object flow counts as invalid
    for the switch, so a valid hand flow is used (0 = the contract's rule only)."""

    def __post_init__(self) -> None:
        _check_range("theta_max_deg", self.theta_max_deg, 0.0, 180.0)
        n = self.min_rotation_points
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ConfigError(f"min_rotation_points={n!r} must be an int >= 0 (0 turns the check off)")


@dataclass(frozen=True)
class HandCalibrationConfig:
    """Dual-anchor hand-flow calibration (paper appendix)."""

    epsilon_grasp: float = 0.9
    """epsilon: new-mask-area ratio marking the interaction interval, grasp mode."""
    epsilon_non_prehensile: float = 0.95
    """epsilon for non-prehensile (poke) mode: the literal new-area rule when the push moves the object
    that far; a shorter push (a 2 cm nudge of a 5 cm block never reaches 0.95) uses 1 - epsilon (5% new
    area), the reading that fits the paper's reason for raising epsilon ("the object motion is smaller")."""
    finger_consensus_tol: float = 0.03
    """Grasp-mode candidates whose scale exceeds the fingers' median by more than this are not contacts (inf = paper's plain max)."""
    fingertip_radius_px: int = 15
    """Radius of each projected fingertip circle, pixels."""
    occlusion_margin_m: float = 0.01
    """The grasp prior's fingertip snap (at the rest frame) ignores object points nearer the camera than the
    depth seen at the tip's pixel by more than this (a surface in front of the finger), metres; inf = off."""
    delta_grasp_m: float = 0.05
    """delta: distance to the release position that starts the drift ramp, grasp mode, metres."""
    delta_non_prehensile_m: float = 0.02
    """delta for non-prehensile mode, metres."""
    max_out_of_frame: float = 0.30
    """Reject a rollout's hand flow when more than this fraction of the hand mask is outside the image."""

    def __post_init__(self) -> None:
        if not self.occlusion_margin_m >= 0.0:  # NaN fails too
            raise ConfigError(f"occlusion_margin_m={self.occlusion_margin_m!r} must be >= 0 metres (inf turns it off)")


@dataclass(frozen=True)
class GraspConfig:
    """Grasp proposal and hand-guided selection."""

    num_candidates: int = 5000
    """N: grasp candidates generated per object."""
    contact_max_dist_m: float = 0.05
    """Discard grasps whose palm line is farther than this from the contact fingertips, metres."""
    collision_threshold_m: float = 0.001
    """Scene points (minus the object) closer than this to the gripper mean collision, metres."""
    support_radius_m: float = 0.005
    """Object points within this of the gripper opening count as support, metres."""
    tcp_offset_m: float = 0.13
    """Distance from the FR3 flange (attachment_site) to the gripper TCP along +Z, metres."""
    max_opening_m: float = 0.085
    """Parallel-jaw stroke (Robotiq 2F-85), metres."""


@dataclass(frozen=True)
class PlannerConfig:
    """High-level planning and rollout search."""

    num_candidates: int = 2
    """N_c: sub-goal candidates (beams) kept per step."""
    rollouts_per_proposal: int = 4
    """L: video rollouts generated per proposal while planning (K of the strategic-mode search)."""
    actions_per_beam: int = 2
    """A: actions the planner proposes for each beam at every strategic-mode search step."""
    min_horizon: int = 1
    """Smallest planning horizon a not-yet-done task gets, steps."""
    max_horizon: int = 6
    """Largest strategic-mode horizon N the search plans ahead, steps (the paper's example plans are 3-4 steps)."""
    execution_rollouts: int = 8
    """Rollouts regenerated per video backend at execution time."""
    num_frames: int = 41
    """Frames per generated video."""
    fps: int = 16
    """Frame rate of generated videos."""
    max_recovery_attempts: int = 2
    """Recovery attempts per step before the episode pauses for the operator."""
    max_concurrent_rollouts: int | None = None
    """Rollouts of one batch generated at once (>= 1); None: the video backend's reported worker
    count if it reports one, else the imaginer's default (see ``planning.rollout_pool``)."""

    def __post_init__(self) -> None:
        n = self.max_concurrent_rollouts
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
            raise ConfigError(f"max_concurrent_rollouts={n!r} must be None (ask the backend) or an int >= 1")


MODEL_DEVICES = ("auto", "cpu", "cuda")
"""Device choices of the in-process models (``cuda:N`` also accepted): auto is CUDA when present, else CPU."""
MODEL_DTYPES = ("auto", "float32", "bfloat16", "float16")
"""Dtype choices of the in-process models: auto is float32 on CPU, bfloat16 (float16 without bf16) on CUDA."""


@dataclass(frozen=True)
class LearnedModelsConfig:
    """In-process learned perception (``novaplan_core.models``: SAM3, metric monocular depth; the models extra)."""

    device: str = "auto"
    """Torch device: one of ``MODEL_DEVICES`` or ``cuda:N``."""
    dtype: str = "auto"
    """Weights and activations dtype: one of ``MODEL_DTYPES``."""
    torch_threads: int | None = None
    """CPU threads torch may use (``torch.set_num_threads``); None leaves torch's default (one per core)."""
    sam3_score_threshold: float = 0.5
    """Least detection score (presence x query probability) of a SAM3 instance kept, in [0, 1]."""
    sam3_mask_threshold: float = 0.5
    """Mask probability above which a SAM3 pixel belongs to the instance, in (0, 1)."""
    sam3_batch_frames: int = 4
    """Frames per forward pass of the per-image SAM3 model (``segment``, and ``masks`` without the video model)."""
    depth_batch_frames: int = 4
    """Frames per forward pass of the depth model."""
    depth_min_m: float = 0.05
    """Metric depth below this is not valid (the head's floor), metres."""

    def __post_init__(self) -> None:
        if self.device not in MODEL_DEVICES and not (self.device.startswith("cuda:") and self.device[5:].isdigit()):
            raise ConfigError(f"model device {self.device!r}; allowed: {', '.join(MODEL_DEVICES)} or cuda:N")
        if self.dtype not in MODEL_DTYPES:
            raise ConfigError(f"model dtype {self.dtype!r}; allowed: {', '.join(MODEL_DTYPES)}")
        if self.torch_threads is not None and self.torch_threads < 1:
            raise ConfigError(f"torch_threads={self.torch_threads}; allowed: None or >= 1")
        _check_range("sam3_score_threshold", self.sam3_score_threshold, 0.0, 1.0)
        _check_range("sam3_mask_threshold", self.sam3_mask_threshold, 1e-6, 1.0 - 1e-6)
        for name in ("sam3_batch_frames", "depth_batch_frames"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name}={getattr(self, name)}; allowed: >= 1")
        _check_range("depth_min_m", self.depth_min_m, 0.0, 10.0)


FR3_JOINT_ACCELERATION_LIMITS: tuple[float, ...] = (10.0,) * 7
"""FR3 joint acceleration limits (Franka "Limits for Franka Research 3"), rad/s^2, joints 1-7."""
FR3_JOINT_JERK_LIMITS: tuple[float, ...] = (5000.0,) * 7
"""FR3 joint jerk limits (Franka "Limits for Franka Research 3"), rad/s^3, joints 1-7."""


@dataclass(frozen=True)
class MotionConfig:
    """Robot motion generation and execution."""

    velocity_scale: float = 0.35
    """Fraction of the FR3 joint velocity limits a trajectory may use."""
    acceleration_scale: float = 0.8
    """Fraction of the FR3 joint acceleration limits (``FR3_JOINT_ACCELERATION_LIMITS``) a planned
    trajectory may use (the safety check allows the whole limit)."""
    max_ee_speed_mps: float = 0.25
    """Cartesian speed cap of the TCP, metres per second."""
    level_tilt_below_deg: float = 15.0
    """Object-flow motions that never tilt more than this are levelled (tilt = tracking noise); 0 = off."""
    pregrasp_height_m: float = 0.10
    """Approach the grasp from this far above along -approach, metres."""
    retreat_height_m: float = 0.10
    """Retreat this far up after release, metres."""
    ik_max_iterations: int = 200
    """Damped-least-squares iterations per IK solve."""
    ik_damping: float = 1e-3
    """DLS damping lambda^2."""
    ik_tolerance_m: float = 1e-4
    """IK position tolerance, metres (orientation tolerance is this in radians x 10)."""
    workspace_min: tuple[float, float, float] = (0.15, -0.55, 0.005)
    """Lower corner of the allowed TCP box in the robot base frame, metres."""
    workspace_max: tuple[float, float, float] = (0.85, 0.55, 0.70)
    """Upper corner of the allowed TCP box in the robot base frame, metres."""


@dataclass(frozen=True)
class SafetyConfig:
    """The pre-execution safety check: FR3 derivative limits and the collision world.

    The collision world is the static cell declared here (the table top and fixture boxes, robot base
    frame) plus what the current observation perceives (``robot/collision_model.py``).
    """

    joint_acceleration_limits: tuple[float, ...] = FR3_JOINT_ACCELERATION_LIMITS
    """Largest |qdd| per joint, rad/s^2 (finite differences of qd between samples)."""
    joint_jerk_limits: tuple[float, ...] = FR3_JOINT_JERK_LIMITS
    """Largest |qddd| per joint, rad/s^3 (finite differences of the interval accelerations)."""
    qd_consistency_rad: float = 5e-4
    """Largest |dq - dt (qd_k + qd_k+1) / 2| per joint and interval: qd must integrate to q, rad."""
    tcp_pose_tolerance_m: float = 1e-3
    """``Ts_world_tcp`` may differ from FK(q) by this (position; rotation in rad x 1), metres."""
    table_top_z_m: float = 0.0
    """Height of the table top (static cell), robot base frame, metres."""
    table_min_xy: tuple[float, float] = (-0.30, -0.80)
    """Lower (x, y) corner of the table top, metres."""
    table_max_xy: tuple[float, float] = (1.20, 0.80)
    """Upper (x, y) corner of the table top, metres."""
    fixtures: tuple[tuple[float, float, float, float, float, float], ...] = ()
    """Static fixture boxes of the cell as (cx, cy, cz, hx, hy, hz) centre and half extents, metres."""
    cloud_stride_px: int = 2
    """Pixel stride of the observation's depth when it is turned into the collision cloud."""
    table_band_m: float = 0.006
    """Perceived points below table_top_z_m + this are the table (modelled as the static box), metres."""
    robot_filter_m: float = 0.02
    """Perceived points this close to the robot's own geometry at the observed q are the robot, metres."""
    grasped_exclusion_m: float = 0.008
    """Perceived points this close to the grasped object's points belong to it (excluded), metres."""
    clearance_m: float = 0.0
    """Smallest allowed distance between the robot's geometry and a perceived point or the table, metres."""
    held_clearance_m: float = 0.002
    """Smallest allowed distance between a held object's perceived point and another perceived point, metres."""
    held_table_tolerance_m: float = 0.001
    """A held object's points may go this far below the table top (beyond where they rested), metres."""
    support_margin_m: float = 0.008
    """The support's points (what the object is placed on) may lie this deep inside the robot's geometry,
    metres; the held object's contact with the support is the goal and is not a collision."""
    support_contact_m: float = 0.005
    """Perceived points this close to the carried object where it is released are its support, metres."""
    max_subdivisions: int = 6
    """Halvings of a sample interval whose clearance the endpoints do not certify (then refused)."""

    def __post_init__(self) -> None:
        for name in ("joint_acceleration_limits", "joint_jerk_limits"):
            v = getattr(self, name)
            if len(v) != 7 or not all(x > 0 for x in v):
                raise ConfigError(f"SafetyConfig.{name}={v!r}; expected 7 positive values (joints 1-7)")
        if self.cloud_stride_px < 1:
            raise ConfigError(f"SafetyConfig.cloud_stride_px={self.cloud_stride_px}; allowed: >= 1")
        _check_range("SafetyConfig.max_subdivisions", self.max_subdivisions, 0, 16)
        for f in self.fixtures:
            if len(f) != 6 or min(f[3:]) <= 0:
                raise ConfigError(f"SafetyConfig.fixtures entry {f!r}; expected (cx, cy, cz, hx, hy, hz), halves > 0")


@dataclass(frozen=True)
class NovaPlanConfig:
    """All sections together; what the CLI and the episode runner pass around."""

    depth: DepthCalibrationConfig = field(default_factory=DepthCalibrationConfig)
    object_flow: ObjectFlowConfig = field(default_factory=ObjectFlowConfig)
    switch: SwitchConfig = field(default_factory=SwitchConfig)
    hand: HandCalibrationConfig = field(default_factory=HandCalibrationConfig)
    grasp: GraspConfig = field(default_factory=GraspConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    def to_dict(self) -> dict:
        """Plain-JSON view, for the event log."""
        return dataclasses.asdict(self)
