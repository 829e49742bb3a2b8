"""``novaplan bench tasks --engine ray``: scheduling with one retry, gathering run directories, and the
same per-seed results as the local engine."""

from __future__ import annotations

import io
import json
import os
import sys
from pathlib import Path

import pytest

from novaplan_core.bench.engines import (
    RAY_MISSING,
    EngineError,
    EpisodeSpec,
    ProgressBar,
    engine_json,
    gather_run_dir,
    schedule,
)
from novaplan_core.errors import ConfigError

SPECS = [EpisodeSpec("open_drawer", s, s) for s in range(4)]


class FakePool:
    """Runs nothing: ``outcome(spec, attempt)`` gives each attempt's payload or exception; finishes newest first."""

    def __init__(self, outcome) -> None:
        self.outcome = outcome
        self.attempts: dict[int, int] = {}
        self.running: dict[int, EpisodeSpec] = {}
        self.most_in_flight = 0
        self.next_ticket = 0
        self.submitted: list[int] = []

    def submit(self, spec):
        self.attempts[spec.seed] = self.attempts.get(spec.seed, 0) + 1
        self.next_ticket += 1
        self.running[self.next_ticket] = spec
        self.submitted.append(spec.seed)
        self.most_in_flight = max(self.most_in_flight, len(self.running))
        return self.next_ticket

    def wait_any(self, tickets):
        ticket = max(tickets)  # the latest submitted finishes first: completion order != suite order
        spec = self.running.pop(ticket)
        try:
            return ticket, self.outcome(spec, self.attempts[spec.seed])
        except Exception as exc:
            return ticket, exc


def _payload(spec):
    return {"episode_id": f"ep_s{spec.seed}", "result": {"success": True, "seed_seen": spec.seed}, "files": {}}


def test_a_failed_workers_episode_is_retried_once_and_reported(tmp_path):
    def outcome(spec, attempt):
        if spec.seed == 1 and attempt == 1:
            raise RuntimeError("worker died\nremote traceback ...")
        if spec.seed == 2:
            raise ConnectionError("node lost")
        return _payload(spec)

    pool = FakePool(outcome)
    updates = []
    outs = schedule(SPECS, pool, max_in_flight=2, on_done=lambda spec, p: gather_run_dir(p, tmp_path),
                    on_update=updates.append)
    assert [o.spec.seed for o in outs] == [0, 1, 2, 3]  # the suite's order, whatever finished first
    assert [o.attempts for o in outs] == [1, 2, 2, 1]
    assert pool.attempts == {0: 1, 1: 2, 2: 2, 3: 1}  # one retry each, never a third attempt
    assert pool.most_in_flight == 2
    assert outs[1].result is not None and outs[1].result["seed_seen"] == 1
    assert outs[1].errors == ("RuntimeError: worker died",)
    assert outs[2].result is None and outs[2].errors == ("ConnectionError: node lost",) * 2
    assert outs[0].result is not None and outs[0].result["dir"] == str(tmp_path / "ep_s0")
    assert updates.count(None) == 2 and len(updates) == 6  # two retries announced, four episodes settled
    eng = engine_json("ray", 2, None, outs)
    assert eng["retried"] == [{"task": "open_drawer", "seed": 1, "errors": ["RuntimeError: worker died"]}]
    assert eng["lost"] == [{"task": "open_drawer", "seed": 2, "errors": ["ConnectionError: node lost"] * 2}]


def test_a_malformed_payload_counts_as_a_failed_attempt(tmp_path):
    def outcome(spec, attempt):
        if attempt == 1:
            return {"episode_id": "../escape", "result": {}, "files": {}}
        return _payload(spec)

    outs = schedule(SPECS[:1], FakePool(outcome), max_in_flight=1, on_done=lambda s, p: gather_run_dir(p, tmp_path))
    assert outs[0].attempts == 2 and outs[0].result is not None
    assert outs[0].errors[0].startswith("EngineError: worker payload episode_id='../escape'")
    with pytest.raises(ConfigError):
        schedule(SPECS, FakePool(outcome), max_in_flight=0, on_done=lambda s, p: {})


