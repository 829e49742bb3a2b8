"""``novaplan bench core --sweep``: how the grounding cost of a step grows with frames, resolution and rollouts.

One factor is varied at a time from the default point (41 frames, 640x480, 4 rollouts per step):
frames 41 / 81 / 121, resolution 320x240 / 640x480 / 1280x720, rollouts 4 / 8 / 16. At each point
the step's perception and grounding work is timed as the loop does it: every one of the L clean
rollouts is analysed (depth calibration, masks, object flow: what scoring needs), then the first
one is grounded (grasp choice on the observation, the object-flow EE path, the IK-timed joint
trajectory). Rendering the rollouts is not timed (``bench world`` and ``bench step`` measure it).
Stage times are summed over the rollouts; every number is a median over ``repeats`` passes.

Each stage's growth is its time at a factor's largest value over its time at the default, beside
the factor's own growth (121 / 41 frames = 2.95, 1280x720 / 640x480 = 3.0 in pixels, 16 / 4 = 4):
a growth above the factor's is worse than linear.
"""

from __future__ import annotations

import dataclasses
import functools
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from novaplan_core.bench.machine import machine_record
from novaplan_core.errors import ConfigError

DEFAULT_POINT = {"frames": 41, "resolution": (640, 480), "rollouts": 4}
"""The point every factor is varied from."""
FACTORS: dict[str, Sequence[Any]] = {
    "frames": (41, 81, 121),
    "resolution": ((320, 240), (640, 480), (1280, 720)),
    "rollouts": (4, 8, 16),
}
"""The values each factor takes, the default among them."""
STAGES = ("depth_calibration", "segmentation", "object_flow", "grasp_choice", "ground_path", "trajectory")
"""Timed stages, in the order they run; ``total`` is their sum."""
STEEP_MIN_SHARE = 0.05
"""A stage below this share of the default point's total is never named the steepest-growing."""


def _label(factor: str, value: Any) -> str:
    if factor == "resolution":
        return f"{value[0]}x{value[1]}"
    return str(value)


def _size(factor: str, value: Any) -> float:
    """The factor's own measure of a value: frames, pixels, rollouts."""
    if factor == "resolution":
        return float(value[0] * value[1])
    return float(value)


