"""Malformed query payloads (hypothesis): every one is refused with a reason, nothing escapes, estop stops.

First the daemon's query handler alone (``DaemonServer``'s handler with the real controller behind it, no
network: thousands of cases in seconds), then a short burst against a running daemon over zenoh (the
campaign's ``fuzzed_payloads`` sends 10 000).
"""
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

from campaign.fuzz import fuzz_daemon, generate, malformed  # noqa: E402

from beltarmd.control.controller import Controller  # noqa: E402
from beltarmd.control.operating_modes import Mode  # noqa: E402
from beltarmd.control.supervisor import GoalSupervisor  # noqa: E402
from beltarmd.io.zenoh_interface import QUERIES, DaemonServer, QueryAdmission, payload_problem  # noqa: E402


class FakeQuery:
    key_expr = "beltarm/arm1/x"

    def __init__(self, payload: bytes):
        self.payload = type("P", (), {"to_bytes": lambda _self: payload})()
        self.replies = []

    def reply(self, key_expr, text, encoding=None):
        self.replies.append(json.loads(text))

    def drop(self):
        self.dropped = True


@pytest.fixture
def handlers(arm):
    supervisor = GoalSupervisor(Controller(arm))
    supervisor.handle("enable", {})
    assert supervisor.law.mode is Mode.HOLD
    server = DaemonServer.__new__(DaemonServer)          # the handlers without a session
    server.admission = QueryAdmission(1e9)
    server._answer = lambda name, args, respond: respond(supervisor.handle(name, args))
    return supervisor, {name: server._make_handler(name) for name in QUERIES}


def test_every_malformed_payload_is_refused_with_a_reason(handlers, arm):
    supervisor, handler = handlers
    lower, upper = arm.joint_lower_rad, arm.joint_upper_rad
    keys = [q for q in QUERIES if q not in ("estop", "run")]   # run needs the daemon's library (below)
    cases = generate(keys, {q: malformed(q, lower, upper) for q in keys}, 3000)
    for name, payload in cases:
        q = FakeQuery(payload)
        handler[name](q)
        assert len(q.replies) == 1, (name, payload)
        reply = q.replies[0]
        assert reply["ok"] is False and reply["reason"], (name, payload, reply)
        assert "internal error" not in reply["reason"], (name, payload, reply)
    assert supervisor.law.mode is Mode.HOLD and supervisor.goal is None


def test_estop_stops_whatever_its_payload(handlers):
    supervisor, handler = handlers
    for payload in (b"\xff\xfe", b"[1, 2]", b'{"reason": 7}', b'{"force": true}', b"{" * 100000):
        q = FakeQuery(payload)
        handler["estop"](q)
        assert q.replies[0]["ok"] and q.replies[0]["payload_ignored"], q.replies
        assert supervisor.law.mode is Mode.FAULT


@pytest.mark.parametrize("name, args, why", [
    ("goto", {"joint_angle": [0, 0, 0, 0], "duration_s": 2}, "unknown field"),
    ("goto", {"joint_angle": "0000"}, "must be a list"),
    ("run", {"trajectory": "x", "feedforward": "no"}, "must be a bool"),
    ("enable", {"client": 3}, "must be a str"),
])
def test_payload_problem_names_the_field(name, args, why):
    assert why in payload_problem(name, args)


def test_a_string_or_bools_are_no_joint_angles(handlers):
    supervisor, handler = handlers
    for joint_angle in ([True, False, False, False], [[0.1], 0, 0, 0], [10 ** 400, 0, 0, 0]):
        q = FakeQuery(json.dumps({"joint_angle": joint_angle}).encode())
        handler["goto"](q)
        assert q.replies[0]["ok"] is False and "joint" in q.replies[0]["reason"], q.replies
    assert supervisor.goal is None


def test_fuzz_against_a_running_daemon(tmp_path):
    from campaign.scenarios import Campaign, _home
    campaign = Campaign(tmp_path)
    try:
        rig = campaign.rig
        _home(campaign, rig)
        out = fuzz_daemon(rig, examples=600, estop_examples=30)
        assert not out["failures"], out["failures"][:3]
        assert out["mode_after"] == "HOLD" and not out["new_goal"] and out["tracebacks"] == 0
        assert out["cases"] == 600 and out["estop_cases"] == 30
    finally:
        campaign.close()
