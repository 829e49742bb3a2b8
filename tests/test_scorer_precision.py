"""The geometric scorer ranks a clean rollout first in >= 95% of seeded groups, flaw by flaw.

Issue acceptance: on 200 seeded rollouts (25 groups of 8, default failure mix, four
stacking proposals over fresh layouts) the top-scored rollout is clean in at least
95% of the groups that contain a clean one; the confusion by failure mode goes to
stdout and to a JSON file. The flaws whose object path looks right (the hand hiding
the object, a floating hand, an unasked quarter turn) each score below the clean
rollouts of the same scene. Seeds are apart from the bench's (0-99) and from the
rollouts the scorer's thresholds were measured on.
"""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from novaplan_core.bench.world import CLEAN, scorer_precision
from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import ConfigError, PerceptionError
from novaplan_core.perception.rollout_analysis import analyze_rollout
from novaplan_core.perception.rollout_checks import appearance_continuity, hand_contact_share
from novaplan_core.perception.scene_state import perceive_blocks
from novaplan_core.perception.segmentation import skin_mask
from novaplan_core.planning.rule_planner import action_text
from novaplan_core.planning.scorer import score_rollout
from novaplan_core.sim.flaws import FlawRates
from novaplan_core.sim.hand import SKIN_RGBA
from novaplan_core.sim.scene import BLOCK_COLORS
from novaplan_core.sim.tasks.block_stacking import BlockStacking
from novaplan_core.sim.video_model import SimVideoModel, requested_turn_deg
from novaplan_core.sim.world import SimWorld
from novaplan_core.types import Proposal

RESOLUTION = (320, 240)
GROUPS = 25
SEED = 500
PAIRS = (("blue", "red"), ("green", "yellow"), ("red", "blue"), ("yellow", "green"))
HIDDEN_FLAWS = ("occlusion", "floating_hand", "large_rotation")
"""Flaws that leave the object's path right: the flow alone cannot see them."""
LATER_FLAWS = tuple(f for f in ("new_object", "hand_out_of_frame") if f in FlawRates().flaw_names())
"""The two modes added to the simulated video model later (when present)."""


def _proposal(obj: str, target: str, action: str | None = None) -> Proposal:
    return Proposal(action=action or action_text(obj, target), track_object=f"{obj} block",
                    target_object=f"{target} block")


@pytest.fixture(scope="module")
def precision() -> dict:
    return scorer_precision(GROUPS, seed=SEED, resolution=RESOLUTION, proposals=[_proposal(*p) for p in PAIRS])


@pytest.mark.slow
def test_clean_rollout_ranked_first_in_95_percent_of_groups(precision, tmp_path):
    conf = precision["confusion"]
    rows = precision["rollouts"]
    assert len(rows) == GROUPS * 8 and sum(c["n"] for c in conf.values()) == GROUPS * 8
    assert set(FlawRates().flaw_names()) | {CLEAN} <= set(conf)
    eligible = precision["groups_with_a_clean_rollout"]
    assert sum(c["ranked_first"] for c in conf.values()) == eligible
    report = {"precision_at_1": precision["precision_at_1"], "groups": GROUPS,
              "groups_with_a_clean_rollout": eligible, "confusion": conf}
    path = tmp_path / "scorer_confusion.json"
    path.write_text(json.dumps(report, indent=2))
    print(f"\nprecision@1 {precision['precision_at_1']:.3f} over {eligible}/{GROUPS} groups with a clean rollout")
    print(f"{'flaw':>18} {'n':>4} {'ranked 1st':>10} {'passed':>6} {'mean score':>10}")
    for name, c in conf.items():
        mean = "-" if c["mean_score"] is None else f"{c['mean_score']:.3f}"
        print(f"{name:>18} {c['n']:>4} {c['ranked_first']:>10} {c['passed']:>6} {mean:>10}")
    print(f"confusion written to {path}")
    assert json.loads(path.read_text())["confusion"] == conf
    # With 8 rollouts and a 43% flaw rate nearly every group has a clean rollout.
    assert eligible >= GROUPS - 1
    assert precision["precision_at_1"] >= 0.95, conf
    # Every clean rollout passes; every flawed one that ranked first is a miss counted above.
    clean = [r for r in rows if r.flaw == CLEAN]
    assert sum(r.success for r in clean) >= 0.95 * len(clean), [r for r in clean if not r.success]