def time_point(frames: int, resolution: tuple[int, int], rollouts: int, repeats: int, seed: int = 0,
               progress: Callable[[str], None] | None = None) -> dict[str, float]:
    """Median seconds per stage (and ``total``) of one sweep point."""
    from novaplan_core.config import NovaPlanConfig
    from novaplan_core.perception.depth_calibration import calibrate_depth
    from novaplan_core.perception.object_flow import object_flow
    from novaplan_core.perception.rollout_analysis import RolloutAnalysis
    from novaplan_core.perception.scene_state import perceive_blocks
    from novaplan_core.perception.segmentation import masks_video
    from novaplan_core.planning.grasp_choice import choose_grasp
    from novaplan_core.planning.grounding import ground_object_flow
    from novaplan_core.planning.images import flow_image
    from novaplan_core.robot.kinematics import Fr3Kinematics
    from novaplan_core.robot.trajectory import plan_joint_trajectory
    from novaplan_core.sim.hand_estimator import video_intrinsics
    from novaplan_core.sim.render import RGBDCamera
    from novaplan_core.sim.video_model import FlawRates, SimVideoModel
    from novaplan_core.sim.world import SimWorld
    from novaplan_core.types import Proposal

    say = progress or (lambda _m: None)
    cfg = NovaPlanConfig()
    w, h = resolution
    world = SimWorld(seed)
    obs = world.observe()
    # MuJoCo's offscreen buffer is the model's offwidth x offheight (the scene builds it at 640x480): a larger
    # camera renders into a buffer too small for it, and its frames come out mostly garbage
    vis = world.model.vis.global_
    vis.offwidth, vis.offheight = max(int(vis.offwidth), w), max(int(vis.offheight), h)
    if (w, h) != (obs.intrinsics.width, obs.intrinsics.height):
        # The observation is rendered at the video's size by the same camera: MuJoCo keeps the vertical field
        # of view, so 1280x720 sees more on the sides than a stretched 640x480 (obs.resized keeps 4:3 only).
        camera = RGBDCamera(world.model, world.scene.camera_id, w, h)
        with world.lock:
            rgb, depth_m = camera.render(world.data)
        camera.close()
        obs = dataclasses.replace(obs, rgb=rgb, depth=depth_m, intrinsics=video_intrinsics(w, h))
    K = obs.intrinsics
    video = SimVideoModel(world, FlawRates.none(), resolution=(w, h))
    proposal = Proposal(
        action="Reach to the blue block, grasp it from the top, lift it, move it above the red block, "
               "center it, and lower until seated.",
        track_object="blue block", target_object="red block",
    )
    say(f"rendering {rollouts} x {frames} frames at {w}x{h}")
    state = world.copy_data()
    videos = [video.generate(state, proposal, seed=seed * 1000 + i, num_frames=frames, rollout_id=i)
              for i in range(rollouts)]
    kin = Fr3Kinematics(world.model)
    blocks = perceive_blocks(obs)
    runs: dict[str, list[float]] = {name: [] for name in (*STAGES, "total")}
    for k in range(repeats):
        say(f"  pass {k + 1}/{repeats}: {rollouts} rollouts analysed, one grounded")
        spent = dict.fromkeys(STAGES, 0.0)
        first = None
        for r in videos:
            t = time.perf_counter()
            cal = calibrate_depth(r.depth[0], obs.depth, cfg.depth)
            depth = cal.apply(r.depth)
            t1 = time.perf_counter()
            masks = masks_video(r.frames, proposal.track_object)
            t2 = time.perf_counter()
            flow = object_flow(r.frames, depth, masks, K, cfg.object_flow)
            t3 = time.perf_counter()
            spent["depth_calibration"] += t1 - t
            spent["segmentation"] += t2 - t1
            spent["object_flow"] += t3 - t2
            if first is None:
                first = RolloutAnalysis(rollout_id=r.rollout_id, calibration=cal, depth_metric=depth, masks=masks,
                                        flow=flow, flow_image=flow_image(r.frames[0], flow.tracks))
        if first is None:  # rollouts >= 1 is checked by the caller
            raise ConfigError("a sweep point needs at least one rollout")
        t = time.perf_counter()
        choice = choose_grasp(obs, blocks["blue"], cfg, kin, x_ref=kin.fk(obs.q)[:3, 0])
        t1 = time.perf_counter()
        g = ground_object_flow(first, obs, blocks["blue"], cfg, choice.grasp, support=blocks.get("red"))
        t2 = time.perf_counter()
        plan_joint_trajectory(kin, g.Ts_world_tcp, g.gripper, obs.q, cfg.motion)
        t3 = time.perf_counter()
        spent["grasp_choice"] = t1 - t
        spent["ground_path"] = t2 - t1
        spent["trajectory"] = t3 - t2
        for name in STAGES:
            runs[name].append(spent[name])
        runs["total"].append(sum(spent.values()))
    return {name: round(statistics.median(v), 4) for name, v in runs.items()}


