"""The simulated arm is hardware: a child process of beltarmd on the emulated CAN wires.

* the simulator dying: the daemon hears silent motors and faults naming them (as on the arm);
* the daemon dying (SIGKILL, no clean-up): the simulator ends too;
* faults and truth are the simulator's own zenoh keys: the daemon has no special case for them.
"""
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from beltarmd.client import Client

REPO = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def children(pid: int) -> list[int]:
    out = []
    for task in os.listdir(f"/proc/{pid}/task"):
        try:
            out += [int(c) for c in open(f"/proc/{pid}/task/{task}/children").read().split()]
        except OSError:
            pass
    return out


def cmdline(pid: int) -> str:
    try:
        return open(f"/proc/{pid}/cmdline", "rb").read().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[1][0] != "Z"
    except OSError:
        return False


class Daemon:
    def __init__(self, tmp_path):
        self.endpoint = free_endpoint()
        self.log = open(tmp_path / "beltarmd.log", "w+")
        self.proc = subprocess.Popen([str(VENV_BIN / "beltarmd"), "--listen", self.endpoint, "--no-realtime"],
                                     stdout=self.log, stderr=subprocess.STDOUT, text=True)
        self.client = None
        end = time.monotonic() + 120
        while True:
            assert self.proc.poll() is None, self.output()
            try:
                self.client = self.client or Client(self.endpoint, timeout_s=2.0)
                if self.client.status()["loop"]["ticks"] > 0:
                    break
            except Exception:
                if time.monotonic() > end:
                    raise
            time.sleep(0.3)

    def output(self):
        self.log.flush()
        self.log.seek(0)
        return self.log.read()

    def sim_pid(self) -> int:
        sims = [c for c in children(self.proc.pid) if " sim " in cmdline(c)]
        assert len(sims) == 1, [cmdline(c) for c in children(self.proc.pid)]
        return sims[0]

    def close(self):
        if self.client is not None:
            self.client.close()
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture
def daemon(tmp_path):
    d = Daemon(tmp_path)
    try:
        yield d
    finally:
        d.close()


def test_the_sim_process_dying_is_silent_motors_and_a_fault_naming_them(daemon):
    c = daemon.client
    s = c.status()
    assert s["simulated"] is True and s["mode"] == "DISABLED", (s["faults"], daemon.output()[-2000:])
    assert c.enable()["ok"], daemon.output()[-2000:]
    end = time.monotonic() + 5
    while c.status()["mode"] != "HOLD" and time.monotonic() < end:
        time.sleep(0.05)
    sim = daemon.sim_pid()
    os.kill(sim, signal.SIGKILL)
    end = time.monotonic() + 10
    while (s := c.status())["mode"] != "FAULT" and time.monotonic() < end:
        time.sleep(0.05)
    assert s["mode"] == "FAULT", s
    assert re.search(r"motor m[1-4]: no reply for \d+ ticks", s["faults"][-1]), s["faults"]
    assert daemon.proc.poll() is None                         # the daemon stays up, as on the arm
    assert "the wire's host ended" in daemon.output()
    assert c.request("enable")["ok"] is False                 # a latched FAULT: reset first


def test_the_daemon_killed_ends_the_sim_process(daemon):
    sim = daemon.sim_pid()
    assert alive(sim)
    daemon.proc.kill()                                        # no clean-up by the daemon at all
    daemon.proc.wait()
    end = time.monotonic() + 10
    while alive(sim) and time.monotonic() < end:
        time.sleep(0.05)
    assert not alive(sim)


def test_faults_and_truth_are_the_sims_own_keys(daemon):
    """sim/faults is served by the simulator's session (the daemon forwards nothing of it)."""
    c = daemon.client
    replies = list(c.session.get("beltarm/arm1/sim/faults", payload=json.dumps({"drop_fraction": 0.0}), timeout=5.0))
    assert replies and replies[0].ok is not None
    faults = json.loads(replies[0].ok.payload.to_string())
    assert faults["drop_fraction"] == 0.0 and "counters" in faults
    bad = list(c.session.get("beltarm/arm1/sim/faults", payload=json.dumps({"nonsense": 1}), timeout=5.0))
    assert bad and bad[0].ok is None and "unknown fault" in bad[0].err.payload.to_string()


def test_no_sim_special_case_in_the_control_path():
    """The daemon's control path (loop, gateway, controller, motor layer) knows nothing of the simulator: no
    sim keys, no import of beltarmd.sim; main.py only starts the hardware process."""
    for rel in ("beltarmd/daemon/loop.py", "beltarmd/daemon/gateway.py", "beltarmd/daemon/main.py",
                "beltarmd/control/controller.py", "beltarmd/io/can/motors.py", "beltarmd/io/zenoh_interface.py"):
        path = REPO / rel
        if not path.exists():
            continue
        text = path.read_text()
        code = "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("#"))
        assert '"sim/' not in code and "'sim/" not in code, rel
        sim_imports = set(re.findall(r"^\s*(?:from|import)\s+((?:\.+|beltarmd\.)sim\b\S*)", code, re.M))
        allowed = {"..sim.process"} if rel == "beltarmd/daemon/main.py" else set()
        assert sim_imports <= allowed, (rel, sim_imports)
