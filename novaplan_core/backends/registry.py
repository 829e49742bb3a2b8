"""Per-role backend selection by name: "sim" (the embedded simulated world) or a real service."""

from __future__ import annotations

from typing import Any

from novaplan_core.config import GraspConfig, LearnedModelsConfig
from novaplan_core.errors import ConfigError

ROLE_CHOICES: dict[str, dict[str, str]] = {
    "video": {
        "sim": "the embedded simulated video model (offline)",
        "novaplan": "NovaPlan's video service at $NOVAPLAN_VIDEO_SERVER_URL (default http://127.0.0.1:7000)",
        "openai": "an OpenAI Videos API server (vLLM-Omni, Wan 2.2) at $NOVAPLAN_VIDEOS_BASE_URL",
    },
    "depth": {
        "sim": "the simulated video model's own relative depth (only with --video sim)",
        "novaplan": "NovaPlan's object-flow service at $NOVAPLAN_OBJECT_FLOW_SERVER_URL (default :7001)",
        "transformers": "a metric monocular model in-process (Depth Anything V2 metric, the models extra) from "
                        "--depth-weights DIR or $NOVAPLAN_DEPTH_WEIGHTS; with --video sim it replaces the simulated depth",
    },
    "segmenter": {
        "palette": "HSV colour masks of the simulated world's coloured objects (offline)",
        "sam3": "SAM3 in-process (the models extra) from --segmenter-weights DIR or $NOVAPLAN_SAM3_WEIGHTS: the "
                "tracked object's masks from its name, propagated over each rollout's frames",
    },
    "hand": {
        "sim": "the simulated HaMeR-like estimator (reads the simulated video's hand; only with --video sim)",
        "novaplan": "NovaPlan's hand-flow (HaMeR) service at $NOVAPLAN_HAND_FLOW_SERVER_URL "
                    "(default http://127.0.0.1:8080/predict)",
    },
    "robot": {
        "sim": "the simulated FR3 (offline)",
        "handoff": "an external controller through NovaPlan's file handoff: each validated step's "
                   "relative_ee_transforms go to <run>/step_NNN/observation_request.json and the robot answers "
                   "with an RGB-D bundle + READY in --handoff-dir (the simulated FR3 mirrors the motion)",
    },
    "vlm": {
        "offline": "the offline planner: proposals, ranking, verification and recovery from perception and "
                   "the goal text",
        "openai": "any OpenAI-compatible chat endpoint with image input at $NOVAPLAN_VLM_BASE_URL "
                  "(model $NOVAPLAN_VLM_MODEL, key $NOVAPLAN_VLM_API_KEY)",
    },
    "grasp": {
        "sim": "antipodal sampling on the object's point cloud (offline)",
        "graspgen": "GraspGen's ZMQ server at $NOVAPLAN_GRASPGEN_ENDPOINT (default tcp://127.0.0.1:5556)",
    },
}
"""Role -> backend name -> what it is, for ``--help`` and error messages."""


def _check(role: str, name: str) -> None:
    choices = ROLE_CHOICES.get(role)
    if choices is None:
        raise ConfigError(f"unknown role {role!r}; roles: {sorted(ROLE_CHOICES)}")
    if name not in choices:
        raise ConfigError(f"unknown {role} backend {name!r}; choose one of {sorted(choices)}")


def make_grasp_proposer(name: str, cfg: GraspConfig) -> Any:
    """A grasp proposer with ``propose(object_points, num_candidates=...) -> GraspSet``."""
    _check("grasp", name)
    if name == "graspgen":
        from novaplan_core.backends.graspgen_zmq import GraspGenZMQClient

        return GraspGenZMQClient(tcp_offset_m=cfg.tcp_offset_m, num_grasps=cfg.num_candidates)
    from novaplan_core.grasping.proposer import AntipodalGraspProposer

    return AntipodalGraspProposer.from_config(cfg)


SAM3_WEIGHTS_ENV = "NOVAPLAN_SAM3_WEIGHTS"
"""Environment variable naming the SAM3 checkpoint directory when --segmenter-weights is not given."""
DEPTH_WEIGHTS_ENV = "NOVAPLAN_DEPTH_WEIGHTS"
"""Environment variable naming the depth checkpoint directory when --depth-weights is not given."""


def make_segmenter(name: str, weights: str | None = None, models: LearnedModelsConfig | None = None) -> Any:
    """The loop's segmenter of rollouts: None for the palette (the loop's default), else SAM3 loaded once now.

    Raises:
        ConfigError: torch/transformers missing, or no usable checkpoint (one line naming what was expected).
    """
    _check("segmenter", name)
    if name == "palette":
        if weights:
            raise ConfigError("--segmenter-weights goes with --segmenter sam3")
        return None
    from novaplan_core.models.runtime import weights_dir
    from novaplan_core.models.sam3 import Sam3Segmenter

    return Sam3Segmenter(weights_dir("--segmenter-weights", SAM3_WEIGHTS_ENV, weights), models)


def make_depth_estimator(weights: str | None = None, models: LearnedModelsConfig | None = None) -> Any:
    """The in-process metric depth model (``--depth transformers``), loaded once now."""
    from novaplan_core.models.depth import TransformersDepthEstimator
    from novaplan_core.models.runtime import weights_dir

    return TransformersDepthEstimator(weights_dir("--depth-weights", DEPTH_WEIGHTS_ENV, weights), models)