def test_gathered_files_stay_inside_the_run_directory(tmp_path):
    files = {"events.jsonl": b'{"kind": "episode_started"}\n', "step_001/start.png": b"\x89PNG"}
    res = gather_run_dir({"episode_id": "ep1", "result": {"success": False}, "files": files}, tmp_path)
    assert res == {"success": False, "dir": str(tmp_path / "ep1")}
    assert (tmp_path / "ep1/step_001/start.png").read_bytes() == b"\x89PNG"
    assert (tmp_path / "ep1/events.jsonl").read_bytes() == files["events.jsonl"]
    for bad in ({"../x": b""}, {"/etc/x": b""}, {"a/../../x": b""}, {"a\\..\\x": b""}, {"ok": "not bytes"}):
        with pytest.raises(EngineError):
            gather_run_dir({"episode_id": "ep2", "result": {}, "files": bad}, tmp_path)
    assert not (tmp_path / "ep2").exists() and not (tmp_path.parent / "x").exists()
    with pytest.raises(EngineError, match="exists already"):
        gather_run_dir({"episode_id": "ep1", "result": {}, "files": {}}, tmp_path)
    with pytest.raises(EngineError, match="expected the keys"):
        gather_run_dir({"episode_id": "ep3", "result": {}}, tmp_path)


def test_the_progress_bar_counts_episodes_on_its_stream():
    from novaplan_core.bench.engines import EpisodeOutcome

    out = io.StringIO()
    bar = ProgressBar(2, out)
    bar.update(None)
    bar.update(EpisodeOutcome(SPECS[0], {"success": True, "steps_completed": 1, "steps_total": 1}, 1))
    bar.update(EpisodeOutcome(SPECS[1], None, 2, ("RuntimeError: x", "RuntimeError: x")))
    lines = out.getvalue().splitlines()
    assert len(lines) == 3
    assert lines[1].startswith("[" + "#" * 15 + "." * 15 + "] 1/2 episodes, 1 retried, 0 lost")
    assert "open_drawer seed 1: lost (RuntimeError: x)" in lines[2] and "2/2 episodes, 1 retried, 1 lost" in lines[2]


def test_without_ray_the_engine_fails_with_one_line_naming_the_extra(tmp_path, monkeypatch):
    from novaplan_core.bench.tasks import run_tasks_benchmark

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    with pytest.raises(EngineError) as err:
        run_tasks_benchmark(1, 0, tasks=["open_drawer"], runs_dir=tmp_path, engine="ray", workers=2)
    assert str(err.value) == RAY_MISSING and "\n" not in RAY_MISSING
    assert "pip install 'novaplan-console[ray]'" in RAY_MISSING and "requirements/ray.txt" in RAY_MISSING
    with pytest.raises(ConfigError, match="apply to --engine ray only"):
        run_tasks_benchmark(1, 0, tasks=["open_drawer"], runs_dir=tmp_path, workers=2)
    with pytest.raises(ConfigError, match="known engines"):
        run_tasks_benchmark(1, 0, tasks=["open_drawer"], runs_dir=tmp_path, engine="dask")
    assert list(tmp_path.iterdir()) == []  # nothing ran


def test_the_local_instance_is_started_loopback_only_and_the_switch_restored(monkeypatch):
    from novaplan_core.bench.engines import RAY_CLUSTER_ENV, loopback_only

    monkeypatch.setenv(RAY_CLUSTER_ENV, "1")
    with loopback_only():
        assert os.environ[RAY_CLUSTER_ENV] == "0"  # Ray keeps 127.0.0.1 as the node address
    assert os.environ[RAY_CLUSTER_ENV] == "1"
    monkeypatch.delenv(RAY_CLUSTER_ENV)
    with loopback_only():
        pass
    assert RAY_CLUSTER_ENV not in os.environ


def test_bench_help_lists_the_engine_flags():
    from app.cli import build_parser

    bench = build_parser()._subparsers._group_actions[0].choices["bench"]  # type: ignore[union-attr]
    text = bench.format_help()
    for flag in ("--engine {local,ray}", "--workers WORKERS", "--address ADDR"):
        assert flag in text, flag


