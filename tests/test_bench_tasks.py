"""The task-suite benchmark's summary numbers and figure."""

import cv2
import pytest

from novaplan_core.bench.tasks import draw_step_success, summarise
from novaplan_core.errors import ConfigError
from novaplan_core.planning.loop_base import critic_outcome


def _ep(done, success, recoveries=0, recovered=0, wall=30.0, executed=3):
    return {"steps_completed": done, "success": success, "recoveries": recoveries,
            "recoveries_succeeded": recovered, "wall_s": wall, "executed_steps": executed}


def test_summary_counts_per_step_success_and_recoveries():
    eps = [_ep(3, True), _ep(1, False, recoveries=2, recovered=1, executed=4), _ep(2, False), _ep(0, False, executed=0)]
    s = summarise(eps, steps_total=3)
    assert s["success_rate"] == pytest.approx(0.25)
    assert s["step_success"] == pytest.approx([0.75, 0.5, 0.25])
    assert s["recoveries_triggered"] == 2 and s["recoveries_succeeded"] == 1
    # 120 s over 3 + 4 + 3 + 1 (an episode that executed nothing still cost a step's time) steps
    assert s["wall_s_per_step"] == pytest.approx(120.0 / 11, abs=0.01)
    with pytest.raises(ConfigError):
        summarise([], 3)


def test_a_shorter_finished_episode_counts_as_done_at_the_later_steps():
    short_done = {**_ep(2, True), "steps_total": 2}
    short_failed = {**_ep(1, False), "steps_total": 2}
    s = summarise([short_done, short_failed, {**_ep(3, True), "steps_total": 3}], steps_total=3)
    assert s["step_success"] == pytest.approx([1.0, 2 / 3, 2 / 3])


def test_the_critic_is_counted_against_ground_truth_per_step():
    # said done: done when the true state holds as many steps as the loop now believes
    assert critic_outcome(True, steps_held=2, steps_believed=2) == "true_pos"
    assert critic_outcome(True, steps_held=1, steps_believed=2) == "false_pos"  # e.g. "watered", the plant is dry
    # said failed: the loop still believes the steps before; the truth holds this one too, or not
    assert critic_outcome(False, steps_held=2, steps_believed=1) == "false_neg"
    assert critic_outcome(False, steps_held=1, steps_believed=1) == "true_neg"
    eps = [{**_ep(3, True), "critic": {"true_pos": 3, "false_pos": 0, "false_neg": 0, "true_neg": 0}},
           {**_ep(1, False), "critic": {"true_pos": 1, "false_pos": 1, "false_neg": 1, "true_neg": 2}},
           _ep(0, False)]  # no evaluator: nothing counted
    s = summarise(eps, steps_total=3)
    assert (s["critic_true_pos"], s["critic_false_pos"], s["critic_false_neg"], s["critic_true_neg"]) == (4, 1, 1, 2)


def test_the_figure_is_a_png_with_one_line_per_task(tmp_path):
    tasks = {"a": summarise([_ep(3, True)], 3), "b": summarise([_ep(1, False)], 3)}
    path = draw_step_success(tasks, tmp_path / "fig.png", "test")
    img = cv2.imread(str(path))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 600
    # matplotlib's first two line colours (tab:blue, tab:orange) are both drawn
    b, g, r = img[..., 0].astype(int), img[..., 1].astype(int), img[..., 2].astype(int)
    blue = ((b > 150) & (r < 80) & (g > 90) & (g < 150)).sum()
    orange = ((r > 220) & (g > 100) & (g < 160) & (b < 60)).sum()
    assert blue > 50 and orange > 50
