"""OpenAICompatibleVLM against the in-process fake server, and the corl2026-v1 output schemas."""

from __future__ import annotations

import copy
import json
import time
from typing import Any

import numpy as np
import pytest

from novaplan_core.backends import schemas
from novaplan_core.backends.openai_vlm import OpenAICompatibleVLM, parse_json_reply, png_data_url
from novaplan_core.backends.protocols import VLM
from novaplan_core.errors import (
    BackendError,
    BackendPayloadError,
    BackendTimeout,
    BackendUnavailable,
    ConfigError,
)
from tests.fakes.openai_fake import Status, closed_port_url, decode_data_url

VALID: dict[str, dict] = {
    "task_structure": {
        "visual_analysis": {"relevant_objects_detected": ["red block", "blue block"],
                            "completed_subtasks": [], "pending_subtasks": ["stack blue on red"]},
        "subtasks": [{"index": 0, "description": "put the blue block on the red block", "target_object": "red block"}],
        "ordering_dependencies": [], "is_coupled": False, "plan_in_advance_allowed": True, "horizon": 1,
        "coupling_reason": "one subtask only", "reasoning": "a single pick and place remains",
    },
    "action_proposals": {
        "phase": "stacking", "dependency_analysis": "the red block is the base", "valid_objects": ["blue block"],
        "proposals": [
            {"action": "Pick up the blue block and place it on the red block.", "track_object": "blue block",
             "reasoning": "the base is free"},
            {"action": "Slide the blue block next to the red block, then lift it on top.",
             "track_object": "blue block", "reasoning": "a safer approach"},
            {"action": schemas.FINISH_ACTION, "track_object": "blue block", "reasoning": "in case it is done"},
        ],
    },
    "rollout_ranking": {"rankings": [
        {"candidate_id": 1, "success": True, "score": 0.9, "reason": "block seated"},
        {"candidate_id": 0, "success": True, "score": 0.3, "reason": "slightly off centre"},
        {"candidate_id": 2, "success": False, "score": 0.2, "reason": "block dropped"},
    ]},
    "state_verification": {"success": True, "reason": "the blue block rests on the red one"},
    "recovery": {
        "recovery_mode": "non_prehensile", "recovery_action": "Push the tipped block upright from its left side.",
        "mode_justification": {"discrepancy_summary": "the block lies on its side", "why_this_mode": "no grasp fits"},
        "annotation": {"enabled": True, "object_name": "blue block",
                       "contact_point_definition": "left face centre, PIXEL: [212, 148]",
                       "edit_spec": {"marker": "solid_red_star", "anchor": "center_of_star_is_contact_point",
                                     "placement": "on the left face"},
                       "annotated_image_png_base64": None},
        "prompt_P": {"enabled": True, "title": "push", "text": "Push gently to the right.\nCONTACT FINGER: index"},
    },
    "legacy_rollout_score": {"confidence": 0.7, "steps_to_goal": 2},
}
N = {"action_proposals": 3, "rollout_ranking": 3}
GRASP_RECOVERY = {
    "recovery_mode": "grasp", "recovery_action": "Re-grasp the block from the top and place it again.",
    "mode_justification": {"discrepancy_summary": "placed 3 cm off", "why_this_mode": "it is graspable"},
    "annotation": {"enabled": False, "object_name": None, "contact_point_definition": None, "edit_spec": None,
                   "annotated_image_png_base64": None},
    "prompt_P": {"enabled": False, "title": None, "text": None},
}


def _edit(name: str, path: tuple, value) -> dict:
    obj = copy.deepcopy(GRASP_RECOVERY if name == "grasp_recovery" else VALID[name])
    target: Any = obj
    for key in path[:-1]:
        target = target[key]
    if value is KeyError:
        del target[path[-1]]
    else:
        target[path[-1]] = value
    return obj


# ---- schemas -------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(VALID))
def test_valid_examples_pass(name):
    assert schemas.validate(VALID[name], name, n=N.get(name)) is VALID[name]


def test_grasp_recovery_passes():
    schemas.validate(GRASP_RECOVERY, "recovery")


