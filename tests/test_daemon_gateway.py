"""The daemon's two processes: the control process runs no zenoh, the gateway process forwards admitted
queries over a socket pair and answers late ones; losing the gateway process stops the arm."""
import contextlib
import json
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

from test_record_daemon import BELTARMD, connect, free_endpoint

from beltarmd.daemon import gateway as gateway_module
from beltarmd.daemon.gateway import Forwarder, Receiver

ZENOH_THREADS = ("rx-0", "tx-0", "acc-0")       # names of zenoh's runtime threads (Linux comm)


def _thread_names(pid: int) -> set[str]:
    names = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            names.add((task / "comm").read_text().strip())
        except OSError:
            pass
    return names


def _cmdline(pid):
    try:
        return open(f"/proc/{pid}/cmdline", "rb").read().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


def gateway_pids(pid: int) -> list[int]:
    """The daemon ``pid``'s gateway processes (the planner process is its other child)."""
    def cmdline(p):
        try:
            return open(f"/proc/{p}/cmdline", "rb").read()
        except OSError:                     # gone meanwhile
            return b""
    return [p for p in _children(pid) if b"beltarmd.daemon.gateway" in cmdline(p)]


def start_logged_daemon(endpoint: str, log: Path) -> subprocess.Popen:
    """beltarmd on the simulated arm, listening on ``endpoint``, its output in ``log``."""
    with open(log, "w") as out:
        return subprocess.Popen([str(BELTARMD), "--listen", endpoint, "--no-realtime"], stdout=out,
                                stderr=subprocess.STDOUT, text=True)


@contextlib.contextmanager
def enabled_daemon(tmp_path: Path):
    """A logged daemon (``start_logged_daemon``) in HOLD: (its process, its log, an enabled client); killed
    at the end if it still runs."""
    endpoint = free_endpoint()
    log = tmp_path / "beltarmd.log"
    proc = start_logged_daemon(endpoint, log)
    try:
        client = connect(endpoint, proc)
        assert client.enable()["ok"]
        yield proc, log, client
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_goal_polls_are_answered_by_the_gateway_process_from_the_last_goal_record():
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    theirs.setblocking(False)
    forwarder, answered = Forwarder(ours), []
    forwarder.answer("goal", {"goal_id": 3}, answered.append)      # no record yet: the control process
    assert theirs.recv(4096).startswith(b"Q") and answered == []
    forwarder.goal = {"id": 3, "state": "tracking"}
    forwarder.answer("goal", {"goal_id": 3}, answered.append)      # that goal: answered here
    forwarder.answer("goal", {"goal_id": 2}, answered.append)      # an earlier one: the record says replaced
    assert answered == [{"ok": True, "goal": {"id": 3, "state": "tracking"}}] * 2
    forwarder.answer("goal", {"goal_id": 4}, answered.append)      # not seen yet: the control process
    forwarder.answer("goal", {}, answered.append)                  # no id: the control process
    assert theirs.recv(4096).startswith(b"Q") and theirs.recv(4096).startswith(b"Q") and len(answered) == 2
    ours.close()
    theirs.close()


def test_forwarder_answers_replies_and_expires_the_unanswered(monkeypatch):
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    forwarder, receiver = Forwarder(ours), Receiver(theirs)
    done = []
    forwarder.forward("goto", {"joint_angle": [0, 0, 0, 0]}, lambda reply, err: done.append(("goto", reply, err)))
    forwarder.forward("status", {}, lambda reply, err: done.append(("status", reply, err)))
    tag, body = receiver.next()
    first = json.loads(body)
    assert tag == b"Q" and first["name"] == "goto" and first["args"] == {"joint_angle": [0, 0, 0, 0]}
    forwarder.replied({"id": first["id"], "reply": {"ok": True}, "err": False})
    assert done == [("goto", {"ok": True}, False)]
    monkeypatch.setattr(gateway_module, "REPLY_TIMEOUT_S", 0.0)
    forwarder.forward("enable", {}, lambda reply, err: done.append(("enable", reply, err)))
    time.sleep(0.01)
    forwarder.expire()                       # status (10 s left) stays; enable (no time) is answered
    assert [d[0] for d in done] == ["goto", "enable"]
    assert done[1][1]["ok"] is False and "did not answer" in done[1][1]["reason"]
    forwarder.replied({"id": 3, "reply": {"ok": True}, "err": False})      # too late: ignored
    assert len(done) == 2
    ours.close()
    assert receiver.next()[0] == b"Q" and receiver.next()[0] == b"Q" and receiver.next() == (b"", b"")


