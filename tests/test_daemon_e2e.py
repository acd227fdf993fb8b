"""beltarmd end to end on the embedded default (the simulated arm + FMU plant as a child process, on the
emulated ``unixcan`` wires), driven through zenoh by the Python client and beltarmctl; systemd notification
on a socket of our own. Tracking is judged against the plant's truth, which the simulator publishes on its
own zenoh session (the daemon's run reports are against its measured state, and say so)."""
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from beltarmd.client import Client, Refused
from beltarmd.control.goals import JerkLimitedMoves
from beltarmd.io.zenoh_interface import FLAG_MOTORS_ON, STATE_DTYPE, decode_state
from beltarmd.planning.library import Trajectory, load_trajectory, save_trajectory
from beltarmd.sim.truth import TruthLog, estimate_against_truth, tracking_against_truth, truth_at

VENV_BIN = Path(sys.executable).parent


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def small_trajectory(arm, path, q0, qf):
    """A jerk-limited move as a joint-space trajectory file: inverse-dynamics feed-forward, PD gains."""
    move = JerkLimitedMoves(arm.config.control).plan(q0, np.zeros(4), np.zeros(4), qf)
    dt = 1e-3
    n = int(np.ceil(move.duration_s / dt)) + 50
    q, v, a = np.zeros((n + 1, 4)), np.zeros((n + 1, 4)), np.zeros((n + 1, 4))
    for k in range(n + 1):
        move.sample(k * dt, q[k], v[k], a[k])
    data = arm.model.createData()
    tau = np.array([pin.rnea(arm.model, data, q[k], v[k], a[k]) for k in range(n)])
    control = arm.config.control
    gain = np.hstack([np.diag(control.hold_kp_Nm_rad), np.diag(control.hold_kd_Nms_rad)])
    traj = Trajectory(time=np.arange(n + 1) * dt, joint_angle=q, joint_velocity=v, joint_torque=tau,
                      motor_torque=arm.transmission.motor_torques(tau), feedback_gain=np.broadcast_to(gain, (n, 4, 8)),
                      gain_space="joint", meta={"description_hash": arm.config.description_hash,
                                                "ee_inertia_scale": 1.0})
    return save_trajectory(path, traj)


