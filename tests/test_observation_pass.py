"""Perceive once: one perception pass per observation, however many stages ask (``perception.observation_pass``)."""

from __future__ import annotations

import dataclasses
import gc
import sys
from collections import Counter

import numpy as np
import pytest

import novaplan_core.perception.observation_pass as op
from novaplan_core.perception.props import perceive_receptacle
from novaplan_core.perception.scene_state import _perceive_blocks, perceive_blocks
from novaplan_core.perception.segmentation import HSV_RANGES
from novaplan_core.sim.tasks import make_task, make_world


@pytest.fixture(scope="module")
def sorting_obs():
    task = make_task("color_sorting", 0)
    return make_world(task, 0).observe()


def _count_masks(monkeypatch) -> Counter:
    """Count the colour masks actually segmented (not served from the pass), by (image id, colour)."""
    counts: Counter = Counter()
    real = op.colour_mask

    def counting(rgb, colour, **kw):
        counts[(id(rgb), colour)] += 1
        return real(rgb, colour, **kw)

    monkeypatch.setattr(op, "colour_mask", counting)
    return counts


def test_blocks_are_segmented_once_per_observation(sorting_obs, monkeypatch):
    obs = dataclasses.replace(sorting_obs)  # a fresh observation object: nothing memoized yet
    counts = _count_masks(monkeypatch)
    first = perceive_blocks(obs)
    for _ in range(4):  # what proposal, grounding, the receptacle map and verification each ask
        again = perceive_blocks(obs)
        assert again == first and again is not first  # same blocks, a dict of the caller's own
    assert sorted(first) == ["blue", "red", "yellow"]
    assert sum(counts.values()) == len(HSV_RANGES)  # one mask per palette colour, not five
    assert max(counts.values()) == 1
    truth = _perceive_blocks(obs)  # the uncached pass gives the same numbers
    for c, b in first.items():
        assert np.allclose(b.centroid, truth[c].centroid) and b.num_pixels == truth[c].num_pixels


def test_receptacles_and_masks_share_the_pass(sorting_obs, monkeypatch):
    obs = dataclasses.replace(sorting_obs)
    counts = _count_masks(monkeypatch)
    cup = perceive_receptacle(obs, "red container")
    assert cup is not None and perceive_receptacle(obs, "red container") is cup
    m1 = op.observed_colour_mask(obs, "red")
    m1[:] = False  # a caller's edit does not reach the pass
    m2 = op.observed_colour_mask(obs, "red")
    assert m2.sum() > 100 and counts[(id(obs.rgb), "red")] == 1


def test_a_new_observation_is_perceived_anew_and_a_dead_one_forgotten(sorting_obs, monkeypatch):
    counts = _count_masks(monkeypatch)
    a = dataclasses.replace(sorting_obs)
    perceive_blocks(a)
    b = dataclasses.replace(sorting_obs)  # equal value, other object: its own pass
    perceive_blocks(b)
    assert sum(counts.values()) == 2 * len(HSV_RANGES)
    gc.collect()  # passes other tests left as garbage go first: only a's and b's may go below
    alive = op.passes_alive()
    del a, b
    gc.collect()
    assert op.passes_alive() == alive - 2


@pytest.mark.slow
def test_one_grounding_segments_each_colour_of_the_live_view_once(tmp_path, monkeypatch):
    """In one ``_ground`` of a colour-sorting step, no colour of the live observation is segmented twice
    and its blocks are perceived once (before the pass: perceive_blocks 5 times, colour masks repeated)."""
    from novaplan_core.config import NovaPlanConfig
    from novaplan_core.perception import segmentation
    from novaplan_core.planning import loop_grounding
    from novaplan_core.planning.loop import EpisodeRunner
    from novaplan_core.supervisor import AutoSupervisor

    live: dict = {"obs": None}
    masks: Counter = Counter()
    blocks = Counter()
    real_mask, real_blocks = segmentation.colour_mask, _perceive_blocks

    def mask(rgb, colour, **kw):
        if live["obs"] is not None and rgb is live["obs"].rgb:
            masks[colour] += 1
        return real_mask(rgb, colour, **kw)

    def count_blocks(obs):
        if obs is live["obs"]:
            blocks["computed"] += 1
        return real_blocks(obs)

    for m in list(sys.modules.values()):  # every module that imported colour_mask by name
        if getattr(m, "__name__", "").startswith("novaplan_core") and getattr(m, "colour_mask", None) is real_mask:
            monkeypatch.setattr(m, "colour_mask", mask)
    import novaplan_core.perception.scene_state as ss
    monkeypatch.setattr(ss, "_perceive_blocks", count_blocks)
    real_ground = loop_grounding.GroundingStage._ground

    def ground(self, step, obs, proposal, chosen):
        live["obs"] = obs
        try:
            return real_ground(self, step, obs, proposal, chosen)
        finally:
            live["obs"] = None

    monkeypatch.setattr(loop_grounding.GroundingStage, "_ground", ground)
    task = make_task("color_sorting", 0)
    runner = EpisodeRunner(make_world(task, 0), task, AutoSupervisor(), NovaPlanConfig(), runs_root=tmp_path, seed=0)
    res = runner.run(max_steps=1)
    assert res.error is None
    assert max(masks.values(), default=0) <= 1, dict(masks)
    assert blocks["computed"] <= 1
