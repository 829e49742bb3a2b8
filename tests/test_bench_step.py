"""``novaplan bench step``: one greedy block-stacking step per stage, with its render floor in the same run."""

from __future__ import annotations

import dataclasses

import pytest

from novaplan_core.bench.step import STAGES, run_step_benchmark
from novaplan_core.config import NovaPlanConfig


@pytest.mark.slow
def test_one_step_has_every_stage_a_total_holding_them_and_a_render_floor(tmp_path) -> None:
    base = NovaPlanConfig()
    cfg = dataclasses.replace(base, planner=dataclasses.replace(base.planner, num_frames=21))
    out = run_step_benchmark(repeats=1, rollouts=2, cfg=cfg, runs_dir=tmp_path)
    assert set(out["median_s"]) == {*STAGES, "total"}
    assert out["rollouts"] == 2 and out["frames"] == 21 and out["repeats"] == 1
    assert out["machine"]["logical_cores"] >= 1
    row = out["per_repeat"][0]
    assert row["step_success"] is True
    # every stage ran (a dropped stage would read 0), and the step's wall time holds them all
    for name in STAGES:
        assert row[name] > 0.0, name
    stages = sum(row[n] for n in STAGES)
    assert stages <= row["total"] <= stages * 1.5 + 1.0
    # the stages the loop itself times cover most of the step: proposing and logging are small
    assert stages >= 0.7 * row["total"]
    assert out["render_floor_s"] > 0.0
    assert out["total_over_render_floor"] == pytest.approx(out["median_s"]["total"] / out["render_floor_s"], abs=0.01)
    # the step imagines and renders at least the floor's 2 x 21 frames, so it cannot be faster than the floor
    assert out["total_over_render_floor"] > 1.0
