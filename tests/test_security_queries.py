"""Attacks on the query path, each written as the attack: oversized payloads and estop reasons, forged log
lines, estop and status floods, replies too large for the gateway, the gateway process killed. What must hold:
estop is always applied, nothing a client sends is kept or echoed unbounded, the gateway never ends on a
message, and a gateway that ends is started again with the arm in FAULT until a reset."""
from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest
from test_daemon_gateway import _children, gateway_pids, start_logged_daemon
from test_record_daemon import BELTARMD, connect, free_endpoint

from beltarmd.bounds import MAX_FAULTS, MAX_QUERY_PAYLOAD, MAX_REASON, printable, reason_prefix
from beltarmd.control.controller import Controller
from beltarmd.control.supervisor import GoalSupervisor
from beltarmd.control.operating_modes import Mode
from beltarmd.daemon import gateway as gateway_module
from beltarmd.daemon.events import EventLog
from beltarmd.daemon.gateway import Forwarder, GatewayProcess, Receiver
from beltarmd.io.zenoh_interface import QUERIES, DaemonServer, QueryAdmission


class FakeQuery:
    key_expr = "beltarm/arm1/x"

    def __init__(self, payload: bytes):
        self.payload = type("P", (), {"to_bytes": lambda _self: payload, "__len__": lambda _self: len(payload)})()
        self.replies = []

    def reply(self, key_expr, text, encoding=None):
        self.replies.append(text)

    def drop(self):
        pass


class Rig:
    """The gateway's query handlers in front of the real controller, the events logged (no network)."""

    def __init__(self, arm, admission=None):
        self.controller = Controller(arm)
        self.supervisor = GoalSupervisor(self.controller)
        self.events = EventLog()
        self.controller.mode_machine.on_change = self.events.on_mode_change
        self.controller.mode_machine.on_note = self.events.on_note
        self.supervisor.handle("enable", {})
        self.forwarded = []
        server = DaemonServer.__new__(DaemonServer)          # the handlers without a session
        server.admission = admission or QueryAdmission(1e9, estop_rate_hz=1e9, client_estop_rate_hz=1e9)

        def answer(name, args, respond):
            self.forwarded.append(name)
            respond(self.events.observe(lambda n, a, _: self.supervisor.handle(n, a))(name, args, 0.0))
        server._answer = answer
        self.gateway = server
        self.handler = {name: server._make_handler(name) for name in QUERIES}

    def damped(self) -> None:
        """The fault's damping over (the controller's time moves by ticks, none here)."""
        self.controller.now_s = self.controller.fault_start_s + self.controller.damping_time_s + 1.0

    def ask(self, name: str, payload: bytes) -> tuple[dict, str]:
        q = FakeQuery(payload)
        self.handler[name](q)
        assert len(q.replies) == 1, q.replies
        return json.loads(q.replies[0]), q.replies[0]


@pytest.fixture
def rig(arm):
    return Rig(arm)


def _estop(reason: str) -> bytes:
    return json.dumps({"reason": reason}).encode()


def test_a_10_MB_estop_is_applied_with_its_reason_cut(rig):
    reply, _ = rig.ask("estop", _estop("stop now " + "x" * 10_000_000))
    assert reply["ok"] and reply["mode"] == "FAULT" and "payload of" in reply["payload_ignored"]
    assert rig.controller.mode is Mode.FAULT
    (fault,) = rig.controller.mode_machine.faults
    assert fault.startswith("stop now xxx") and len(fault) <= MAX_REASON


def test_an_estop_payload_over_the_limit_without_a_reason_still_stops(rig):
    reply, _ = rig.ask("estop", b"[" * (MAX_QUERY_PAYLOAD + 1))
    assert reply["ok"] and rig.controller.mode is Mode.FAULT and rig.controller.mode_machine.faults == ["estop"]


def test_100_estops_with_900_kB_reasons_keep_faults_and_log_bounded(rig, caplog):
    caplog.set_level(logging.INFO, logger="beltarmd")
    for i in range(100):
        reply, text = rig.ask("estop", _estop(f"{i} " + "y" * 900_000))
        assert reply["ok"] and reply["mode"] == "FAULT" and len(text) < 2000
    rig.events.drain()
    faults = rig.controller.mode_machine.faults
    assert len(faults) == MAX_FAULTS and all(len(f) <= MAX_REASON for f in faults)
    assert faults[0].startswith("0 ") and faults[-1].startswith("99 ")     # the first and the newest kept
    assert rig.controller.mode_machine.faults_dropped == 100 - MAX_FAULTS
    logged = sum(len(r.getMessage()) for r in caplog.records)
    assert logged < 100 * (MAX_REASON + 100), logged
    rig.damped()
    assert rig.supervisor.handle("reset", {})["ok"] and rig.controller.mode_machine.faults == []