@pytest.fixture(scope="module")
def scenes() -> list[dict]:
    """Two layouts, each with one clean rollout and one per hidden flaw from the same seed."""
    world = SimWorld(0)
    cfg = NovaPlanConfig()
    out = []
    for k, (obj, target) in enumerate((("blue", "red"), ("green", "yellow"))):
        world.reset(SEED + 100 + k, BlockStacking(SEED + 100 + k).layout())
        obs = world.observe().resized(*RESOLUTION)
        blocks = perceive_blocks(obs)
        state = world.copy_data()
        proposal = _proposal(obj, target)
        scene: dict = {"obs": obs, "blocks": blocks, "rollouts": {}, "analyses": {}, "scores": {}}
        for name in (CLEAN, *HIDDEN_FLAWS, *LATER_FLAWS):
            rates = FlawRates.none() if name == CLEAN else FlawRates.only(name)
            video = SimVideoModel(world, dataclasses.replace(rates, depth_holes=0.0, flying_pixels=True),
                                  resolution=RESOLUTION)
            r = video.generate(state, proposal, seed=(SEED + 100 + k) * 1000 + 7)
            assert r.sidecar is not None and r.sidecar["flaw"] == (None if name == CLEAN else name)
            a = analyze_rollout(r, obs, cfg)
            scene["rollouts"][name], scene["analyses"][name] = r, a
            scene["scores"][name] = score_rollout(r, a, obs, blocks)
        out.append(scene)
    return out


def test_clean_rollouts_pass_with_a_high_score(scenes):
    for scene in scenes:
        s = scene["scores"][CLEAN]
        assert s.success and s.score >= 0.6, s.reason
        assert s.details["hand_contact_share"] >= 0.9
        assert s.details["visible_share"] >= 0.7
        assert s.details["texture_breaks"] == []


@pytest.mark.parametrize("flaw", HIDDEN_FLAWS + LATER_FLAWS)
def test_hidden_flaw_scores_below_the_clean_rollout_of_its_scene(scenes, flaw):
    for scene in scenes:
        clean, bad = scene["scores"][CLEAN], scene["scores"][flaw]
        assert bad.score < clean.score - 0.25, (flaw, bad.reason, clean.reason)


def test_floating_hand_fails_physics_for_lack_of_contact(scenes):
    for scene in scenes:
        s = scene["scores"]["floating_hand"]
        assert not s.success and s.score == 0.1 and s.failed_check == "physics", s.reason
        assert s.details["hand_contact_share"] < 0.5


def test_unasked_quarter_turn_fails_the_result(scenes):
    for scene in scenes:
        s = scene["scores"]["large_rotation"]
        assert not s.success and s.failed_check == "result", s.reason
        assert "turn" in s.reason


def test_occluded_transport_passes_at_the_floor(scenes):
    # The hand hides the object: still usable through hand flow, but the least preferred.
    for scene in scenes:
        s = scene["scores"]["occlusion"]
        assert s.details["visible_share"] < 0.45, s.details
        assert s.success and s.score <= 0.35, s.reason


@pytest.mark.skipif("new_object" not in LATER_FLAWS, reason="no new_object flaw in this simulator")
def test_an_object_from_nowhere_fails_physics(scenes):
    for scene in scenes:
        s = scene["scores"]["new_object"]
        assert not s.success and s.failed_check == "physics" and "appears" in s.reason, s.reason


