"""The zenoh interface: session config, the state encoding, queries and liveliness between a DaemonServer
and the Client (a stand-in answers; no control loop)."""
import json
import socket
import threading
import time

import numpy as np
import pytest

from beltarmd.description.sections import plain
from beltarmd.client import Client, ClientError, NoReply
from beltarmd.errors import ConfigError
from beltarmd.control.record import STATE_VERSION
from beltarmd.io.zenoh_interface import STATE_DTYPE, STATE_ENCODING, DaemonServer, decode_state, session_config


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def test_session_config_keeps_multicast_off_and_endpoints_explicit(config):
    conf = session_config(config.zenoh, listen=["tcp/127.0.0.1:7999"])
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(conf.get_json("mode")) == "peer"
    with pytest.raises(ConfigError, match="only tcp"):
        session_config(config.zenoh, connect=["udp/224.0.0.224:7446"])
    with pytest.raises(ConfigError, match="multicast"):
        session_config({**plain(config.zenoh), "multicast_scouting": True})


def state_record(stamp_ns=0, seq=1, tick=0, mode=1) -> np.ndarray:
    rec = np.zeros(1, STATE_DTYPE)
    rec["version"] = STATE_VERSION
    rec["stamp_ns"], rec["seq"], rec["tick"], rec["mode"] = stamp_ns, seq, tick, mode
    rec["joint_angle"] = [0.1, -0.2, 0.3, -0.4]
    rec["motor_torque_cmd"] = [6.0, -6.0, 0.5, 0.0]
    return rec


def test_state_message_decodes_by_field_and_refuses_another_layout():
    rec = state_record(123456789, 1, 42, 2)
    rec["flags"], rec["goal_id"], rec["overruns"] = 0b101, 7, 3
    rec["jitter_us"], rec["compute_p99_us"] = 12.5, 90.0
    payload = rec.tobytes()
    assert len(payload) == STATE_DTYPE.itemsize == 578
    s = decode_state(payload)
    assert s["version"] == STATE_VERSION == 3
    assert s["stamp_ns"] == 123456789 and s["seq"] == 1 and s["tick"] == 42 and s["mode"] == "MOVING"
    assert s["flags"] == 5 and s["goal_id"] == 7 and s["overruns"] == 3
    assert s["joint_angle"] == [0.1, -0.2, 0.3, -0.4]            # float64: exactly what the controller had
    assert s["motor_torque_cmd"] == [6.0, -6.0, 0.5, 0.0]
    assert s["jitter_us"] == 12.5 and s["compute_p99_us"] == 90.0
    with pytest.raises(ValueError, match="577 bytes.*578 bytes"):
        decode_state(payload[:-1])
    with pytest.raises(ValueError, match="version 2 and 578 bytes.*version 3 of 578"):
        decode_state(b"\x02\x00" + payload[2:])
    assert str(STATE_ENCODING) == "application/octet-stream;beltarm.state.v3"


def test_queries_state_and_client_liveliness(config):
    endpoint = free_endpoint()
    asked, gone = [], []

    def answer(name, args, respond):
        asked.append((name, args))
        respond({"ok": False, "reason": "test refuses goto"} if name == "goto" else {"ok": True, "mode": "HOLD"})

    server = DaemonServer(config, answer, gone.append, listen=[endpoint])
    try:
        client = Client(endpoint, arm_id=config.arm_id, timeout_s=2.0, client_id="tester", raise_refused=False)
        assert client.status() == {"ok": True, "mode": "HOLD"}
        reply = client.goto([0.1, 0.2, 0.3, 0.4])
        assert reply == {"ok": False, "reason": "test refuses goto"}
        # fire and forget: no dead-man (the id rides along: the daemon keeps its last answer for this client)
        assert asked[-1] == ("goto", {"client": "tester", "joint_angle": [0.1, 0.2, 0.3, 0.4]})
        client.goto([0.1, 0.2, 0.3, 0.4], deadman=True)
        assert asked[-1] == ("goto", {"joint_angle": [0.1, 0.2, 0.3, 0.4], "client": "tester", "deadman": True})
        got = []
        sub = client.subscribe_state(got.append)
        time.sleep(0.3)
        for k in range(50):
            server.publish(state_record(k, k + 1, k).tobytes())
        deadline = time.monotonic() + 2
        while len(got) < 50 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert [decode_state(p)["seq"] for p in got] == list(range(1, 51))
        sub.undeclare()
        client.close()                                  # its liveliness token goes: the daemon hears it
        deadline = time.monotonic() + 2
        while not gone and time.monotonic() < deadline:
            time.sleep(0.01)
        assert gone == ["tester"]
    finally:
        server.close()


def test_bad_payload_is_refused_with_a_reason(config):
    endpoint = free_endpoint()
    server = DaemonServer(config, lambda n, a, respond: respond({"ok": True}), listen=[endpoint])
    try:
        client = Client(endpoint, arm_id=config.arm_id, liveliness=False, raise_refused=False)
        replies = list(client.session.get(f"beltarm/{config.arm_id}/goto", payload=b"[1, 2]", timeout=2))
        assert json.loads(replies[0].ok.payload.to_string())["reason"].startswith("goto: payload is not a JSON object")
        client.close()
    finally:
        server.close()


def test_no_daemon_is_a_clear_error(config):
    with pytest.raises(ClientError, match="cannot reach a beltarmd at tcp/127.0.0.1"):
        Client(free_endpoint(), timeout_s=0.3, liveliness=False)
    endpoint = free_endpoint()                        # a zenoh peer, but no daemon for this arm
    server = DaemonServer(config, lambda n, a, respond: respond({"ok": True}), listen=[endpoint])
    try:
        client = Client(endpoint, arm_id="arm2", timeout_s=30.0, liveliness=False, raise_refused=False)
        with pytest.raises(NoReply, match="no beltarmd answered beltarm/arm2/status") as caught:
            client.status()
        # no queryable for arm2 anywhere: zenoh ends the query at once, and the error says so (not "within 30 s")
        assert caught.value.waited_s < 0.5 * caught.value.timeout_s
        assert "the query ended after" in str(caught.value) and "within 30 s" not in str(caught.value)
        client.close()
    finally:
        server.close()