def test_control_process_has_no_zenoh_and_a_lost_gateway_stops_the_arm(tmp_path):
    with enabled_daemon(tmp_path) as (proc, log, client):
        (gateway_pid,) = gateway_pids(proc.pid)
        assert not _thread_names(proc.pid) & set(ZENOH_THREADS), _thread_names(proc.pid)
        assert _thread_names(gateway_pid) & set(ZENOH_THREADS), _thread_names(gateway_pid)
        client.close()
        os.kill(gateway_pid, signal.SIGKILL)
        end = time.monotonic() + 10
        while "arm stopped" not in log.read_text():
            assert time.monotonic() < end and proc.poll() is None, log.read_text()
            time.sleep(0.1)
        text = log.read_text()
        assert "zenoh gateway process ended (exit code -9)" in text and "FAULT" in text, text
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0, log.read_text()
        assert "Traceback" not in log.read_text()


def test_a_burst_of_sigterms_still_ends_in_a_safe_stop(tmp_path):
    """Each signal's handler may run inside the one before it (Python runs them between bytecodes): the stop
    request must take no lock, or the nested handler waits for a lock its own thread holds, for ever."""
    with enabled_daemon(tmp_path) as (proc, log, client):
        client.close()
        for k in range(400):
            proc.send_signal(signal.SIGTERM)
            time.sleep(0.00002 * (k % 50))             # spaced so that some land inside the last handler
        assert proc.wait(timeout=60) == 0, log.read_text()[-2000:]     # a hang, not a speed, is what fails
        text = log.read_text()
        assert "beltarmd: stopped (safe stop)" in text and "Traceback" not in text, text[-2000:]


def test_a_status_from_the_snapshot_is_answered_before_the_next_snapshot_is_asked_for(monkeypatch):
    """The control process builds the next snapshot (``P``) only after the polled status was answered (its
    Python then does not share the core with an answer under way), once until that snapshot comes."""
    import numpy as np
    from beltarmd.control.record import STATE_DTYPE, STATE_VERSION
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    theirs.setblocking(False)
    forwarder = Forwarder(ours)
    state = np.zeros((), STATE_DTYPE)
    state["version"], state["mode"], state["tick"] = STATE_VERSION, 1, 10
    forwarder.state = state.tobytes()
    forwarder.snapshot({"ok": True, "tick": 5, "mode": "HOLD", "faults": []})
    seen = []

    def respond(text):
        try:
            theirs.recv(16)
            seen.append("P before the answer")
        except BlockingIOError:
            seen.append(json.loads(text))
    forwarder.answer("status", {}, respond)                         # a fresh snapshot: nothing asked
    monkeypatch.setattr(gateway_module, "STATUS_REFRESH_S", -1.0)   # every snapshot is due for a refresh
    forwarder.answer("status", {}, respond)
    assert theirs.recv(16) == b"P"
    forwarder.answer("status", {}, respond)                         # asked already: not again
    assert len(seen) == 3 and all(isinstance(s, dict) and s["tick"] == 10 and "snapshot_age_s" in s for s in seen), seen
    try:
        extra = theirs.recv(16)
    except BlockingIOError:
        extra = None
    assert extra is None
    forwarder.snapshot({"ok": True, "tick": 11, "mode": "HOLD", "faults": []})
    forwarder.answer("status", {}, respond)                         # the next snapshot came: asked again
    assert theirs.recv(16) == b"P"
    ours.close()
    theirs.close()
