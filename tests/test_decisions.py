"""Every decision point's override: validated, and it changes what the loop executes (ground truth in metres)."""

import dataclasses
import json

import mujoco
import numpy as np
import pytest

from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import ConfigError
from novaplan_core.planning import decisions
from novaplan_core.planning.annotate import STAR_RED, draw_contact_star
from novaplan_core.planning.loop import EpisodeRunner
from novaplan_core.planning.postprocess import RecoveryPlan
from novaplan_core.planning.verification import Verdict
from novaplan_core.sim.injection import parse_injections
from novaplan_core.sim.star_reader import find_star, pixel_surface_point
from novaplan_core.sim.tasks import make_task
from novaplan_core.sim.world import SimWorld
from novaplan_core.supervisor import Decision, DecisionRequest
from novaplan_core.types import Proposal


class Scripted:
    """Answers chosen decision kinds with a function of the request; defaults elsewhere. Records all."""

    def __init__(self, **answers):
        self.answers = answers
        self.seen: list[tuple[DecisionRequest, Decision]] = []

    def decide(self, request: DecisionRequest) -> Decision:
        fn = self.answers.get(request.kind)
        d = fn(request) if fn is not None else None
        d = d if d is not None else request.default
        self.seen.append((request, d))
        return d


def _events(runner):
    return [json.loads(line) for line in (runner.log.dir / "events.jsonl").read_text().splitlines()]


# -- validation (no simulation) ----------------------------------------------------------------

def test_proposal_edit_validation():
    known = {"red block", "blue block"}.__contains__
    current = [Proposal("put the blue block on the red block", "blue block", target_object="red block")]
    req = decisions.proposal_request(1, current, "greedy", ["block_red", "block_blue"], known)
    ok = Decision("edit", data={"proposals": [{"action": "stack blue on red", "track_object": "blue block",
                                               "target_object": "red block"}], "mode": "strategic"})
    assert req.validate(ok) is ok
    new, mode = decisions.edited_proposals(ok, current, "greedy", known)
    assert mode == "strategic" and new[0].action == "stack blue on red" and new[0].target_object == "red block"
    for bad, needle in (({"proposals": []}, "1..8"), ({"proposals": [{"action": " ", "track_object": "red block"}]},
                        "non-empty"), ({"proposals": [{"action": "x", "track_object": "green block"}]},
                        "'green block' is not an object"), ({"mode": "eager"}, "'eager' is not a planning mode"),
                        ({"proposals": ["x"]}, "must be an object")):
        with pytest.raises(ConfigError, match=needle):
            req.validate(Decision("edit", data=bad))
    with pytest.raises(ConfigError, match="allowed"):
        req.validate(Decision("pick"))


def test_flow_and_verification_and_more_validation():
    record = {"selected_flow": "object", "reason": "smooth", "object_flow": {"valid": False, "reason": "lost"}}
    req = decisions.flow_request(1, 3, record, hand_possible=False)
    with pytest.raises(ConfigError, match="not valid \\(lost\\)"):
        req.validate(Decision("force_object"))
    with pytest.raises(ConfigError, match="no hand estimator"):
        req.validate(Decision("force_hand"))
    v = Verdict(True, "within 0.4 cm", 0.004)
    assert decisions.verified(v, Decision("override_failure")).success is False
    assert decisions.verified(v, Decision("confirm")) is v
    assert "operator override" in decisions.verified(Verdict(False, "off"), Decision("override_success")).reason


def test_recovery_edit_moves_the_star_and_keeps_the_finger_last():
    rgb = np.zeros((48, 64, 3), np.uint8)
    obs = type("O", (), {"rgb": rgb, "intrinsics": type("K", (), {"width": 64, "height": 48})()})()
    plan = RecoveryPlan("non_prehensile", "push it", contact_px=(10.0, 10.0), finger="index",
                        contact_definition="the left side, PIXEL: [10, 10]",
                        video_prompt="One push.\nCONTACT FINGER: index", annotated=draw_contact_star(rgb, (10, 10)))
    req = decisions.recovery_request(2, 1, plan, obs)
    d = Decision("edit", data={"contact_px": [40, 30], "finger": "middle"})
    req.validate(d)
    new = decisions.edited_recovery(d, plan, obs)
    assert new.contact_px == (40.0, 30.0) and new.contact_definition.endswith("PIXEL: [40, 30]")
    assert new.video_prompt.endswith("CONTACT FINGER: middle") and new.finger == "middle"
    u, v = find_star(new.annotated)
    assert abs(u - 40) < 1.0 and abs(v - 30) < 1.0  # the star is drawn where the operator put it
    for bad, needle in (({"contact_px": [64, 0]}, "outside the 64x48"), ({"finger": "toe"}, "not a contact finger"),
                        ({"mode": "kick"}, "not a recovery mode"), ({"contact_px": "here"}, r"\[u, v\]")):
        with pytest.raises(ConfigError, match=needle):
            req.validate(Decision("edit", data=bad))
    assert decisions.edited_recovery(Decision("edit", data={"mode": "grasp"}), plan, obs).mode == "grasp"