@pytest.mark.skipif("hand_out_of_frame" not in LATER_FLAWS, reason="no hand_out_of_frame flaw in this simulator")
def test_a_hand_leaving_the_view_passes_at_a_reduced_score(scenes):
    for scene in scenes:
        s, clean = scene["scores"]["hand_out_of_frame"], scene["scores"][CLEAN]
        assert s.success and s.details["hand_cut_frames"] > 2, s.reason
        assert clean.details["hand_cut_frames"] <= 2


def test_the_turn_check_compares_with_the_requested_turn(scenes):
    # The same pixels, judged against a text that asks for a quarter turn: the turned
    # rollout now matches, the unturned clean one misses the turn.
    scene = scenes[0]
    turned_text = _proposal("blue", "red", action_text("blue", "red").replace(
        "lift it,", "lift it, give it a quarter turn,"))
    assert requested_turn_deg(turned_text.action) == 90.0
    for name, ok in (("large_rotation", True), (CLEAN, False)):
        r = dataclasses.replace(scene["rollouts"][name], proposal=turned_text)
        s = score_rollout(r, scene["analyses"][name], scene["obs"], scene["blocks"])
        if ok:
            assert "turn" not in s.reason and s.details["texture_breaks"], s.reason
        else:
            assert not s.success and s.failed_check == "result" and "requested" in s.reason, s.reason


def test_a_depth_hole_over_the_object_at_rest_does_not_fail_a_clean_rollout(scenes):
    # Generated depth with a hole where the object starts (holes stay put across frames):
    # its start is taken from the live view, the rest of its path from the frames it left the hole in.
    scene = scenes[0]
    r = scene["rollouts"][CLEAN]
    hole = cv2.dilate(scene["analyses"][CLEAN].masks[0].astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    depth = r.depth.copy()
    depth[:, hole] = np.nan
    holed = dataclasses.replace(r, depth=depth)
    a = analyze_rollout(holed, scene["obs"], NovaPlanConfig())
    assert a.object_surface_centroid(0, scene["obs"].T_world_cam, scene["obs"].intrinsics) is None
    s = score_rollout(holed, a, scene["obs"], scene["blocks"])
    assert s.success and s.details["final_error_m"] < 0.02, s.reason


def test_pixel_checks_reject_bad_input():
    f = np.zeros((24, 32, 3), np.uint8)
    m = np.zeros((24, 32), bool)
    with pytest.raises(ConfigError, match="px_per_m=0"):
        appearance_continuity(f, f, m, m, 0.0)
    with pytest.raises(ConfigError, match="masks"):
        hand_contact_share(f[None], np.zeros((2, 24, 32), bool), np.array([0]), 300.0)
    with pytest.raises(PerceptionError, match="uint8 RGB"):
        skin_mask(np.zeros((24, 32), np.uint8))


def test_skin_mask_finds_shaded_skin_and_no_block_or_table():
    # Skin at 55-100% light beside the table and red, yellow, blue and green blocks, as rendered.
    img = np.zeros((40, 200, 3), np.uint8)
    img[:] = (np.array([0.62, 0.60, 0.57]) * 255).astype(np.uint8)
    for k, light in enumerate((0.55, 0.7, 0.85, 1.0)):
        img[5:35, 5 + 12 * k:15 + 12 * k] = (np.array(SKIN_RGBA[:3]) * 255 * light).astype(np.uint8)
    for k, rgb in enumerate(BLOCK_COLORS.values()):
        img[5:35, 60 + 30 * k:80 + 30 * k] = (np.array(rgb) * 255).astype(np.uint8)
        img[20:35, 60 + 30 * k:80 + 30 * k] = (np.array(rgb) * 0.55 * 255).astype(np.uint8)  # speckle shade
    m = skin_mask(img)
    assert m[5:35, 5:51].mean() > 0.6 and m[8:32, 7:13].all()
    assert not m[:, 55:].any() and not m[:, :3].any()