def test_an_estop_reason_cannot_forge_a_log_line(rig, caplog):
    caplog.set_level(logging.INFO, logger="beltarmd")
    forged = "x\n2026-12-23 10:00:00,000 beltarmd INFO mode FAULT -> DISABLED (reset)\x1b[2K\u202e"
    rig.ask("estop", _estop(forged))
    rig.events.drain()
    lines = [r.getMessage() for r in caplog.records]
    assert lines and all("\n" not in line and "\x1b" not in line and "\u202e" not in line for line in lines)
    assert any("x\\n2026-12-23" in line and "\\x1b[2K\\u202e" in line for line in lines), lines
    assert rig.controller.mode_machine.faults == [printable(forged)]
    assert "\n" not in rig.controller.mode_machine.faults[0]


def test_an_estop_flood_keeps_the_arm_stopped_at_a_bounded_cost(arm, caplog):
    caplog.set_level(logging.INFO, logger="beltarmd")
    rig = Rig(arm, QueryAdmission(1e9, estop_rate_hz=20.0, client_estop_rate_hz=5.0))
    for _ in range(2000):
        reply, _ = rig.ask("estop", _estop("flood"))
        assert reply["ok"] and reply["mode"] == "FAULT"
    rig.events.drain()
    assert rig.controller.mode is Mode.FAULT
    assert rig.forwarded.count("estop") < 100 and rig.gateway.admission.coalesced > 1900
    assert len(caplog.records) < 30, len(caplog.records)
    # the operator resets once the flood stops; the next estop is applied, not coalesced
    rig.damped()
    assert rig.ask("reset", b"")[0]["ok"] and rig.controller.mode is Mode.DISABLED
    reply, _ = rig.ask("estop", _estop("after the reset"))
    assert reply["ok"] and "coalesced" not in reply and rig.controller.mode is Mode.FAULT


def test_estops_are_not_coalesced_unless_the_arm_is_known_in_fault(arm):
    rig = Rig(arm, QueryAdmission(1e9, estop_rate_hz=1.0, client_estop_rate_hz=1.0))
    rig.ask("estop", b"")
    for _ in range(20):                             # beyond the estop rate, every one a DISABLED -> FAULT
        rig.damped()
        assert rig.ask("reset", b"")[0]["ok"]
        reply, _ = rig.ask("estop", b"")
        assert reply["mode"] == "FAULT" and "coalesced" not in reply and rig.controller.mode is Mode.FAULT


def test_a_10_MB_unknown_key_is_refused_without_being_echoed(rig):
    for payload in (json.dumps({"k" * 10_000_000: 1}).encode(),
                    json.dumps({f"key{i}": i for i in range(100_000)}).encode(),
                    json.dumps({f"key{i}" * 50: i for i in range(200)}).encode()):   # under 64 kB
        reply, text = rig.ask("goto", payload)
        assert reply["ok"] is False and len(text) < 1000, len(text)
    assert rig.forwarded == []


def test_long_strings_in_other_fields_are_refused(rig):
    reply, text = rig.ask("run", json.dumps({"trajectory": "t" * 50_000}).encode())
    assert reply["ok"] is False and "at most" in reply["reason"] and len(text) < 1000


def test_a_status_flood_of_one_client_leaves_the_others_answered():
    admission = QueryAdmission(200.0, client_rate_hz=50.0)
    flood = sum(admission.admit("flooder") for _ in range(1000))
    assert flood <= 10 and admission.refused >= 990
    assert admission.admit("operator") and admission.admit(None)


def test_rate_buckets_are_kept_for_a_bounded_number_of_client_ids():
    admission = QueryAdmission(1e9, client_rate_hz=1e9)
    for i in range(10_000):
        admission.admit(f"client-{i}")
    assert len(admission._clients) <= 256


def test_the_reason_of_an_oversized_estop_is_read_from_its_start():
    assert reason_prefix(b'{"reason": "a\\nb' + b"c" * 10_000_000 + b'"}').startswith("a\nbccc")
    assert reason_prefix(b'{"reason": "\\u00') is not None       # an escape cut in half
    assert reason_prefix(b'{"x": 1}') is None