REJECTIONS = [
    ("action_proposals", ("proposals",), VALID["action_proposals"]["proposals"][:2], "$.proposals", "exactly 3"),
    ("action_proposals", ("proposals", 1, "action"), "   ", "$.proposals[1].action", "non-empty"),
    ("action_proposals", ("proposals", 2, "action"), "FINISH: hold", "$.proposals[2].action", "FINISH: Hold position"),
    ("action_proposals", ("phase",), KeyError, "$.phase", "missing"),
    ("rollout_ranking", ("rankings", 0, "score"), 0.1, "$.rankings[0].score", ">= 0.3"),
    ("rollout_ranking", ("rankings", 2, "score"), 0.25, "$.rankings[2].score", "<= 0.2"),
    ("rollout_ranking", ("rankings", 0, "score"), 1.5, "$.rankings[0].score", "<= 1.0"),
    ("rollout_ranking", ("rankings", 0, "candidate_id"), -1, "$.rankings[0].candidate_id", ">= 0"),
    ("rollout_ranking", ("rankings", 0, "candidate_id"), 0, "$.rankings[1].candidate_id", "already ranked"),
    ("rollout_ranking", ("rankings", 0, "candidate_id"), 3, "$.rankings[0].candidate_id", "[0, 2]"),
    ("rollout_ranking", ("rankings", 0, "candidate_id"), True, "$.rankings[0].candidate_id", "expected integer"),
    ("rollout_ranking", ("rankings",), VALID["rollout_ranking"]["rankings"][:2], "$.rankings", "exactly 3"),
    ("state_verification", ("confidence",), 0.9, "$.confidence", "unexpected key"),
    ("state_verification", ("success",), "yes", "$.success", "expected boolean, got str 'yes'"),
    ("task_structure", ("is_coupled",), True, "$.is_coupled", "must be false"),
    ("task_structure", ("horizon",), -1, "$.horizon", ">= 0"),
    ("task_structure", ("horizon",), 1.5, "$.horizon", "expected integer"),
    ("task_structure", ("subtasks", 0, "index"), "0", "$.subtasks[0].index", "expected integer"),
    ("recovery", ("recovery_mode",), "push", "$.recovery_mode", "one of ['grasp', 'non_prehensile']"),
    ("recovery", ("notes",), "extra", "$.notes", "unexpected key"),
    ("recovery", ("annotation", "contact_point_definition"), "left face", "$.annotation.contact_point_definition",
     "PIXEL"),
    ("recovery", ("annotation", "edit_spec", "marker"), "arrow", "$.annotation.edit_spec.marker", "solid_red_star"),
    ("recovery", ("prompt_P", "text"), "Push it.", "$.prompt_P.text", "CONTACT FINGER"),
    ("recovery", ("prompt_P", "text"), "CONTACT FINGER: elbow", "$.prompt_P.text", "CONTACT FINGER"),
    ("grasp_recovery", ("annotation", "enabled"), True, "$.annotation.enabled", "grasp mode needs false"),
    ("grasp_recovery", ("prompt_P", "title"), "t", "$.prompt_P.title", "grasp mode needs null"),
    ("legacy_rollout_score", ("confidence",), float("nan"), "$.confidence", "expected number"),
]


@pytest.mark.parametrize(("name", "path", "value", "where", "why"), REJECTIONS)
def test_rejections_name_the_path(name, path, value, where, why):
    schema = "recovery" if name == "grasp_recovery" else name
    with pytest.raises(BackendPayloadError) as err:
        schemas.validate(_edit(name, path, value), schema, n=N.get(schema))
    assert f"{where}:" in str(err.value) and why in str(err.value), str(err.value)
    assert schema in str(err.value) and schemas.CONTRACT_VERSION in str(err.value)


def test_schema_errors_and_finish():
    with pytest.raises(ConfigError, match="unknown VLM schema"):
        schemas.schema_for("nope")
    with pytest.raises(ConfigError, match="no counted list"):
        schemas.schema_for("state_verification", n=2)
    with pytest.raises(BackendPayloadError, match=r"\$: expected object, got list"):
        schemas.validate([], "state_verification")
    assert schemas.schema_for("rollout_ranking", n=4)["properties"]["rankings"]["maxItems"] == 4
    assert "maxItems" not in schemas.SCHEMAS["rollout_ranking"]["properties"]["rankings"]  # the copy is private
    assert schemas.is_finish(" FINISH: Hold position ") and not schemas.is_finish("Hold position")


