"""Decision requests, validation and the operator mailbox."""

import threading

import pytest

from novaplan_core.errors import ConfigError
from novaplan_core.supervisor import AutoSupervisor, Decision, DecisionRequest, OperatorSession


def _request():
    return DecisionRequest(kind="choose_rollout", step=1, summary="pick", default=Decision("approve", 2),
                           payload={"rollout_ids": [0, 1, 2, 3]})


def test_auto_supervisor_returns_default():
    assert AutoSupervisor().decide(_request()) == Decision("approve", 2)


def test_invalid_decisions_name_the_choices():
    with pytest.raises(ConfigError, match=r"'execute' is not valid for choose_rollout; allowed: \('approve'"):
        _request().validate(Decision("execute"))
    with pytest.raises(ConfigError, match=r"rollout_id=7 is not a candidate; candidates: \[0, 1, 2, 3\]"):
        _request().validate(Decision("pick", 7))


def test_operator_session_blocks_until_submit():
    session = OperatorSession()
    seen = []
    session.listeners.append(seen.append)
    answer = {}
    t = threading.Thread(target=lambda: answer.setdefault("d", session.decide(_request())))
    t.start()
    for _ in range(100):
        if session.pending is not None:
            break
        threading.Event().wait(0.01)
    assert session.pending is not None and session.pending.step == 1
    with pytest.raises(ConfigError):
        session.submit(Decision("pick", 9))
    session.submit(Decision("pick", 3))
    t.join(timeout=5)
    assert answer["d"] == Decision("pick", 3)
    assert seen[0] is not None and seen[-1] is None
    with pytest.raises(ConfigError, match="no decision is pending"):
        session.submit(Decision("approve"))


def test_abort_answers_pending_and_future_requests():
    session = OperatorSession()
    out = []
    t = threading.Thread(target=lambda: out.append(session.decide(_request())))
    t.start()
    threading.Event().wait(0.05)
    session.abort()
    t.join(timeout=5)
    assert out[0].action == "abort"
    assert session.decide(_request()).action == "abort"