# ------------------------------------------------------------------ the gateway's framing
def test_a_reply_too_large_for_the_gateway_is_an_error_reply():
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    handle = GatewayProcess.__new__(GatewayProcess)
    handle.sock, handle._send_lock = ours, __import__("threading").Lock()
    handle._answer = lambda name, args, received_s: {"ok": True, "faults": ["z" * (2 << 20)]}
    handle._handle({"id": 7, "name": "status", "args": {}, "received_s": 0.0})
    tag, body = Receiver(theirs).next()
    message = json.loads(body)
    assert tag == b"R" and message["id"] == 7 and message["reply"]["ok"] is False
    assert "larger than the gateway carries" in message["reply"]["reason"]
    ours.close(), theirs.close()


def test_a_cut_off_or_malformed_datagram_is_dropped_and_the_next_read(monkeypatch):
    monkeypatch.setattr(gateway_module, "MAX_MESSAGE", 1024)
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    receiver = Receiver(theirs)
    ours.send(b"R" + b"x" * 4096)
    ours.send(b"R" + json.dumps({"id": 1, "reply": {"ok": True}, "err": False}).encode())
    assert receiver.next() == (None, b"") and receiver.truncated == 1
    tag, body = receiver.next()
    assert tag == b"R" and gateway_module.parse(body, "a reply")["id"] == 1
    assert gateway_module.parse(b"{not json", "a reply") is None and gateway_module.parse(b"[1]", "a reply") is None
    ours.close(), theirs.close()


def test_an_estop_the_gateway_cannot_carry_is_sent_without_its_arguments():
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    ours.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 64 * 1024)
    forwarder, receiver = Forwarder(ours), Receiver(theirs)
    done = []
    forwarder.forward("estop", {"reason": "r" * (4 << 20)}, lambda reply, err: done.append(reply))
    tag, body = receiver.next()
    assert tag == b"Q" and json.loads(body)["name"] == "estop" and json.loads(body)["args"] == {} and not done
    ours.close(), theirs.close()


# ------------------------------------------------------------------ against a running daemon
def _gateway_pid(pid: int) -> int:
    (gateway_pid,) = gateway_pids(pid)
    return gateway_pid


def test_two_600_kB_estops_then_status_and_a_killed_gateway_is_started_again(tmp_path):
    endpoint = free_endpoint()
    log = tmp_path / "beltarmd.log"
    proc = start_logged_daemon(endpoint, log)
    client = None
    try:
        client = connect(endpoint, proc)
        gateway_pid = _gateway_pid(proc.pid)
        for _ in range(2):
            reply = client.request("estop", reason="r" * 600_000)
            assert reply["ok"] and reply["mode"] == "FAULT", reply
        status = client.status()
        assert status["ok"] and status["mode"] == "FAULT" and status["gateway_restarts"] == 0
        reply = client.request("estop", reason="big " + "r" * 10_000_000)       # over zenoh, 10 MB
        assert reply["ok"] and reply["mode"] == "FAULT" and "payload of" in reply["payload_ignored"], reply
        refusal = client.request("list", **{"k" * 10_000_000: 1})
        assert refusal["ok"] is False and len(json.dumps(refusal)) < 1000
        assert all(len(f) <= MAX_REASON for f in status["faults"]), [len(f) for f in status["faults"]]
        assert _gateway_pid(proc.pid) == gateway_pid
        # the gateway process killed: a new one answers, the arm stays in FAULT until a reset
        os.kill(gateway_pid, signal.SIGKILL)
        end = time.monotonic() + 60
        while "zenoh gateway process restarted" not in log.read_text():
            assert time.monotonic() < end and proc.poll() is None, log.read_text()
            time.sleep(0.1)
        client.close()
        client = connect(endpoint, proc)
        status = client.status()
        assert status["mode"] == "FAULT" and status["gateway_restarts"] == 1
        assert any("gateway process ended" in f for f in status["faults"]), status["faults"]
        end = time.monotonic() + 10
        while not (reply := client.reset())["ok"]:          # an operator's reset, once the damping is over
            assert time.monotonic() < end and "damping" in reply["reason"], reply
            time.sleep(0.1)
        assert client.status()["mode"] == "DISABLED"
        assert len(log.read_text()) < 200_000
        client.close()
        client = None
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0, log.read_text()
        assert "Traceback" not in log.read_text()
    finally:
        if client is not None:
            client.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_status_flood_of_one_client_is_refused_beyond_its_rate_and_others_are_answered(tmp_path):
    import threading

    from beltarmd.client import Client
    endpoint = free_endpoint()
    proc = subprocess.Popen([str(BELTARMD), "--listen", endpoint, "--no-realtime"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.STDOUT)
    clients = []
    try:
        operator = connect(endpoint, proc)
        flooders = [Client(endpoint, timeout_s=2.0, raise_refused=False, client_id="flooder") for _ in range(3)]
        clients = [operator, *flooders]
        replies, stop = [], threading.Event()

        def flood(client):
            while not stop.is_set():
                replies.append(client.status())
        threads = [threading.Thread(target=flood, args=(f,)) for f in flooders]
        for t in threads:
            t.start()
        try:
            time.sleep(0.5)
            mine = []
            for _ in range(20):                       # an operator at 50/s: within its own rate
                mine.append(operator.status())
                time.sleep(0.02)
        finally:
            stop.set()
            for t in threads:
                t.join(10)
        refused = [r for r in replies if not r.get("ok")]
        assert refused and all("too many requests" in r["reason"] for r in refused), refused[:3]
        assert all(r["ok"] for r in mine), [r for r in mine if not r["ok"]][:3]
        status = operator.status()
        assert status["gateway_restarts"] == 0 and status["queries_refused"] >= len(refused)
    finally:
        for c in clients:
            c.close()
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)