def test_parse_json_reply_variants():
    assert parse_json_reply('```json\n{"a": 1}\n```') == {"a": 1}
    assert parse_json_reply('<think>hmm {no}</think>\n{"a": 2}') == {"a": 2}
    assert parse_json_reply('Sure! {"a": 3} Hope this helps.') == {"a": 3}
    with pytest.raises(BackendPayloadError, match="not valid JSON"):
        parse_json_reply("{'a': 1}")
    with pytest.raises(BackendPayloadError, match="empty"):
        parse_json_reply("  ")


# ---- client --------------------------------------------------------------------------------------------------

def _images() -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)]


@pytest.fixture()
def fake(openai_fake_server):
    openai_fake_server.reset()
    return openai_fake_server


def _vlm(fake, **kw) -> OpenAICompatibleVLM:
    kw = {"base_url": fake.url, "model": "fake-vlm", "api_key": "test", "timeout_s": 5, **kw}
    return OpenAICompatibleVLM(**kw)


def test_round_trip_two_images(fake):
    vlm = _vlm(fake)
    assert isinstance(vlm, VLM)
    fake.chat_default = VALID["state_verification"]
    imgs = _images()
    out = vlm.complete_json("Did the blue block end on the red one?", imgs, schemas.schema_for("state_verification"),
                            system="You check robot steps.")
    assert out == VALID["state_verification"]
    (req,) = fake.chat_requests
    assert req["model"] == "fake-vlm" and req["response_format"] == {"type": "json_object"}
    assert req["messages"][0] == {"role": "system", "content": "You check robot steps."}
    parts = req["messages"][1]["content"]
    urls = [p["image_url"]["url"] for p in parts if p["type"] == "image_url"]
    assert len(urls) == 2 and all(u.startswith("data:image/png;base64,") for u in urls)
    assert [im.shape for im in req["_images"]] == [(48, 64, 3), (30, 40, 3)]
    assert all(np.array_equal(a, b) for a, b in zip(req["_images"], imgs))  # lossless, RGB order kept
    text = parts[0]["text"]
    assert text.startswith("Did the blue block") and '"additionalProperties":false' in text


def test_fenced_reply_and_counted_schema(fake):
    fake.chat_default = "```json\n" + json.dumps(VALID["rollout_ranking"]) + "\n```"
    out = _vlm(fake).complete_json("rank", _images()[:1], schemas.schema_for("rollout_ranking", n=3))
    assert [r["candidate_id"] for r in out["rankings"]] == [1, 0, 2]
    assert "x-novaplan-count" not in fake.chat_requests[0]["messages"][1]["content"][0]["text"]


def test_retry_once_on_malformed_json(fake):
    fake.chat_script = ['{"success": true, "reason": ', VALID["state_verification"]]
    out = _vlm(fake).complete_json("check", [], schemas.schema_for("state_verification"))
    assert out == VALID["state_verification"] and len(fake.chat_requests) == 2
    follow = fake.chat_requests[1]["messages"]
    assert follow[2] == {"role": "assistant", "content": '{"success": true, "reason": '}
    assert follow[3]["role"] == "user" and "not valid JSON" in follow[3]["content"]


def test_retry_once_on_schema_violation_names_path(fake):
    bad = copy.deepcopy(VALID["rollout_ranking"])
    bad["rankings"][0]["score"] = 0.1
    fake.chat_script = [bad, VALID["rollout_ranking"]]
    out = _vlm(fake).complete_json("rank", [], schemas.schema_for("rollout_ranking", n=3))
    assert out == VALID["rollout_ranking"]
    assert "$.rankings[0].score" in fake.chat_requests[1]["messages"][-1]["content"]