def growth(points: dict[str, dict[str, dict[str, float]]]) -> dict[str, dict]:
    """Per factor: each stage's time at the factor's largest value over its time at the default point.

    Returns:
        {factor: {"factor_growth": largest / default in the factor's own measure, "stage_growth": {stage: ratio},
        "seconds_added": {stage: s}, "worst_stage": the stage adding the most seconds, "steepest_stage": the
        largest ratio among stages taking >= STEEP_MIN_SHARE of the default's total}}.
    """
    out: dict[str, dict] = {}
    for factor, values in FACTORS.items():
        base_label = _label(factor, DEFAULT_POINT[factor])
        top = max(values, key=functools.partial(_size, factor))
        top_label = _label(factor, top)
        base, high = points[factor][base_label], points[factor][top_label]
        stages = {s: round(high[s] / base[s], 2) if base[s] > 0 else None for s in (*STAGES, "total")}
        added = {s: round(high[s] - base[s], 4) for s in (*STAGES, "total")}
        worst = max(STAGES, key=lambda s: added[s])
        # the steepest among stages that matter: a 3 ms stage growing 7x costs nothing
        big = [s for s in STAGES if stages[s] is not None and base[s] >= STEEP_MIN_SHARE * base["total"]]
        steepest = max(big, key=lambda s: stages[s] or 0.0) if big else worst
        out[factor] = {"from": base_label, "to": top_label,
                       "factor_growth": round(_size(factor, top) / _size(factor, DEFAULT_POINT[factor]), 2),
                       "stage_growth": stages, "seconds_added": added, "worst_stage": worst,
                       "steepest_stage": steepest}
    return out


def draw_sweep(points: dict[str, dict[str, dict[str, float]]], path: Path, title: str) -> Path:
    """One panel per factor: each stage's seconds (and the total) against the factor's values."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(FACTORS), figsize=(13.0, 4.2), dpi=110, sharey=True)
    for ax, (factor, values) in zip(axes, FACTORS.items(), strict=True):
        labels = [_label(factor, v) for v in values]
        xs = [_size(factor, v) / _size(factor, DEFAULT_POINT[factor]) for v in values]
        for name in (*STAGES, "total"):
            ys = [points[factor][lab][name] for lab in labels]
            ax.plot(xs, ys, marker="o", linewidth=2.6 if name == "total" else 1.4,
                    color="black" if name == "total" else None, label=name)
        ax.set_xticks(xs)
        ax.set_xticklabels(labels)
        ax.set_xlabel({"frames": "frames per rollout", "resolution": "resolution",
                       "rollouts": "rollouts per step"}[factor])
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("seconds (median)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8, frameon=False)
    fig.suptitle(title)
    fig.tight_layout(rect=(0.0, 0.07, 1.0, 1.0))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)
    return path


def run_sweep_benchmark(repeats: int = 5, seed: int = 0, *, figure: Path = Path("runs/bench_core_sweep.png"),
                        progress: Callable[[str], None] | None = None) -> dict:
    """Time every sweep point (the default once) and draw the plot; returns the JSON-ready result."""
    if repeats < 1:
        raise ConfigError(f"repeats={repeats} must be >= 1")
    say = progress or (lambda _m: None)
    machine = machine_record()
    cache: dict[tuple, dict[str, float]] = {}
    points: dict[str, dict[str, dict[str, float]]] = {}
    for factor, values in FACTORS.items():
        points[factor] = {}
        for value in values:
            point = {**DEFAULT_POINT, factor: value}
            key = (point["frames"], tuple(point["resolution"]), point["rollouts"])
            if key not in cache:
                say(f"sweep: {factor} = {_label(factor, value)}")
                cache[key] = time_point(point["frames"], tuple(point["resolution"]), point["rollouts"], repeats,
                                        seed, progress=say)
            points[factor][_label(factor, value)] = cache[key]
    grown = growth(points)
    draw_sweep(points, figure, f"grounding cost against one factor at a time (medians of {repeats})")
    return {
        "machine": machine, "repeats": repeats, "seed": seed,
        "default": {"frames": DEFAULT_POINT["frames"], "resolution": _label("resolution", DEFAULT_POINT["resolution"]),
                    "rollouts": DEFAULT_POINT["rollouts"]},
        "stages": list(STAGES),
        "sweep": {factor: {label: {"median_s": v} for label, v in by.items()} for factor, by in points.items()},
        "growth": grown,
        "figure": str(figure),
    }


__all__ = ["DEFAULT_POINT", "FACTORS", "STAGES", "draw_sweep", "growth", "run_sweep_benchmark", "time_point"]
