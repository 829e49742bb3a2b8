"""``novaplan bench world``: simulated video generation speed and the scorer's precision at 1.

Generation: median seconds to imagine 8 rollouts x 41 frames with the default
failure-mode mix, at 320x240 and 640x480. Precision: over seeded groups of 8
rollouts (each group a fresh layout), how often the geometric scorer's top-ranked
rollout is clean, among groups that contain a clean one. The confusion reports, per
failure mode (and "clean"), how many rollouts were drawn, how often one ranked first
in such a group, how many passed the rubric (and the share), and their mean score. Flaw
labels come from the rollouts' sidecars, which only this measurement reads, never the scorer.

``flaws`` picks the failure-mode mix: "default" (the gross modes of ``sim.flaws``) or
"hard" (the subtle modes of ``sim.hard_flaws``, which the scorer must see as well).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from novaplan_core.bench.machine import machine_record
from novaplan_core.bench.timing import median_seconds
from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import ConfigError, NovaPlanError
from novaplan_core.perception.rollout_analysis import analyze_rollout
from novaplan_core.perception.scene_state import perceive_blocks
from novaplan_core.planning.rule_planner import action_text
from novaplan_core.planning.scorer import score_rollout
from novaplan_core.sim.flaws import FlawRates
from novaplan_core.sim.hard_flaws import FLAW_MIXES
from novaplan_core.sim.tasks.block_stacking import BlockStacking
from novaplan_core.sim.video_model import SimVideoModel
from novaplan_core.sim.world import SimWorld
from novaplan_core.types import Proposal

TARGETS = {"rollouts_8x41_320x240_s": 5.0, "rollouts_8x41_640x480_s": 12.0}
"""The issue's targets on a 2-core machine."""
GROUP = 8
"""Rollouts per group: the paper's L."""
CLEAN = "clean"
"""Confusion key of rollouts drawn without a flaw."""


def _proposal() -> Proposal:
    return Proposal(action=action_text("blue", "red"), track_object="blue block", target_object="red block")


@dataclass(frozen=True)
class ScoredRollout:
    """One scored rollout of a precision group, with its (sidecar) flaw label."""

    group: int
    rollout_id: int
    seed: int
    flaw: str
    """The failure mode's name, or CLEAN."""
    score: float
    success: bool
    reason: str


def scorer_precision(
    groups: int, seed: int = 0, resolution: tuple[int, int] = (320, 240), group_size: int = GROUP,
    proposals: Sequence[Proposal] | None = None, flaw_rates: FlawRates | None = None,
    world: SimWorld | None = None, progress: Callable[[str], None] | None = None,
) -> dict:
    """Precision at 1 of the geometric scorer over ``groups`` seeded groups, with its confusion by flaw.

    Group g lays out BlockStacking(seed + g), perceives it at ``resolution`` and imagines
    ``group_size`` rollouts of ``proposals[g % len(proposals)]`` (default: blue block onto
    red block) with seeds (seed + g) * 1000 + i.

    Returns:
        {"precision_at_1", "groups", "groups_with_a_clean_rollout", "confusion": {flaw: {"n",
        "ranked_first", "passed", "mean_score"}}, "rollouts": [ScoredRollout ...]}; the confusion
        lists every flaw of the rates (and CLEAN), drawn or not.
    """
    if groups < 1 or group_size < 1:
        raise ConfigError(f"groups={groups} and group_size={group_size} must both be >= 1")
    props = list(proposals) if proposals is not None else [_proposal()]
    if not props:
        raise ConfigError("proposals is empty; pass at least one Proposal (or None for the default)")
    rates = flaw_rates or FlawRates()
    say = progress or (lambda _m: None)
    cfg = NovaPlanConfig()
    w, h = resolution
    world = world or SimWorld(seed)
    video = SimVideoModel(world, rates, resolution=(w, h))
    hits = eligible = 0
    rows: list[ScoredRollout] = []
    for g in range(groups):
        if g % 10 == 0:
            say(f"precision: group {g + 1}/{groups}")
        world.reset(seed + g, BlockStacking(seed + g).layout())
        obs = world.observe().resized(w, h)
        blocks = perceive_blocks(obs)
        snapshot = world.copy_data()
        proposal = props[g % len(props)]
        group = []
        for i in range(group_size):
            r = video.generate(snapshot, proposal, seed=(seed + g) * 1000 + i, rollout_id=i)
            try:
                a, err = analyze_rollout(r, obs, cfg), None
            except NovaPlanError as exc:
                a, err = None, str(exc)
            s = score_rollout(r, a, obs, blocks, error=err)
            flaw = (r.sidecar or {}).get("flaw") or CLEAN
            group.append(ScoredRollout(g, i, r.seed, str(flaw), s.score, s.success, s.reason))
        rows.extend(group)
        if any(x.flaw == CLEAN for x in group):
            eligible += 1
            hits += max(group, key=lambda x: x.score).flaw == CLEAN  # ties go to the lower ID, as in the loop
    return {
        "precision_at_1": round(hits / max(1, eligible), 4),
        "groups": groups,
        "groups_with_a_clean_rollout": eligible,
        "confusion": confusion(rows, (CLEAN, *rates.flaw_names())),
        "rollouts": rows,
    }