def make_imaginer(video: str, depth: str, world: Any, *, depth_weights: str | None = None,
                  models: LearnedModelsConfig | None = None) -> Any:
    """Where the loop's rollouts come from: the simulated world, or a video service + depth service.

    ``--depth transformers`` gives either kind the in-process depth model's depth instead.
    """
    _check("video", video)
    _check("depth", depth)
    if depth_weights and depth != "transformers":
        raise ConfigError("--depth-weights goes with --depth transformers")
    from novaplan_core.planning.imagination import ServiceImaginer

    if video == "sim":
        from novaplan_core.sim.imaginer import SimImaginer
        from novaplan_core.sim.video_model import SimVideoModel

        if depth == "transformers":
            from novaplan_core.models.depth import LearnedDepthImaginer

            return LearnedDepthImaginer(SimImaginer(SimVideoModel(world)), make_depth_estimator(depth_weights, models))
        if depth != "sim":
            raise ConfigError(f"--depth {depth} goes with a real video backend; the simulated video has its own depth")
        return SimImaginer(SimVideoModel(world))
    if depth == "sim":
        raise ConfigError(f"--video {video} needs a depth model for its frames: add --depth novaplan or "
                          "--depth transformers")
    from novaplan_core.backends.novaplan_services import NovaPlanObjectFlowClient

    if video == "novaplan":
        from novaplan_core.backends.novaplan_services import NovaPlanVideoClient

        model: Any = NovaPlanVideoClient()
    else:
        from novaplan_core.backends.openai_videos import OpenAIVideosClient

        model = OpenAIVideosClient()
    if depth == "transformers":
        return ServiceImaginer(model, make_depth_estimator(depth_weights, models))
    return ServiceImaginer(model, NovaPlanObjectFlowClient())


def make_planner(name: str, goal: str, cfg: Any) -> Any:
    """The planner (proposals, ranking, verification, recovery) for a task's goal text."""
    _check("vlm", name)
    from novaplan_core.planning.planner import OfflinePlanner, VLMPlanner

    if name == "offline":
        return OfflinePlanner(goal, cfg.planner)
    from novaplan_core.backends.openai_vlm import OpenAICompatibleVLM

    return VLMPlanner(OpenAICompatibleVLM(), goal, cfg.planner)


def make_hand_estimator(name: str) -> Any:
    """The hand estimator for hand flow: None selects the simulated one (the loop reads the sim hand)."""
    _check("hand", name)
    if name == "sim":
        return None
    from novaplan_core.backends.novaplan_hand import NovaPlanHandFlowClient

    return NovaPlanHandFlowClient()


def make_robot_factory(name: str, handoff_dir: str | None, wait_s: float, T_world_cam: Any) -> Any:
    """The execution backend as ``factory(run_dir) -> robot``: None is the simulated FR3.

    The file handoff writes its requests inside each episode's run directory, so the
    robot is built once that directory exists.
    """
    _check("robot", name)
    if name == "sim":
        if handoff_dir is not None:
            raise ConfigError("--handoff-dir goes with --robot handoff")
        return None
    from novaplan_core.backends.file_handoff import FileHandoffRobot

    if not wait_s > 0:
        raise ConfigError(f"--handoff-wait={wait_s} s: the loop needs the robot's observation to continue; "
                          "give the longest a step may take, > 0 s")

    def factory(run_dir: Any) -> FileHandoffRobot:
        return FileHandoffRobot(handoff_dir, run_dir, wait_s, T_world_cam=T_world_cam)

    return factory


REAL_MODELS_HELP = """\
pointing each role at a real model (all offline-simulated by default):
  video    --video novaplan   NOVAPLAN_VIDEO_SERVER_URL=http://host:7000 (NovaPlan video service; /health
                              must report contract_version >= 3)
           --video openai     NOVAPLAN_VIDEOS_BASE_URL=http://host:8000/v1, NOVAPLAN_VIDEOS_MODEL=<served
                              model, e.g. Wan 2.2 I2V under vLLM-Omni>, NOVAPLAN_VIDEOS_API_KEY (or OPENAI_API_KEY)
  depth    --depth novaplan   NOVAPLAN_OBJECT_FLOW_SERVER_URL=http://host:7001 (relative video depth, then
                              calibrated against the sensor here)
           --depth transformers  --depth-weights DIR or NOVAPLAN_DEPTH_WEIGHTS=DIR: Depth Anything V2 metric
                              in-process (pip install -e ".[models]"), calibrated the same way
  segment  --segmenter sam3   --segmenter-weights DIR or NOVAPLAN_SAM3_WEIGHTS=DIR: SAM3 in-process (facebook/sam3),
                              with --model-device auto|cpu|cuda[:N] and --model-dtype auto|float32|bfloat16|float16
  hand     --hand novaplan    NOVAPLAN_HAND_FLOW_SERVER_URL=http://host:8080/predict (HaMeR hand meshes)
  grasp    --grasp graspgen   NOVAPLAN_GRASPGEN_ENDPOINT=tcp://host:5556 (GraspGen ZMQ server)
  planner  --vlm openai       NOVAPLAN_VLM_BASE_URL (or OPENAI_BASE_URL), NOVAPLAN_VLM_MODEL,
                              NOVAPLAN_VLM_API_KEY (or OPENAI_API_KEY): any OpenAI-compatible chat
                              endpoint with image input (OpenAI, vLLM, Ollama)
  robot    --robot handoff    --handoff-dir DIR --handoff-wait S: NovaPlan's file handoff to an external
                              FR3 controller (request in <run>/step_NNN/, bundle + READY in DIR/step_NNN/)
"""
"""Epilog of ``novaplan --help``: one line per role and the environment it reads."""


def help_text(role: str) -> str:
    """One line per backend of a role, for argparse help."""
    return "; ".join(f"{k}: {v}" for k, v in ROLE_CHOICES[role].items())
