"""The subtle failure modes (``--flaws hard``): drawn as documented, and each seen by the scorer.

For every subtle mode one seeded rollout is drawn with it and the same seed without it (a hard
flaw leaves the rest of the rollout as the clean one of its seed); the flawed one must fail the
rubric, the clean one pass. A second test pins the default mix: the pass/fail of fixed-seed
default-mix rollouts and precision@1, recorded before the subtle checks were added.
"""

from __future__ import annotations

import numpy as np
import pytest

from novaplan_core.bench.world import CLEAN, _proposal, scorer_precision
from novaplan_core.config import NovaPlanConfig, SubtleChecksConfig
from novaplan_core.errors import ConfigError, NovaPlanError
from novaplan_core.perception.rollout_analysis import analyze_rollout
from novaplan_core.perception.scene_state import perceive_blocks
from novaplan_core.planning.scorer import score_rollout
from novaplan_core.sim.flaws import FlawRates, draw_flaw
from novaplan_core.sim.hard_flaws import FLAW_MIXES, HARD_FLAWS, HardFlaw, HardFlawRates
from novaplan_core.sim.tasks.block_stacking import BlockStacking
from novaplan_core.sim.video_model import SimVideoModel
from novaplan_core.sim.world import SimWorld

RESOLUTION = (320, 240)
LAYOUT = 7
"""Layout of the paired test (BlockStacking(7)); its seed below was not among those the thresholds were
measured on (layouts 0-11, rollout seeds layout * 1000 + 0..7)."""
SEED = 70031


def test_hard_mix_rates_and_draws():
    rates = HardFlawRates()
    assert rates.flaw_names() == HARD_FLAWS
    assert sum(getattr(rates, n) for n in HARD_FLAWS) == pytest.approx(0.40)
    assert sum(getattr(rates, n) for n in FlawRates().flaw_names()) == 0.0
    assert (rates.depth_holes, rates.flying_pixels) == (FlawRates().depth_holes, FlawRates().flying_pixels)
    rng = np.random.default_rng(0)
    drawn = [draw_flaw(rng, rates) for _ in range(4000)]
    assert set(drawn) - {None} <= set(HARD_FLAWS)
    assert np.mean([d is not None for d in drawn]) == pytest.approx(0.40, abs=0.03)
    assert set(FLAW_MIXES) == {"default", "hard"}
    assert HardFlawRates.only("bent_depth").bent_depth == 1.0
    with pytest.raises(ValueError, match="known"):
        HardFlaw.draw("wrong_placement", 1)


def test_hard_flaw_parameters_stay_in_their_documented_ranges():
    for seed in range(50):
        p = HardFlaw.draw("slight_misplacement", seed).params
        assert 0.01 <= p["offset_m"] <= 0.03
        assert 8.0 <= HardFlaw.draw("carried_tilt", seed).params["tilt_deg"] <= 15.0
        assert 0.015 <= HardFlaw.draw("short_grasp", seed).params["gap_m"] <= 0.025
        assert 0.015 <= abs(HardFlaw.draw("bent_depth", seed).params["bend_m"]) <= 0.03
        assert 3 <= HardFlaw.draw("hand_through", seed).params["frames"] <= 5


def test_subtle_checks_config_validates():
    with pytest.raises(ConfigError, match="stack_tolerance_m"):
        SubtleChecksConfig(stack_tolerance_m=0.0)
    with pytest.raises(ConfigError, match="hand_slip_frames"):
        SubtleChecksConfig(hand_slip_frames=0)


@pytest.fixture(scope="module")
def paired():
    world = SimWorld(LAYOUT)
    world.reset(LAYOUT, BlockStacking(LAYOUT).layout())
    obs = world.observe().resized(*RESOLUTION)
    blocks = perceive_blocks(obs)
    state = world.copy_data()
    cfg = NovaPlanConfig()

    def scored(rates: FlawRates):
        r = SimVideoModel(world, rates, resolution=RESOLUTION).generate(state, _proposal(), seed=SEED)
        try:
            a, err = analyze_rollout(r, obs, cfg), None
        except NovaPlanError as exc:
            a, err = None, str(exc)
        return r, score_rollout(r, a, obs, blocks, error=err)

    return scored, scored(FlawRates.none())


def test_the_clean_twin_passes(paired):
    _, (r, s) = paired
    assert r.sidecar["flaw"] is None
    assert s.success and s.score > 0.3, s.reason


@pytest.mark.slow
@pytest.mark.parametrize("flaw", HARD_FLAWS)
def test_each_subtle_flaw_fails_where_its_clean_twin_passes(paired, flaw):
    scored, (clean_r, clean_s) = paired
    r, s = scored(HardFlawRates.only(flaw))
    assert r.sidecar["flaw"] == flaw and r.sidecar["hard_flaw"] is not None
    # the same seed without the flaw: the same motion up to the flaw (the hand enters the same way)
    k = clean_r.sidecar["frames"]["reach_end"] // 2
    assert np.array_equal(r.frames[k], clean_r.frames[k])
    assert clean_s.success and clean_s.score > 0.3, clean_s.reason
    assert not s.success and s.score <= 0.2, (flaw, s.score, s.reason)


# Recorded with the scorer as it was before the subtle checks (commit 128ed11 + the layering moves):
# scorer_precision(2, seed=0) at 320x240 with the default mix, rollout seeds 0-7 and 1000-1007.
DEFAULT_MIX_PASSED = [False, True, False, False, True, True, False, True,
                      True, False, False, False, False, True, True, True]
DEFAULT_MIX_FLAWS = ["vanish", CLEAN, "large_rotation", "teleport", CLEAN, CLEAN, "floating_hand", CLEAN,
                     CLEAN, "wrong_placement", "floating_hand", "teleport", "no_motion", CLEAN, CLEAN, CLEAN]


@pytest.mark.slow
def test_the_default_mix_numbers_do_not_move():
    res = scorer_precision(2, seed=0)
    rows = res["rollouts"]
    assert [r.flaw for r in rows] == DEFAULT_MIX_FLAWS
    assert [r.success for r in rows] == DEFAULT_MIX_PASSED
    assert res["precision_at_1"] == 1.0


@pytest.mark.slow
@pytest.mark.parametrize("group, rollout", [(6, 7), (8, 0), (8, 4)])
def test_default_mix_occlusions_that_passed_still_pass(group, rollout):
    """The default mix's hand-hides-the-object rollouts that passed before (seeds 6007, 8000, 8004) pass still."""
    world = SimWorld(group)
    world.reset(group, BlockStacking(group).layout())
    obs = world.observe().resized(*RESOLUTION)
    r = SimVideoModel(world, FlawRates(), resolution=RESOLUTION).generate(
        world.copy_data(), _proposal(), seed=group * 1000 + rollout, rollout_id=rollout)
    assert r.sidecar["flaw"] == "occlusion"
    s = score_rollout(r, analyze_rollout(r, obs, NovaPlanConfig()), obs, perceive_blocks(obs))
    assert s.success, s.reason