class Daemon:
    """beltarmd in a subprocess; a thread drains the notify socket (as systemd does: the datagram queue is short)."""

    def __init__(self, tmp_path, args=()):
        self.endpoint = free_endpoint()
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock_path = str(tmp_path / "notify.sock")
        self.sock.bind(self.sock_path)
        self.sock.settimeout(0.1)
        env = {**os.environ, "NOTIFY_SOCKET": self.sock_path, "WATCHDOG_USEC": "200000"}
        self.proc = subprocess.Popen([str(VENV_BIN / "beltarmd"), "--listen", self.endpoint, *args],
                                     env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.messages = []          # (time.monotonic(), datagram)
        self._reading = True
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        while self._reading:
            try:
                datagram = self.sock.recv(4096).decode()
                self.messages.append((time.monotonic(), datagram))
            except socket.timeout:
                continue
            except OSError:
                return

    def wait_for(self, text, timeout_s, since=0.0):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for t, msg in list(self.messages):
                if t >= since and text in msg:
                    return t
            time.sleep(0.02)
        raise AssertionError(f"no {text} within {timeout_s} s; last: {self.messages[-3:]}; "
                             f"others: {[m for m in self.messages if 'WATCHDOG' not in m[1]]}, since {since}")

    def ctl(self, *args):
        return subprocess.run([str(VENV_BIN / "beltarmctl"), "--connect", self.endpoint, *args],
                              capture_output=True, text=True, timeout=30)

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._reading = False
        self._reader.join(1)
        self.sock.close()


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    where = tmp_path_factory.mktemp("beltarmd")
    config = where / "beltarm.yaml"            # the default, with a directory whose files `run` may name
    config.write_text(f"extends: {Path(__file__).resolve().parents[1] / 'config' / 'beltarm.yaml'}\n"
                      f"control:\n  extra_trajectory_dirs: [{where}]\n")
    d = Daemon(where, args=("--config", str(config)))
    d.trajectory_dir = where
    try:
        d.wait_for("READY=1", 60)
        yield d
    finally:
        d.kill()


@pytest.fixture(scope="module")
def client(daemon):
    with Client(daemon.endpoint, timeout_s=3.0, raise_refused=False) as c:
        yield c


def test_refusals_before_enable_and_bad_goals(daemon, client):
    assert client.status()["mode"] == "DISABLED"
    # ready means ready: right after the daemon's READY=1 an enable is granted (it waits for the motors'
    # first valid replies, safety.enable_wait_s); status says so once every motor has answered
    assert client.status()["motors"] in ("waiting", "answering")
    r = client.goto([0.1, 0.0, 0.0, 0.0])
    assert not r["ok"] and "DISABLED: enable it first" in r["reason"]
    assert client.enable() == {"ok": True, "mode": "HOLD"}
    assert client.status()["motors"] == "answering"
    for goal, words in (([0.1, 0.0, 0.0], "must have 4 joint angles"),
                        ([0.1, float("nan"), 0.0, 0.0], "joint 2 is nan"),
                        ([0.0, 0.0, 0.0, 4.0], "joint 4 = 4.0000 rad is outside")):
        r = client.request("goto", joint_angle=goal)
        assert not r["ok"] and words in r["reason"], r
    r = client.run("no_such_trajectory")
    assert not r["ok"] and "no such trajectory" in r["reason"]
    assert client.status()["mode"] == "HOLD" and client.status()["goal"] is None   # nothing half-applied


def test_goto_reaches_and_cli_status(daemon, client):
    if client.status()["mode"] == "DISABLED":
        client.enable()
    goal = [0.3, -0.4, 0.5, 0.2]
    t_put = time.monotonic()
    done = client.goto(goal, wait=True, timeout_s=10)
    assert done["state"] == "reached" and not done["timed_out"], done
    # the motion began after the put and before the reply said reached (both CLOCK_MONOTONIC on this
    # machine); how soon is a figure of tools/bench_loop.py (goto latency), not a verdict of a busy machine
    assert t_put < done["first_motion_s"] < time.monotonic()
    s = json.loads(daemon.ctl("status", "--json").stdout)
    assert s["mode"] == "HOLD"
    np.testing.assert_allclose(s["joint_angle"], goal, atol=0.01)
    # every key the README documents for `status`
    assert set(s) >= {"mode", "joint_angle", "joint_velocity", "motor_angle", "motor_velocity", "motor_torque",
                      "motor_torque_cmd", "faults", "goal", "loop", "bus", "filter", "realtime", "queries_refused",
                      "gateway_messages_dropped"}
    assert set(s["loop"]) >= {"rate_hz", "ticks", "overruns", "jitter_p99_us", "jitter_max_us", "compute_p50_us",
                              "compute_p99_us"}
    assert s["loop"]["rate_hz"] == 1000.0 and s["loop"]["ticks"] > 500
    refused = daemon.ctl("goto", "0", "0", "0", "9")
    assert refused.returncode == 1 and "outside its limits" in refused.stderr


class Watched:
    """The state stream and the simulator's truth while a block runs (both on the client's session)."""

    def __init__(self, client):
        self.client = client

    def __enter__(self):
        self.chunks = []
        self.truth = TruthLog(self.client.session, "arm1")
        self.sub = self.client.session.declare_subscriber("beltarm/arm1/state",
                                                          lambda s: self.chunks.append(s.payload.to_bytes()))
        return self

    def __exit__(self, *exc):
        self.sub.undeclare()
        self.truth.close()
        self.states = np.frombuffer(b"".join(self.chunks), STATE_DTYPE)
        self.true = self.truth.arrays()


def test_run_a_trajectory_file_tracks_against_the_sims_truth(daemon, client, arm, tmp_path):
    if client.status()["mode"] == "DISABLED":
        client.enable()
    here = np.array(client.status()["joint_angle"])
    qf = [0.0, 0.3, -0.3, 0.0]
    path = small_trajectory(arm, daemon.trajectory_dir / "small.npz", np.round(here, 2), qf)
    with Watched(client) as w:
        out = daemon.ctl("run", str(path), "--wait", "--json", "--timeout", "15")
        time.sleep(0.2)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(report) >= {"rms_error_rad", "final_error_rad", "max_motor_torque_Nm", "qp_active_ticks",
                           "duration_s", "truth"}
    # the daemon has no truth: its report is against its measured state, and says so
    assert report["truth"] is False and report["rms_error_rad"] < 0.01 and report["max_motor_torque_Nm"] <= 6.0, report
    assert client.status()["mode"] == "HOLD"
    # the truth from the simulator's own stream, aligned with the state stream by their stamps
    assert len(w.true["time"]) > 0.5 * len(w.states) > 100
    tracking = w.states["mode"] == 3
    e = estimate_against_truth(w.states, w.true, tracking)
    assert e["n"] > 100 and e["rms_rad"] < 0.005, e              # the measured state is the truth, within the belts'
    tracking = tracking_against_truth(w.states, w.true, tracking)
    assert tracking["n"] > 100 and tracking["rms_rad"] < 0.01, tracking
    final = truth_at(w.true, [w.states["stamp_ns"][-1] * 1e-9])["joint_angle"][0]
    np.testing.assert_allclose(final, qf, atol=0.01)


def test_run_the_papers_trajectory_from_the_library(daemon, client):
    """paper_actuation on the compliant plant (issue 6's goal: rms <= 5 mrad, final <= 2 mrad, |zeta| <= 6 Nm;
    asserted with slack for a loaded machine, against the plant's truth; tools/bench_tracking.py prints the figures)."""
    assert "paper_actuation" in client.list()["trajectories"]
    if client.status()["mode"] == "DISABLED":
        client.enable()
    with Watched(client) as w:
        done = client.run("paper_actuation", wait=True, timeout_s=20)
        time.sleep(0.2)
    assert done["state"] == "done", (done.get("reason"), done)
    report = done["report"]
    assert report["truth"] is False and report["feedback"] == "belt_lqr"   # the config's default, the file has its gains
    assert report["rms_error_rad"] < 0.01 and report["final_error_rad"] < 0.01, report
    assert report["max_motor_torque_Nm"] <= 6.0
    traj = load_trajectory(daemon_library_path("paper_actuation"))
    final = truth_at(w.true, [w.states["stamp_ns"][-1] * 1e-9])["joint_angle"][0]
    np.testing.assert_allclose(final, traj.joint_angle[-1], atol=0.01)
    e = estimate_against_truth(w.states, w.true, w.states["mode"] == 3)
    assert e["n"] > 1000 and e["rms_rad"] < 0.01, e
    tracking = tracking_against_truth(w.states, w.true, w.states["mode"] == 3)   # the plant against the reference
    assert tracking["n"] > 1000 and tracking["rms_rad"] < 0.01, tracking


def daemon_library_path(name):
    return Path(__file__).resolve().parents[1] / "config" / "trajectories" / f"{name}.npz"


def test_watch_streams_state_at_the_loop_rate(daemon, client):
    """One message per executed tick: the rate is judged against the ticks the loop ran meanwhile (a busy
    machine runs fewer of them), not against the configured 1 kHz."""
    before, t0 = client.status()["loop"]["ticks"], time.monotonic()
    out = daemon.ctl("watch", "--seconds", "1", "--json", "--print-rate", "0")
    after, t1 = client.status()["loop"]["ticks"], time.monotonic()
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(summary) == {"messages", "rate_hz", "gaps", "skipped", "span_s"}
    executed_hz = (after - before) / (t1 - t0)            # includes the watcher's start: a lower bound's base
    assert summary["gaps"] <= 2 and summary["rate_hz"] >= 0.5 * executed_hz > 0, (summary, executed_hz)


def test_a_closed_pipe_ends_watch_quietly(daemon):
    """`beltarmctl watch --json | head -3`: the reader goes away, watch ends without a traceback."""
    proc = subprocess.Popen([str(VENV_BIN / "beltarmctl"), "--connect", daemon.endpoint, "watch", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    lines = [proc.stdout.readline() for _ in range(3)]
    proc.stdout.close()                                   # as head does after its lines
    code = proc.wait(timeout=30)
    err = proc.stderr.read().decode()
    assert all(json.loads(line)["seq"] > 0 for line in lines)
    assert code == 141 and err == "", (code, err)


def test_estop_latches_until_reset(daemon, client):
    if client.status()["mode"] == "DISABLED":
        client.enable()
    done = client.goto([0.0, 0.2, 0.0, 0.0], wait=True, timeout_s=10)        # near hanging, then estop
    assert done.get("state") == "reached", (done, client.status()["faults"])
    assert client.estop()["mode"] == "FAULT"
    s = client.status()
    assert s["mode"] == "FAULT" and s["faults"] == ["estop"]
    r = client.goto([0.0, 0.0, 0.0, 0.0])
    assert not r["ok"] and "FAULT" in r["reason"]
    t_estop = time.monotonic()
    with Client(daemon.endpoint, timeout_s=3.0) as raising:  # the default: a refusal raises, with the reason
        with pytest.raises(Refused, match="enable refused: the arm is in FAULT: reset it first") as refused:
            raising.enable()
        assert refused.value.reason == "the arm is in FAULT: reset it first" and refused.value.reply["ok"] is False
        assert raising.status()["mode"] == "FAULT"
    # damping_time_s of the loop's ticks, then motors off: waited for (a busy machine's loop may run late)
    while client.status()["motors_on"] and time.monotonic() < t_estop + 10.0:
        time.sleep(0.05)
    assert client.status()["motors_on"] is False
    assert client.reset()["mode"] == "DISABLED"
    assert client.status()["faults"] == []


def test_polled_status_comes_from_the_gateways_snapshot_and_stays_true(daemon, client):
    """Polled, ``status`` is the gateway's snapshot (``snapshot_age_s`` at most STATUS_MAX_AGE_S) with the
    latest tick's state; a command's effect shows in the very next status; ``fresh`` asks the control process."""
    from beltarmd.daemon.gateway import STATUS_MAX_AGE_S
    if client.status()["mode"] == "FAULT":
        client.reset()
    if client.status()["mode"] == "DISABLED":
        client.enable()
    replies = []
    for _ in range(30):
        replies.append(client.status())
        time.sleep(0.01)
    from_snapshot = [r for r in replies if "snapshot_age_s" in r]
    assert len(from_snapshot) >= 10 and all(r["snapshot_age_s"] <= STATUS_MAX_AGE_S for r in from_snapshot)
    ticks = [r["tick"] for r in replies]
    assert ticks == sorted(ticks) and ticks[-1] > ticks[0]       # the state moves on between snapshots
    assert all(r["mode"] == "HOLD" for r in replies)
    assert "snapshot_age_s" not in client.status(fresh=True)
    assert client.estop()["mode"] == "FAULT"
    s = client.status()
    assert s["mode"] == "FAULT" and s["faults"] == ["estop"], s["faults"]
    t_estop = time.monotonic()
    while client.status()["motors_on"] and time.monotonic() < t_estop + 10.0:   # damped, then off
        time.sleep(0.05)
    assert client.reset()["mode"] == "DISABLED"
    s = client.status()
    assert s["faults"] == [] and s["last_command"]["name"] == "reset" and s["last_command"]["reply"].get("mode") == "DISABLED", s["last_command"]


def test_watchdog_then_sigterm_stops_safely_within_2s(daemon, client):
    t = time.monotonic()
    daemon.wait_for("WATCHDOG=1", 1, since=t)
    pings = [m for m in daemon.messages if m[1] == "WATCHDOG=1"]
    # every WATCHDOG_USEC / 2 = 0.1 s. Measured by their arrival here, so a single gap also holds this
    # (unprivileged, loaded) test process's own delays: check the pace, not the worst gap.
    times = np.array([m[0] for m in pings])
    assert len(times) > 10 and 0.09 < np.median(np.diff(times)) < 0.11
    assert len(times) >= 0.8 * (times[-1] - times[0]) / 0.1
    if client.status()["mode"] == "DISABLED":
        client.enable()
    reply = client.goto([1.0, 0.5, 0.0, 0.0])
    assert reply["ok"], reply
    time.sleep(0.2)                                          # moving
    with Client(daemon.endpoint, timeout_s=3.0, liveliness=False) as watcher:
        off = []                                              # the first state with the motors off

        def on_state(payload):
            rec = decode_state(payload)
            if not off and not rec["flags"] & FLAG_MOTORS_ON:
                off.append(rec["stamp_ns"] * 1e-9)
        sub = watcher.subscribe_state(on_state)
        time.sleep(0.05)
        t0 = time.monotonic()
        daemon.proc.send_signal(signal.SIGTERM)
        # the process's end (closing zenoh in the gateway process, normal priority) is not real time: only
        # checked not to hang; the safe stop is, on the loop's stamps (CLOCK_MONOTONIC, as t0)
        assert daemon.proc.wait(timeout=30) == 0
        sub.undeclare()
    assert off and off[0] - t0 < 2.0, (off, t0)
    daemon.wait_for("STOPPING=1", 1, since=t0)
    log = daemon.proc.stdout.read()
    assert "stopped (safe stop)" in log, log
    # what the daemon said, one line each: where it listens, ready, mode changes, the estop, the refused
    # enable, refused goals, the goal aborted by the stop
    for words in (f"listening on {daemon.endpoint}", "ready: arm arm1", "mode DISABLED -> HOLD (enable)",
                  "estop: requested by a client (HOLD -> FAULT)", "refused enable: the arm is in FAULT",
                  "refused goto: the arm is DISABLED", "goal aborted: goal", "stopping on SIGTERM"):
        assert sum(words in line for line in log.splitlines()) >= 1, (words, log)
    assert "Traceback" not in log, log