def test_simulated_video_model_reads_the_star_from_pixels():
    """The star's pixel, cast into the scene, lands on the block face it was drawn on (mm)."""
    world = SimWorld(0)
    world.reset(0)
    obs = world.observe()
    scene, data = world.scene, world.data
    body = scene.object_body_ids["block_red"]
    centre = data.xpos[body]
    T_cw = np.linalg.inv(scene.T_world_cam)
    pc = T_cw[:3, :3] @ centre + T_cw[:3, 3]
    K = obs.intrinsics
    uv = (K.fx * pc[0] / pc[2] + K.cx, K.fy * pc[1] / pc[2] + K.cy)
    star = draw_contact_star(obs.rgb, uv)
    found = find_star(star)
    assert found is not None and np.hypot(found[0] - uv[0], found[1] - uv[1]) < 1.0
    hit = pixel_surface_point(world.model, data, found, K, scene.T_world_cam)
    assert hit is not None
    # the ray through the block's centre pixel meets the block's surface: inside its box, on a face (1 mm)
    local = data.xmat[body].reshape(3, 3).T @ (hit - centre)
    half = 0.0254
    assert np.all(np.abs(local) <= half + 0.001) and abs(np.max(np.abs(local)) - half) < 0.001, local
    assert STAR_RED == (255, 0, 0)
    _ = mujoco  # the scene is MuJoCo's


# -- overrides change what is executed (simulated FR3, ground truth) ----------------------------

@pytest.mark.slow
def test_edited_proposal_forced_hand_flow_and_picked_grasp_are_executed(tmp_path):
    picked = {}

    def pick_second(req):
        top = req.payload["top"]
        picked["index"] = top[1]["index"]
        return Decision("pick", data={"grasp_index": top[1]["index"]}, note="test: second best")

    sup = Scripted(
        review_proposal=lambda req: Decision("edit", data={"proposals": [
            {"action": "Pick up the blue block and put it on top of the red block.", "track_object": "blue block",
             "target_object": "red block"}]}),
        choose_flow=lambda req: Decision("force_hand", note="test"),
        choose_grasp=pick_second,
    )
    choices = []
    runner = EpisodeRunner(SimWorld(0), make_task("block_stacking", 0), sup, NovaPlanConfig(), runs_root=tmp_path,
                           seed=0, listeners=[lambda ev: choices.append(ev.data["grasp_choice"])
                                              if ev.kind == "grasps_proposed" else None])
    res = runner.run(max_steps=1)
    assert res.error is None, res.error
    log = _events(runner)
    prop = next(e for e in log if e["kind"] == "proposal")
    assert prop["action"] == "Pick up the blue block and put it on top of the red block."
    switch = next(e for e in log if e["kind"] == "flow_switch")
    assert switch["selected_flow"] == "hand" and switch["forced_by_operator"]
    meta = json.loads((runner.log.dir / "step_001/execution_step/execution_step.json").read_text())
    assert meta["selected_flow"] == "hand"  # the executed trajectory is the hand trajectory
    grasp = next(e for e in log if e["kind"] == "grasp")
    assert grasp["method"] == "operator" and grasp["index"] == picked["index"]
    cand = choices[-1].candidates.grasp(picked["index"]).T_world_tcp
    # the executed TCP path passes through the picked candidate's grasp position (mm)
    executed = np.load(runner.log.dir / "step_001/trajectory.npz")["Ts_world_tcp"][:, :3, 3]
    assert np.min(np.linalg.norm(executed - cand[:3, 3], axis=1)) < 0.005


