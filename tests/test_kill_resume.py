"""``kill -9`` at 10 random moments of a headless episode: every time the run directory opens in
``export-rrd`` and in Replay, and ``novaplan resume`` carries the same episode on to its end (an
episode that ends before a kill comes hands the remaining kills to a new one).

Slow (about an episode and a half of planning plus 11 process start-ups); the same procedure is
``novaplan bench reliability``'s ``kills`` / ``runs_readable``.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow


def test_ten_kills_leave_a_readable_run_that_resume_finishes(tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    from app.bench_reliability import ReliabilityBenchConfig, kill_and_resume
    from novaplan_core.episode import read_events

    # Kills come within 8 s of each (resumed) run's first event: ten of them fit in one or two episodes,
    # and the two after a completed step (``kills_after_a_step``) carry the episode forward.
    cfg = ReliabilityBenchConfig(kills=10, kill_max_delay_s=8.0, seed=0)
    out = kill_and_resume(tmp_path / "runs", cfg)
    log = out["kill_log"]
    assert out["kills"] == len(log) == 10  # an episode that ended first handed its kills to a new one
    # every kill left a run that both readers open (what was torn is skipped and named, never raised)
    assert out["runs_readable"] == 10, [k for k in log if not k["readable"]]
    runs = [Path(d) for d in out["run_dirs"]]
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == sorted(r.name for r in runs)
    assert len(runs) == 1 + len(out["ended_before_kill"])  # a new episode only after one ended
    # and each episode went on to its end: one directory, one log, a summary
    assert out["resumed_to_end"] and out["final_readable"]
    for run in runs:
        summary = json.loads((run / "closed_loop_summary.json").read_text())
        assert summary["error"] is None and summary["episode_id"] == run.name
        assert summary["steps_completed"] == summary["steps_total"] == 3  # block stacking: on ground truth
        events = read_events(run).records
        kinds = [e["kind"] for e in events]
        assert kinds.count("episode_started") == 1 and kinds.count("episode_done") == 1
        resumed = [e for e in events if e["kind"] == "episode_resumed"]
        killed_here = sum(k["run"] == run.name for k in log)
        # one resume per kill of this episode (the last one finished it, or the final resume did)
        assert len(resumed) == killed_here, (run.name, len(resumed), killed_here)
        # each resume starts right after the step its state was saved at, never before an executed step
        done = [e["step"] for e in events if e["kind"] == "step_done" and e.get("success")]
        assert [e["from_step"] for e in resumed] == sorted(e["from_step"] for e in resumed)
        assert all(1 <= e["from_step"] <= max(done, default=0) + 1 for e in resumed)