def test_always_invalid_raises_after_one_retry(fake):
    fake.chat_default = "I think the block is on top."
    with pytest.raises(BackendPayloadError, match="'fake-vlm'.*corrective retry.*not valid JSON") as err:
        _vlm(fake).complete_json("check", [], schemas.schema_for("state_verification"))
    assert fake.url in str(err.value) and len(fake.chat_requests) == 2


def test_timeout(fake):
    fake.chat_delay_s = 6.0
    t0 = time.monotonic()
    with pytest.raises(BackendTimeout, match=r"did not answer within 0.3 s") as err:
        _vlm(fake, timeout_s=0.3, max_retries=0).complete_json("x", [], schemas.schema_for("state_verification"))
    assert time.monotonic() - t0 < 5.0 and fake.url in str(err.value)  # cut at 0.3 s, long before the 6 s answer


def test_unreachable():
    url = closed_port_url()
    vlm = OpenAICompatibleVLM(base_url=url, model="m", api_key="k", timeout_s=2, max_retries=0)
    with pytest.raises(BackendUnavailable, match="unreachable") as err:
        vlm.complete_json("x", [], schemas.schema_for("state_verification"))
    assert url in str(err.value)


def test_server_errors_after_retries(fake):
    fake.chat_default = Status(500, "engine crashed")
    with pytest.raises(BackendError, match="HTTP 500 after 1 retries: engine crashed") as err:
        _vlm(fake, max_retries=1).complete_json("x", [], schemas.schema_for("state_verification"))
    assert type(err.value) is BackendError and len(fake.chat_requests) == 2


def test_transient_500_is_retried(fake):
    fake.chat_script = [Status(503), VALID["state_verification"]]
    assert _vlm(fake, max_retries=2).complete_json("x", [], schemas.schema_for("state_verification"))["success"]


def test_unknown_model_and_bad_key(fake):
    with pytest.raises(BackendError, match="HTTP 404.*model 'no-such-model'"):
        _vlm(fake, model="no-such-model").complete_json("x", [], schemas.schema_for("state_verification"))
    with pytest.raises(BackendError, match="HTTP 401.*check the API key"):
        _vlm(fake, api_key="bad-key").complete_json("x", [], schemas.schema_for("state_verification"))


def test_env_fallbacks(monkeypatch):
    for var in ("NOVAPLAN_VLM_BASE_URL", "OPENAI_BASE_URL", "NOVAPLAN_VLM_MODEL", "NOVAPLAN_VLM_API_KEY",
                "OPENAI_API_KEY"):
        monkeypatch.delenv(var, raising=False)
    with pytest.raises(ConfigError, match="NOVAPLAN_VLM_MODEL"):
        OpenAICompatibleVLM()
    monkeypatch.setenv("OPENAI_BASE_URL", "http://127.0.0.1:9/v1")
    monkeypatch.setenv("NOVAPLAN_VLM_MODEL", "qwen-vl")
    monkeypatch.setenv("OPENAI_API_KEY", "sk-env")
    cfg = OpenAICompatibleVLM().config
    assert (cfg.base_url, cfg.model, cfg.api_key) == ("http://127.0.0.1:9/v1", "qwen-vl", "sk-env")
    assert "sk-env" not in repr(cfg)
    monkeypatch.setenv("NOVAPLAN_VLM_BASE_URL", "http://127.0.0.1:10/v1")
    assert OpenAICompatibleVLM(api_key=None).config.base_url == "http://127.0.0.1:10/v1"
    monkeypatch.delenv("OPENAI_API_KEY")
    assert OpenAICompatibleVLM().config.api_key == "EMPTY"
    with pytest.raises(ConfigError, match="response_format"):
        OpenAICompatibleVLM(response_format="yaml")


def test_image_checks():
    assert png_data_url(np.zeros((2, 3, 3), np.uint8)).startswith("data:image/png;base64,")
    assert decode_data_url(png_data_url(np.full((2, 3, 3), 7, np.uint8))).shape == (2, 3, 3)
    for bad in (np.zeros((4, 4), np.uint8), np.zeros((4, 4, 3), np.float32), np.zeros((4, 4, 4), np.uint8)):
        with pytest.raises(ConfigError, match=r"\(H, W, 3\) uint8"):
            png_data_url(bad)