@pytest.mark.slow
def test_moved_star_moves_the_contact_of_the_generated_push(tmp_path):
    """misplace@1, then the operator moves the star sideways along the block face: the imagined push touches there."""
    moved = {}

    def move_star(req):
        if req.payload["mode"] != "non_prehensile":
            return None
        u, v = req.payload["contact_px"]
        moved["planner"], moved["operator"] = (u, v), (u, v + 6.0)
        return Decision("edit", data={"contact_px": [u, v + 6.0]}, note="test: move the star")

    rollouts, states = [], {}

    def listen(ev):
        if ev.kind == "rollouts_scored":
            rollouts.append((ev.step, ev.data.get("proposal")))
        if ev.kind == "observation":
            states[ev.step] = runner.world.copy_data()  # the scene the step starts from

    sup = Scripted(review_recovery=move_star)
    runner = EpisodeRunner(SimWorld(2), make_task("block_stacking", 2), sup, NovaPlanConfig(), runs_root=tmp_path,
                           seed=2, injections=parse_injections(["misplace@1"]), listeners=[listen])
    runner.run(max_steps=2)
    assert "operator" in moved, "the misplaced block should have asked for a push recovery"
    step2 = [p for s, p in rollouts if s == 2]
    assert step2 and step2[0].mode == "non_prehensile"
    assert step2[0].contact_px == moved["operator"]
    u, v = find_star(step2[0].first_frame)
    assert np.hypot(u - moved["operator"][0], v - moved["operator"][1]) < 1.0
    truth = json.loads((runner.log.dir / "step_002/sidecar_truth.json").read_text())
    world = runner.world
    hit = pixel_surface_point(world.model, states[2], moved["operator"], world.scene.intrinsics, world.scene.T_world_cam)
    assert hit is not None
    clean = [t["motion"] for t in truth if t.get("flaw") is None and "contact_point_world" in t.get("motion", {})]
    assert clean
    lateral = []
    for m in clean:
        u = np.array([*m["push_direction_world"], 0.0])
        side = np.cross([0.0, 0.0, 1.0], u / np.linalg.norm(u))
        lateral.append(abs(float((np.array(m["contact_point_world"]) - hit) @ side)))
    # every clean push goes along the line through the operator's star (lateral offset within 3 mm)
    assert np.median(lateral) < 0.003, lateral


@pytest.mark.slow
def test_bounded_recovery_pauses_for_the_operator_who_may_grant_one_more(tmp_path):
    """max 1 attempt per step: the 2nd attempt asks first (headless it would abort); granted, the episode goes on."""
    asked = []
    verdicts = []

    def recovery(req):
        if req.payload["exhausted"]:
            asked.append(req.payload["attempt"])
            return Decision("approve", note="test: one more")
        return None

    def verification(req):
        verdicts.append(req.step)
        # the first step and its first re-do are declared failed; then the operator confirms
        return Decision("override_failure", note="test: say it failed") if len(verdicts) <= 2 else None

    sup = Scripted(confirm_verification=verification, review_recovery=recovery)
    base = NovaPlanConfig()
    cfg = dataclasses.replace(base, planner=dataclasses.replace(base.planner, max_recovery_attempts=1,
                                                                rollouts_per_proposal=2))
    runner = EpisodeRunner(SimWorld(0), make_task("block_stacking", 0), sup, cfg, runs_root=tmp_path, seed=0)
    res = runner.run()
    # the first step was declared failed twice: attempt 1 (the step again) ran unasked, attempt 2 waited
    # for the operator's grant; then the tower was built (ground truth): 3 steps and 2 re-dos executed
    assert asked == [2], (res.error, res.executed_steps)
    assert res.executed_steps == 5 and res.error is None and res.success
    req = next(r for r, _ in sup.seen if r.kind == "review_recovery" and r.payload["exhausted"])
    assert req.default.action == "abort" and "1 recovery attempts used" in req.summary


def test_pause_holds_the_motion_at_its_tick_until_resumed(tmp_path):
    import threading
    import time

    events = []
    runner = EpisodeRunner(SimWorld(0), make_task("block_stacking", 0), Scripted(), NovaPlanConfig(),
                           runs_root=tmp_path, seed=0, listeners=[events.append])
    tick = runner._pacer(1)
    runner.paused.set()
    t = threading.Thread(target=tick, args=(0.0,), daemon=True)
    t.start()
    time.sleep(0.3)
    assert t.is_alive()  # held: the controller's next physics step waits for this tick
    runner.paused.clear()
    t.join(timeout=2.0)
    assert not t.is_alive()
    resumed = next(e for e in events if e.kind == "resumed")
    assert resumed.data == {} and any(e.kind == "paused" for e in events)
    logged = [json.loads(line) for line in (runner.log.dir / "events.jsonl").read_text().splitlines()]
    held = next(e for e in logged if e["kind"] == "resumed")["held_s"]
    assert 0.25 < held < 2.0
    runner.log.close()