def test_a_flood_of_refused_commands_is_logged_bounded(rig, caplog):
    caplog.set_level(logging.INFO, logger="beltarmd")
    rig.ask("estop", b"")
    for _ in range(1000):                        # enable while in FAULT: refused, each one
        assert rig.ask("enable", b"")[0]["ok"] is False
    assert sum("refused enable" in r.getMessage() for r in caplog.records) <= 20


def test_the_gateway_process_runs_without_capabilities_or_real_time(tmp_path):
    from beltarmd.daemon.privileges import capabilities_of
    endpoint = free_endpoint()
    proc = subprocess.Popen([str(BELTARMD), "--listen", endpoint, "--no-realtime"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.STDOUT)
    client = None
    try:
        client = connect(endpoint, proc)
        gateway = _gateway_pid(proc.pid)
        caps = capabilities_of(gateway)
        assert caps["CapEff"] == caps["CapPrm"] == caps["CapAmb"] == 0, caps
        if os.geteuid() == 0:
            assert caps["CapBnd"] == 0, caps
        limits = Path(f"/proc/{gateway}/limits").read_text()
        assert any(line.startswith("Max realtime priority") and line.split()[3:5] == ["0", "0"]
                   for line in limits.splitlines()), limits
        assert "NoNewPrivs:\t1" in Path(f"/proc/{gateway}/status").read_text()
    finally:
        if client is not None:
            client.close()
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)


def test_the_planner_process_runs_without_capabilities_either(tmp_path):
    from beltarmd.daemon.privileges import capabilities_of
    endpoint = free_endpoint()
    proc = subprocess.Popen([str(BELTARMD), "--listen", endpoint, "--no-realtime"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.STDOUT)
    client = None
    try:
        client = connect(endpoint, proc)
        (planner,) = [p for p in _children(proc.pid)
                      if b"beltarmd.daemon.planner" in open(f"/proc/{p}/cmdline", "rb").read()]
        caps = capabilities_of(planner)
        assert caps["CapEff"] == caps["CapPrm"] == 0, caps
        assert "NoNewPrivs:\t1" in Path(f"/proc/{planner}/status").read_text()
    finally:
        if client is not None:
            client.close()
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)


def test_a_gateway_that_keeps_ending_stops_the_daemon_with_exit_status_1(tmp_path):
    from beltarmd.daemon.main import GATEWAY_RESTARTS
    endpoint = free_endpoint()
    log = tmp_path / "beltarmd.log"
    proc = start_logged_daemon(endpoint, log)
    try:
        connect(endpoint, proc).close()
        for kill in range(GATEWAY_RESTARTS + 1):
            end = time.monotonic() + 60
            while True:                               # the gateway process of this round (a new pid each time)
                assert time.monotonic() < end, log.read_text()[-3000:]
                gateways = gateway_pids(proc.pid)
                if gateways and log.read_text().count("zenoh gateway process restarted") == kill:
                    break
                time.sleep(0.1)
            os.kill(gateways[0], signal.SIGKILL)
        assert proc.wait(timeout=60) == 1, log.read_text()[-3000:]
        text = log.read_text()
        assert "cannot be kept up" in text and "Traceback" not in text
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
