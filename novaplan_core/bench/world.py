"""``novaplan bench world``: simulated video generation speed and the scorer's precision at 1.

Generation: median seconds to imagine 8 rollouts x 41 frames with the default
failure-mode mix, at 320x240 and 640x480. Precision: over seeded groups of 8
rollouts (each group a fresh layout), how often the geometric scorer's top-ranked
rollout is clean, among groups that contain a clean one; the confusion counts which
flaw won when it was not.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

from novaplan_core.bench.timing import median_seconds
from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import NovaPlanError
from novaplan_core.perception.rollout_analysis import analyze_rollout
from novaplan_core.perception.scene_state import perceive_blocks
from novaplan_core.planning.rule_planner import action_text
from novaplan_core.planning.scorer import score_rollout
from novaplan_core.sim.video_model import SimVideoModel
from novaplan_core.sim.world import SimWorld
from novaplan_core.tasks.block_stacking import BlockStacking
from novaplan_core.types import Proposal

TARGETS = {"rollouts_8x41_320x240_s": 5.0, "rollouts_8x41_640x480_s": 12.0}
"""The issue's targets on a 2-core machine."""
GROUP = 8


def _proposal() -> Proposal:
    return Proposal(action=action_text("blue", "red"), track_object="blue block", target_object="red block")


def run_world_benchmark(
    repeats: int = 5, groups: int = 100, seed: int = 0, precision_resolution: tuple[int, int] = (320, 240),
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Time rollout generation at both sizes and measure precision@1 over ``groups`` groups of 8."""
    say = progress or (lambda _m: None)
    world = SimWorld(seed)
    world.reset(seed, BlockStacking(seed).layout())
    state = world.copy_data()
    out: dict = {"repeats": repeats, "groups": groups, "seed": seed, "frames": 41, "rollouts_per_group": GROUP}
    for w, h in ((320, 240), (640, 480)):
        video = SimVideoModel(world, resolution=(w, h))
        say(f"generating 8 x 41 frames at {w}x{h}")

        def batch(video: SimVideoModel = video) -> None:
            for i in range(GROUP):
                video.generate(state, _proposal(), seed=seed * 1000 + i)

        out[f"rollouts_8x41_{w}x{h}_s"], _ = median_seconds(batch, repeats, warmup=0)

    cfg = NovaPlanConfig()
    pw, ph = precision_resolution
    hits = eligible = 0
    winners: Counter = Counter()
    flaws_seen: Counter = Counter()
    for g in range(groups):
        if g % 10 == 0:
            say(f"precision: group {g + 1}/{groups}")
        world.reset(seed + g, BlockStacking(seed + g).layout())
        obs = world.observe().resized(pw, ph)
        blocks = perceive_blocks(obs)
        video = SimVideoModel(world, resolution=(pw, ph))
        snapshot = world.copy_data()
        scored = []
        for i in range(GROUP):
            r = video.generate(snapshot, _proposal(), seed=(seed + g) * 1000 + i, rollout_id=i)
            try:
                a, err = analyze_rollout(r, obs, cfg), None
            except NovaPlanError as exc:
                a, err = None, str(exc)
            flaw = (r.sidecar or {}).get("flaw")
            flaws_seen[str(flaw)] += 1
            scored.append((score_rollout(r, a, obs, blocks, error=err).score, flaw))
        if any(f is None for _, f in scored):
            eligible += 1
            best = max(scored, key=lambda x: x[0])
            hits += best[1] is None
            winners[str(best[1])] += 1
    out["scorer_precision_at_1"] = round(hits / max(1, eligible), 4)
    out["precision_groups_with_a_clean_rollout"] = eligible
    out["top1_by_flaw"] = dict(winners)
    out["flaws_drawn"] = dict(flaws_seen)
    out["precision_resolution"] = [pw, ph]
    out["targets"] = TARGETS
    out["targets_met"] = {k: out[k] <= v for k, v in TARGETS.items()}
    return out
