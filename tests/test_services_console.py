"""``novaplan console --backends services``: the operator console over the handoff cell and the adapters.

The slow test serves the simulated world over the real contracts in this process (``SimServe``
on free ports) and runs a console in services mode against it; the operator's approvals come
from the session's auto-approve, and the episode is stopped after step 1. The fast tests
check, in a fresh interpreter, that such a console loads no simulator module, and that what
only the simulator offers is refused in one line.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.cli import build_parser, main
from novaplan_core.errors import ConfigError

SERVICES_CONSOLE_IMPORTS = """
import sys
from app.cli import build_parser
from app.console import ConsoleApp
from app.services_console import ServicesEpisode
args = build_parser().parse_args(['console', '--backends', 'services', '--handoff-dir', sys.argv[1]])
app = ConsoleApp(host='127.0.0.1', port=0, autostart=False, api_port=None, runs_root=sys.argv[2],
                 services=ServicesEpisode.from_args(args))
app.start()
try:
    print('SIM', sorted(m for m in sys.modules if m == 'novaplan_core.sim' or m.startswith('novaplan_core.sim.')))
finally:
    app.stop()
"""


def test_a_services_console_loads_no_simulator_module(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-c", SERVICES_CONSOLE_IMPORTS, str(tmp_path / "handoff"),
                           str(tmp_path / "runs")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    said = [line for line in proc.stdout.splitlines() if line.startswith("SIM ")]
    assert said == ["SIM []"], proc.stdout


@pytest.mark.parametrize(("extra", "refused"), [
    (["--inject", "slip@1"], "--inject slip@1: failures are injected into the simulated world"),
    (["--rerun", "out.rrd"], "--rerun out.rrd: the live rerun stream mirrors the simulated world"),
])
def test_what_only_the_simulator_offers_is_refused_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                              extra: list[str], refused: str) -> None:
    code = main(["console", "--backends", "services", "--handoff-dir", str(tmp_path / "handoff"), "--api-port", "-1",
                 "--port", "0", *extra])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith(f"novaplan: error: {refused}"), err


def test_the_observed_arm_stands_where_the_observation_says() -> None:
    from app.console.observed_arm import ObservedArm
    from novaplan_core.robot.kinematics import Fr3Kinematics
    from novaplan_core.robot_model.description import build_arm_model
    from novaplan_core.robot_model.fr3 import HOME_QPOS

    model, _ = build_arm_model()
    arm = ObservedArm(model)
    arm.update(HOME_QPOS, gripper_m=0.02)
    T_base_tcp = Fr3Kinematics(model).fk(HOME_QPOS)
    with arm.lock:
        tcp = arm.data.site_xpos[arm.scene.tcp_site_id].copy()
        fingers = arm.data.qpos[arm.scene.finger_qpos_adr].copy()
    assert np.allclose(tcp, T_base_tcp[:3, 3], atol=1e-9)
    assert np.allclose(fingers, 0.02)
    arm.update(HOME_QPOS, gripper_m=1.0)  # beyond the stroke: clipped to the fingers' range
    assert np.allclose(arm.data.qpos[arm.scene.finger_qpos_adr], model.jnt_range[
        model.joint("finger_left").id, 1])


@pytest.mark.slow
def test_the_services_console_executes_step_1_through_the_handoff(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    from app.console import ConsoleApp
    from app.services_console import ServicesEpisode
    from app.sim_serve.ports import ServePorts
    from app.sim_serve.serve import SimServe
    from tests.helpers import wait_for

    serve = SimServe(handoff_dir=tmp_path / "handoff", task_name="block_stacking", seed=1,
                     ports=ServePorts(video=0, flow=0, hand=0, graspgen=0)).start()
    app = None
    try:
        for env, url in (("NOVAPLAN_VIDEO_SERVER_URL", "video"), ("NOVAPLAN_OBJECT_FLOW_SERVER_URL", "flow"),
                         ("NOVAPLAN_HAND_FLOW_SERVER_URL", "hand"), ("NOVAPLAN_GRASPGEN_ENDPOINT", "graspgen")):
            monkeypatch.setenv(env, serve.urls[url])
        args = build_parser().parse_args(["console", "--backends", "services", "--seed", "1",
                                          "--handoff-dir", serve.urls["handoff"]])
        services = ServicesEpisode.from_args(args)
        app = ConsoleApp(host="127.0.0.1", port=0, seed=1, runs_root=tmp_path / "runs", autostart=False,
                         api_port=None, services=services)
        done: list[int] = []
        app.event_listeners.append(lambda ev: done.append(ev.step) if ev.kind == "step_done" else None)
        app.session.set_auto_approve(True)  # the operator approves every step's defaults
        app.start()
        with pytest.raises(ConfigError, match="no simulated world"):
            _ = app.world
        app.start_episode()
        wait_for(lambda: 1 in done, "step 1 done", alive=lambda: app.episode_running,
                 status=lambda: app.status_text)
        evaluation = services.evaluation()  # read before the stop: the controller's ground truth after step 1
        app.estop()
        assert app.runner is not None
        run = Path(app.runner.log.dir)
        executed_q = np.load(run / "step_001" / "executed.npz")["q"][-1]  # the joints the handoff reported
        mirror = app.mirror

        def posed() -> bool:
            with mirror.lock:
                return bool(np.allclose(mirror.data.qpos[mirror.scene.arm_qpos_adr], executed_q, atol=1e-9))

        wait_for(posed, "the console's robot at the handoff's observed joints", status=lambda: app.status_text)
    finally:
        if app is not None:
            app.stop()
        serve.stop()
    events = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]
    handoffs = [e for e in events if e["kind"] == "handoff" and e["step"] == 1]
    assert len(handoffs) == 1, [e["kind"] for e in events]
    # The simulated controller's ground truth (its evaluator, reporting only): step 1 holds.
    assert evaluation is not None and evaluation["after_step"] == 1 and evaluation["steps_succeeded"] >= 1, evaluation