def _chosen(run_dir: Path) -> dict:
    """Per step: the rollout chosen, the grasp index and the rollout scores (what a seed determines)."""
    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]
    return {
        "rollouts": [(e["step"], e["rollout_id"]) for e in events
                     if e["kind"] == "decision_made" and e["kind_"] == "choose_rollout"],
        "grasps": [(e["step"], e["index"]) for e in events if e["kind"] == "grasp"],
        "scores": [[s["score"] for s in e["scores"]] for e in events if e["kind"] == "rollouts_scored"],
    }


@pytest.mark.slow
def test_ray_engine_matches_the_local_engine_per_seed(tmp_path):
    pytest.importorskip("ray")
    from novaplan_core.bench.tasks import run_tasks_benchmark
    from novaplan_core.config import NovaPlanConfig, PlannerConfig

    # the cheapest suite episode (one drawer pull), with 2 rollouts where the default generates 4 and 8
    cfg = NovaPlanConfig(planner=PlannerConfig(rollouts_per_proposal=2, execution_rollouts=2))
    local = run_tasks_benchmark(2, 0, tasks=["open_drawer"], runs_dir=tmp_path / "local", cfg=cfg)
    stderr = io.StringIO()
    ray_ = run_tasks_benchmark(2, 0, tasks=["open_drawer"], runs_dir=tmp_path / "ray", cfg=cfg, engine="ray",
                               workers=2, stream=stderr)
    assert ray_["engine"] == {"name": "ray", "workers": 2, "address": None, "retried": [], "lost": []}
    assert local["engine"]["name"] == "local"
    assert [(e["task"], e["seed"]) for e in ray_["episodes"]] == [("open_drawer", 0), ("open_drawer", 1)]
    keys = ("success", "steps_completed", "steps_total", "recoveries", "executed_steps")
    for a, b in zip(local["episodes"], ray_["episodes"], strict=True):
        assert {k: a[k] for k in keys} == {k: b[k] for k in keys}
        ray_dir = Path(b["dir"])
        assert ray_dir.parent == tmp_path / "ray" / "bench_tasks"  # gathered under --runs-dir
        assert (ray_dir / "step_001" / "trajectory.npz").is_file()
        assert _chosen(Path(a["dir"])) == _chosen(ray_dir)
        assert _chosen(ray_dir)["rollouts"]  # the comparison saw a choice
    strip = {k: {f: v for f, v in t.items() if f != "wall_s_per_step"} for k, t in local["tasks"].items()}
    assert strip == {k: {f: v for f, v in t.items() if f != "wall_s_per_step"} for k, t in ray_["tasks"].items()}
    assert Path(ray_["figure"]).is_file()
    assert "2/2 episodes, 0 retried, 0 lost" in stderr.getvalue()


@pytest.mark.slow
def test_a_ray_worker_that_dies_is_retried_once_on_a_real_instance(tmp_path):
    ray = pytest.importorskip("ray")
    from novaplan_core.bench.engines import RayPool, loopback_only, start_ray
    from novaplan_core.config import NovaPlanConfig

    marker = tmp_path / "died_once"

    def die_once_on_seed_1(task: str, seed: int, cfg: NovaPlanConfig) -> dict:
        if seed == 1 and not marker.exists():
            marker.write_text("x")
            os._exit(1)  # the worker process dies: Ray reports a crashed worker, no exception of ours
        return {"episode_id": f"ep_{task}_s{seed}", "result": {"success": True}, "files": {"a/b.txt": b"seed %d" % seed}}

    with loopback_only():
        ray_, n = start_ray(2, None)
        try:
            pool = RayPool(ray_, NovaPlanConfig())
            pool.remote = ray.remote(die_once_on_seed_1).options(num_cpus=1, max_retries=0)
            outs = schedule(SPECS[:3], pool, max_in_flight=n, on_done=lambda s, p: gather_run_dir(p, tmp_path))
        finally:
            ray_.shutdown()
    assert [o.attempts for o in outs] == [1, 2, 1]
    assert len(outs[1].errors) == 1 and "Worker" in outs[1].errors[0]  # e.g. WorkerCrashedError / ActorDiedError
    assert all(o.result is not None for o in outs)
    assert (tmp_path / "ep_open_drawer_s1" / "a" / "b.txt").read_bytes() == b"seed 1"