def confusion(rows: Sequence[ScoredRollout], names: Sequence[str]) -> dict[str, dict]:
    """Per flaw name: rollouts drawn, times ranked first in a group that had a clean one, passed, mean score."""
    by_group: dict[int, list[ScoredRollout]] = {}
    for r in rows:
        by_group.setdefault(r.group, []).append(r)
    firsts = [max(g, key=lambda x: x.score) for g in by_group.values() if any(x.flaw == CLEAN for x in g)]
    out: dict[str, dict] = {}
    for name in list(names) + sorted({r.flaw for r in rows} - set(names)):
        mine = [r for r in rows if r.flaw == name]
        out[name] = {
            "n": len(mine),
            "ranked_first": sum(f.flaw == name for f in firsts),
            "passed": sum(r.success for r in mine),
            "pass_rate": round(sum(r.success for r in mine) / len(mine), 3) if mine else None,
            "mean_score": round(sum(r.score for r in mine) / len(mine), 3) if mine else None,
        }
    return out


def run_world_benchmark(
    repeats: int = 5, groups: int = 100, seed: int = 0, precision_resolution: tuple[int, int] = (320, 240),
    progress: Callable[[str], None] | None = None, flaws: str = "default",
) -> dict:
    """Time rollout generation at both sizes and measure precision@1 over ``groups`` groups of 8.

    ``flaws``: the failure-mode mix, a key of ``sim.hard_flaws.FLAW_MIXES`` ("default" or "hard").
    """
    if flaws not in FLAW_MIXES:
        raise ConfigError(f"flaws={flaws!r} is not a failure-mode mix; known: {sorted(FLAW_MIXES)}")
    rates = FLAW_MIXES[flaws]()
    say = progress or (lambda _m: None)
    world = SimWorld(seed)
    world.reset(seed, BlockStacking(seed).layout())
    state = world.copy_data()
    out: dict = {"machine": machine_record(), "repeats": repeats, "groups": groups, "seed": seed, "frames": 41, "rollouts_per_group": GROUP}
    for w, h in ((320, 240), (640, 480)):
        video = SimVideoModel(world, rates, resolution=(w, h))
        say(f"generating 8 x 41 frames at {w}x{h}")

        def batch(video: SimVideoModel = video) -> None:
            for i in range(GROUP):
                video.generate(state, _proposal(), seed=seed * 1000 + i)

        out[f"rollouts_8x41_{w}x{h}_s"], _ = median_seconds(batch, repeats, warmup=0)

    prec = scorer_precision(groups, seed, precision_resolution, flaw_rates=rates, world=world, progress=say)
    conf = prec["confusion"]
    out["scorer_precision_at_1"] = prec["precision_at_1"]
    out["precision_groups_with_a_clean_rollout"] = prec["groups_with_a_clean_rollout"]
    out["scorer_confusion"] = conf
    out["top1_by_flaw"] = {("None" if k == CLEAN else k): v["ranked_first"] for k, v in conf.items() if v["ranked_first"]}
    out["flaws_drawn"] = {("None" if k == CLEAN else k): v["n"] for k, v in conf.items() if v["n"]}
    out["precision_resolution"] = list(precision_resolution)
    out["flaws"] = flaws
    out["targets"] = TARGETS
    out["targets_met"] = {k: out[k] <= v for k, v in TARGETS.items()}
    return out
