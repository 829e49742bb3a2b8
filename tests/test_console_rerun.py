"""The console streams its episode live to rerun: one executed step read back from the .rrd."""

import json
import socket
import time
from pathlib import Path

import pytest

from app.console_rerun import ConsoleRerunStream, sink_kwargs
from novaplan_core.errors import ConfigError
from tests.test_recording import read_rrd, rows

STEP_TIMEOUT_S = 600.0
"""Longest wait for the console's first verified step, seconds (CPU rendering, 2 cores)."""


def test_sink_forms():
    assert sink_kwargs("spawn") == {"spawn": True}
    assert sink_kwargs("rerun+http://127.0.0.1:9876/proxy") == {"url": "rerun+http://127.0.0.1:9876/proxy"}
    assert sink_kwargs("out/live.rrd") == {"path": "out/live.rrd"}
    with pytest.raises(ConfigError, match="'viewer': give 'spawn'"):
        sink_kwargs("viewer")


@pytest.mark.slow
def test_console_streams_an_executed_step_to_rerun(tmp_path: Path) -> None:
    from app.console import ConsoleApp

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    app = ConsoleApp(host="127.0.0.1", port=port, task_name="block_stacking", seed=0, runs_root=tmp_path / "runs",
                     autostart=False, realtime_factor=0.0, api_port=None)
    stream = ConsoleRerunStream(app, str(tmp_path / "live.rrd"))
    verified = []
    app.event_listeners.append(lambda ev: verified.append(ev.step) if ev.kind == "verified" else None)
    try:
        app.session.set_auto_approve(True)
        app.start()
        app.start_episode()
        deadline = time.monotonic() + STEP_TIMEOUT_S
        while not verified and app.episode_running and time.monotonic() < deadline:
            time.sleep(0.5)
        assert verified, f"no step verified; status: {app.status_text}"
        app.estop()
    finally:
        app.stop()
        stream.close()
    rrd = read_rrd(tmp_path / "live.rrd")
    for entity in ("world/camera/depth", "world/points", "world/grasps/chosen", "world/robot/fr3_link4/mesh",
                   "decisions", "episode"):
        assert entity in rrd, f"{entity} not streamed; has {sorted(rrd)}"
    assert app.runner is not None
    run = app.runner.log.dir
    logged: list[dict] = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]
    made = [e for e in logged if e["kind"] == "decision_made" and e["step"] == 1]
    texts = [str(v[0]) for _, v in rows(rrd, "decisions", "TextLog:text")]  # type: ignore[index]
    # every decision of step 1 the console's session answered is in the live recording as text
    assert len(made) >= 5 and all(any(e["kind_"] in t and e["action"] in t for t in texts) for e in made), texts
    ticks = [i for i, _ in rows(rrd, "world/robot/tcp", "Transform3D:translation") if i.get("step") == 1]
    assert len(ticks) > 20  # the arm streamed while it moved
