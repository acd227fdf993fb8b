"""Full scenario inside the VM: the daemon and the simulated motors as two processes on real SocketCAN.

    beltarm sim --config config/beltarm-vcan.yaml --interface socketcan --channels vcan0 vcan1 --zenoh
    beltarmd --config config/beltarm-vcan.yaml

Both use the default two-bus layout (motors 1-2 on can0 = vcan0, 3-4 on can1 = vcan1). Through zenoh the
scenario checks ``beltarmctl status --json`` once (the command-line contract), then, with the client that
beltarmctl is built on (``beltarmd.client.Client``, in this process: each Python start costs 10-20 s under
emulation), enables the arm, moves it to a goal, tracks a library trajectory (the first one the daemon
accepts), then makes one motor stop answering by dropping its replies on the wire (tools/hil/wire.py),
checks the safe stop (FAULT in time, motors off after the damping), resets, enables again and disables;
last the daemon gets SIGTERM. Beside the commands it subscribes to ``beltarm/<arm>/state`` and judges the
loop from it: ticks, the measured rate, the share of ticks with every reply in time, the fault timing.

Run by tools/hil/inside.sh (HIL_SHARED, HIL_RUN_ID, HIL_CHANNELS); the daemon's, the simulator's and
beltarmctl's output go to daemon.log, sim.log and ctl.log in the shared folder.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from beltarmd.client import Client, ClientError
from beltarmd.description.config import load_config
from beltarmd.io.zenoh_link import FLAG_MOTORS_ON, FLAG_REPLY_MISSING, MODE_NAMES, STATE_DTYPE
from verdict import StepFailed, Verdict
from wire import check_links, drop_frames

REPO = Path(__file__).resolve().parents[2]
BIN = REPO / ".venv" / "bin"
DEFAULT_CONFIG = REPO / "config" / "beltarm-vcan.yaml"
MODE = {name: i for i, name in enumerate(MODE_NAMES)}
START_TIMEOUT_S = 120.0   # Python start-up of two processes under emulation
CTL_TIMEOUT_S = 90.0      # one beltarmctl call, its own start-up included
STOP_TIMEOUT_S = 10.0     # SIGTERM to exit; natively the daemon's contract is 2 s
QUERY_TIMEOUT_S = 10.0    # a reply to a query: the daemon answers slower under emulation
STATUS_KEYS = ("mode", "joint_angle", "joint_velocity", "motor_angle", "motor_torque", "faults", "loop")
LOOP_KEYS = ("rate_hz", "ticks", "overruns", "jitter_p99_us", "jitter_max_us", "compute_p50_us", "compute_p99_us")


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="default: config/beltarm-vcan.yaml")
    p.add_argument("--goal", type=float, nargs=4, default=[0.4, -0.3, 0.3, 0.5], metavar="Q",
                   help="goto target, joint angles in rad (default 0.4 -0.3 0.3 0.5)")
    p.add_argument("--trajectory", help="library trajectory to track (default: the first of the library, "
                                        "in the daemon's list, that the daemon accepts)")
    p.add_argument("--fault-motor", default="m3", help="the motor whose replies are dropped (default m3)")
    p.add_argument("--max-rms-mrad", type=float, default=20.0, help="tracking rms bound (default 20 mrad)")
    p.add_argument("--max-final-mrad", type=float, default=10.0, help="tracking final error bound (10 mrad)")
    p.add_argument("--min-in-time", type=float, default=99.0,
                   help="ticks with every reply in time, percent of ticks with motors on (default 99)")
    return p.parse_args()


class StateLog:
    """Every state message of the run, as received (decoded in bulk with STATE_DTYPE when asked)."""

    def __init__(self, client: Client):
        self._payloads: list[bytes] = []
        self._lock = threading.Lock()
        self._sub = client.subscribe_state(self._on_payload)

    def _on_payload(self, payload: bytes) -> None:
        if len(payload) == STATE_DTYPE.itemsize:
            with self._lock:
                self._payloads.append(payload)

    def records(self, since_ns: int = 0) -> np.ndarray:
        with self._lock:
            blob = b"".join(self._payloads)
        rec = np.frombuffer(blob, STATE_DTYPE)
        return rec[rec["stamp_ns"] >= since_ns]

    def last(self) -> np.void | None:
        with self._lock:
            payload = self._payloads[-1] if self._payloads else None
        return None if payload is None else np.frombuffer(payload, STATE_DTYPE)[0]

    def wait_for(self, what: str, predicate, timeout_s: float) -> np.void:
        """The first newly received record for which predicate(record) holds; StepFailed after timeout_s."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            seen = len(self._payloads)
        while time.monotonic() < deadline:
            with self._lock:
                fresh = self._payloads[seen:]
                seen += len(fresh)
            for payload in fresh:
                record = np.frombuffer(payload, STATE_DTYPE)[0]
                if predicate(record):
                    return record
            time.sleep(0.02)
        last = self.last()
        raise StepFailed(f"no state message with {what} within {timeout_s:.0f} s (last: "
                         f"{'none' if last is None else describe(last)})")

    def close(self) -> None:
        self._sub.undeclare()


def _brief(value, limit: int = 300) -> str:
    text = json.dumps(value, default=str)
    return text if len(text) <= limit else text[:limit] + "..."


def describe(record) -> str:
    mode = MODE_NAMES[record["mode"]] if record["mode"] < len(MODE_NAMES) else record["mode"]
    return (f"tick {record['tick']} mode {mode} flags {record['flags']:#x} "
            f"theta {np.round(record['joint_angle'], 3).tolist()}")


class Scenario:
    def __init__(self, args: argparse.Namespace, verdict: Verdict, shared: Path):
        self.args, self.verdict, self.shared = args, verdict, shared
        self.procs: dict[str, subprocess.Popen] = {}
        self.client: Client | None = None
        self.states: StateLog | None = None
        self.figures: dict = {}

    # ------------------------------------------------------------------ helpers
    def ctl(self, *args: str, timeout_s: float = CTL_TIMEOUT_S) -> tuple[int, str]:
        """Run beltarmctl against the daemon; (exit status, stdout). Output goes to ctl.log too."""
        cmd = [str(BIN / "beltarmctl"), "--connect", self.endpoint, "--arm", self.cfg.arm_id,
               "--query-timeout", str(QUERY_TIMEOUT_S), *args]
        t0 = time.monotonic()
        try:
            proc = subprocess.run(cmd, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise StepFailed(f"beltarmctl {' '.join(args)} did not return within {timeout_s:.0f} s") from None
        with open(self.shared / "ctl.log", "a") as log:
            log.write(f"$ beltarmctl {' '.join(args)}  -> {proc.returncode} ({time.monotonic() - t0:.1f} s)\n"
                      f"{proc.stdout}{proc.stderr}\n")
        print(f"hil: beltarmctl {' '.join(args)} -> {proc.returncode} ({time.monotonic() - t0:.1f} s)", flush=True)
        return proc.returncode, proc.stdout + ("\n" + proc.stderr.strip() if proc.stderr.strip() else "")

    def command(self, name: str, *args, **kwargs) -> dict:
        """A client request (enable, goto, ...); StepFailed when refused or unanswered."""
        t0 = time.monotonic()
        try:
            reply = getattr(self.client, name)(*args, **kwargs)
        except ClientError as exc:
            raise StepFailed(f"{name}: {exc}") from None
        print(f"hil: {name} -> {_brief(reply)} ({time.monotonic() - t0:.1f} s)", flush=True)
        if not reply.get("ok", True) or reply.get("timed_out") or reply.get("state") in ("not_reached", "aborted"):
            raise StepFailed(f"{name} {_brief(args)}: {_brief(reply)}")
        return reply

    def status(self) -> dict:
        return self.command("status")

    def mode_is(self, name: str):
        return lambda r: r["mode"] == MODE[name]

    def alive(self, name: str) -> None:
        proc = self.procs[name]
        if proc.poll() is not None:
            log = (self.shared / f"{name}.log").read_text(errors="replace").strip().splitlines()
            raise StepFailed(f"{name} exited with {proc.returncode}: " + " | ".join(log[-8:]))

    # ------------------------------------------------------------------ steps
    def step_config(self) -> dict:
        self.cfg = load_config(self.args.config)
        channels = os.environ.get("HIL_CHANNELS", "vcan0 vcan1").split()
        for name, bus in self.cfg["buses"].items():
            if bus["interface"] != "socketcan" or bus["channel"] not in channels:
                raise StepFailed(f"{self.args.config}: bus {name} is {bus['interface']} {bus['channel']}, "
                                 f"expected socketcan on one of {channels}")
        if not self.cfg["zenoh"]["listen"]:
            raise StepFailed(f"{self.args.config}: zenoh.listen is empty; the client needs an endpoint")
        self.endpoint = self.cfg["zenoh"]["listen"][0]
        self.rate_hz = float(self.cfg["control"]["rate_hz"])
        motors = {m["name"]: m for m in self.cfg["motors"]}
        if self.args.fault_motor not in motors:
            raise StepFailed(f"--fault-motor {self.args.fault_motor}: the motors are {sorted(motors)}")
        self.fault_motor = motors[self.args.fault_motor]
        return {"rate_hz": self.rate_hz, "buses": {n: b["channel"] for n, b in self.cfg["buses"].items()},
                "endpoint": self.endpoint, "arm_id": self.cfg.arm_id}

    def step_start(self) -> dict:
        sim_cmd = [str(BIN / "beltarm"), "sim", "--config", str(self.args.config), "--interface", "socketcan",
                   "--channels", *[b["channel"] for b in self.cfg["buses"].values()], "--zenoh"]
        daemon_cmd = [str(BIN / "beltarmd"), "--config", str(self.args.config)]
        t0 = time.monotonic()
        for name, cmd in (("sim", sim_cmd), ("daemon", daemon_cmd)):  # both start up at once
            log = open(self.shared / f"{name}.log", "w")
            log.write(f"$ {' '.join(cmd)}\n")
            log.flush()
            self.procs[name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
        deadline = t0 + START_TIMEOUT_S
        while self.client is None:  # client mode: opening fails until the daemon listens
            self.alive("sim")
            self.alive("daemon")
            try:
                self.client = Client(self.endpoint, arm_id=self.cfg.arm_id, timeout_s=QUERY_TIMEOUT_S)
            except ClientError:
                if time.monotonic() > deadline:
                    raise StepFailed(f"the daemon did not listen on {self.endpoint} within "
                                     f"{START_TIMEOUT_S:.0f} s") from None
                time.sleep(1.0)
        self.states = StateLog(self.client)
        while self.states.last() is None:
            self.alive("daemon")
            if time.monotonic() > deadline:
                raise StepFailed(f"no state message from the daemon within {START_TIMEOUT_S:.0f} s")
            time.sleep(0.2)
        first = self.states.last()
        status = self.status()
        return {"startup_s": round(time.monotonic() - t0, 1), "mode": status.get("mode"),
                "first_state": describe(first)}

    def step_cli_status(self) -> dict:
        """``beltarmctl status --json`` as documented: one JSON object with the contract's keys."""
        rc, out = self.ctl("status", "--json")
        try:
            status = json.loads(out.strip().splitlines()[0])
        except (ValueError, IndexError):
            raise StepFailed(f"beltarmctl status --json exited {rc}, printed no JSON: {out.strip()[-300:]}") from None
        missing = [k for k in STATUS_KEYS if k not in status] + \
                  [f"loop.{k}" for k in LOOP_KEYS if k not in status.get("loop", {})]
        if rc != 0 or missing:
            raise StepFailed(f"beltarmctl status --json exited {rc}, keys missing: {missing}")
        return {"mode": status["mode"], "loop": status["loop"]}

    def step_enable(self) -> dict:
        self.command("enable")
        record = self.states.wait_for("mode HOLD", self.mode_is("HOLD"), 10.0)
        return {"state": describe(record)}

    def step_goto(self) -> dict:
        goal = np.array(self.args.goal)
        t0 = time.monotonic()
        self.command("goto", goal.tolist(), wait=True, timeout_s=60.0)
        move_s = time.monotonic() - t0
        settled = self.states.wait_for("mode HOLD after the move", self.mode_is("HOLD"), 5.0)
        time.sleep(0.3)
        recent = self.states.records(since_ns=int(settled["stamp_ns"]))[-10:]
        error = np.abs(recent["joint_angle"].astype(float).mean(axis=0) - goal)
        self.figures["goal_error_mrad"] = float(error.max() * 1e3)
        tolerance = self.cfg["safety"]["goal_tolerance_rad"]
        if error.max() > tolerance:
            raise StepFailed(f"joint error at the goal {np.round(error * 1e3, 2).tolist()} mrad, "
                             f"over safety.goal_tolerance_rad = {tolerance}")
        return {"goal_rad": goal.tolist(), "goal_error_mrad": round(self.figures["goal_error_mrad"], 2),
                "per_joint_mrad": np.round(error * 1e3, 2).tolist(), "goto_wait_s": round(move_s, 1)}

    def step_run(self) -> dict:
        names = [self.args.trajectory] if self.args.trajectory else self.command("list")["trajectories"]
        if not names:
            raise StepFailed("the daemon's trajectory library is empty")
        refused = {}
        for name in names:  # the first one the daemon accepts
            try:
                reply = self.client.run(name, wait=True, timeout_s=120.0)
            except ClientError as exc:
                raise StepFailed(f"run {name}: {exc}") from None
            print(f"hil: run {name} -> {_brief(reply)}", flush=True)
            if reply.get("ok", True):
                break
            refused[name] = reply.get("reason")
        else:
            raise StepFailed(f"the daemon refused every trajectory of its library: {refused}")
        if reply.get("state") != "done" or not reply.get("report"):
            raise StepFailed(f"run {name}: {_brief(reply)}")
        result = reply["report"]
        rms, final = result["rms_error_rad"] * 1e3, result["final_error_rad"] * 1e3
        self.figures["rms_mrad"] = rms
        limit = max(self.cfg.torque_limits_Nm)
        problems = []
        if rms > self.args.max_rms_mrad:
            problems.append(f"rms error {rms:.1f} mrad > {self.args.max_rms_mrad}")
        if final > self.args.max_final_mrad:
            problems.append(f"final error {final:.1f} mrad > {self.args.max_final_mrad}")
        if result["max_motor_torque_Nm"] > limit + 1e-9:
            problems.append(f"max motor torque {result['max_motor_torque_Nm']:.2f} Nm > {limit} Nm")
        if problems:
            raise StepFailed(f"{name}: " + "; ".join(problems))
        return {"trajectory": name, "refused": refused, **result}

    def step_fault(self) -> dict:
        motor, safety = self.fault_motor, self.cfg["safety"]
        channel = self.cfg["buses"][motor["bus"]]["channel"]
        period_s = 1.0 / self.rate_hz
        self.states.wait_for("mode HOLD before the fault", self.mode_is("HOLD"), 5.0)
        with drop_frames(channel, can_id=self.cfg["can"]["reply_can_id"], first_byte=motor["can_id"]) as dropped:
            t_fault = time.monotonic_ns()  # the filter is in place once tc has returned
            print(f"hil: replies of {motor['name']} (id {motor['can_id']}) dropped on {channel}", flush=True)
            self.states.wait_for("the motors off after the fault",
                                 lambda r: r["mode"] == MODE["FAULT"] and not r["flags"] & FLAG_MOTORS_ON,
                                 self.cfg["control"]["damping_time_s"] + 10.0)
            n_dropped = dropped()
        after = self.states.records(since_ns=t_fault)
        in_fault = after[after["mode"] == MODE["FAULT"]]
        off = in_fault[(in_fault["flags"] & FLAG_MOTORS_ON) == 0]
        detect_ms = (int(in_fault["stamp_ns"][0]) - t_fault) / 1e6
        off_ms = (int(off["stamp_ns"][0]) - t_fault) / 1e6
        damping = in_fault[(in_fault["flags"] & FLAG_MOTORS_ON) != 0]
        max_cmd = float(np.abs(damping["motor_torque_cmd"]).max()) if len(damping) else 0.0
        self.figures["fault_detect_ms"], self.figures["fault_off_ms"] = detect_ms, off_ms
        self.t_fault = t_fault
        status = self.status()
        # FAULT once a motor missed missing_reply_ticks in a row spanning missing_reply_time_s
        detect_limit_ms = (max(safety["missing_reply_ticks"] * period_s, safety["missing_reply_time_s"])
                           + 3 * period_s) * 1e3
        off_limit_ms = detect_limit_ms + (self.cfg["control"]["damping_time_s"] + 3 * period_s) * 1e3
        figures = {"motor": motor["name"], "channel": channel, "dropped_frames": n_dropped,
                   "fault_detect_ms": round(detect_ms, 1), "motors_off_ms": round(off_ms, 1),
                   "damping_ticks": int(len(damping)), "damping_max_cmd_Nm": round(max_cmd, 3),
                   "faults": status.get("faults"), "mode_after": status.get("mode")}
        problems = []
        if detect_ms > detect_limit_ms:
            problems.append(f"FAULT {detect_ms:.1f} ms after the replies stopped (limit {detect_limit_ms:.0f} ms)")
        if off_ms > off_limit_ms:
            problems.append(f"motors off {off_ms:.1f} ms after the fault (limit {off_limit_ms:.0f} ms)")
        if max_cmd > max(self.cfg.torque_limits_Nm) + 1e-9:
            problems.append(f"damping commanded {max_cmd:.2f} Nm, over the torque limit")
        if motor["name"] not in json.dumps(status.get("faults")):
            problems.append(f"the daemon's faults {status.get('faults')} do not name {motor['name']}")
        if (self.states.records(since_ns=int(off["stamp_ns"][0]))["flags"] & FLAG_MOTORS_ON).any():
            problems.append("the motors came back on before a reset")
        if problems:
            raise StepFailed("; ".join(problems) + f" ({figures})")
        return figures

    def step_recover(self) -> dict:
        self.command("reset")
        self.states.wait_for("mode DISABLED after reset", self.mode_is("DISABLED"), 10.0)
        self.command("enable")
        hold = self.states.wait_for("mode HOLD after the re-enable", self.mode_is("HOLD"), 10.0)
        time.sleep(1.0)  # the silenced motor answers again: no new fault
        since = self.states.records(since_ns=int(hold["stamp_ns"]))
        if (since["mode"] == MODE["FAULT"]).any():
            raise StepFailed(f"FAULT again after the re-enable: {self.status().get('faults')}")
        self.command("disable")
        disabled = self.states.wait_for("mode DISABLED, motors off",
                                        lambda r: r["mode"] == MODE["DISABLED"] and not r["flags"] & FLAG_MOTORS_ON,
                                        10.0)
        return {"held_ticks": int(len(since)), "final": describe(disabled)}

    def step_loop(self) -> dict:
        rec = self.states.records()
        on = rec[(rec["flags"] & FLAG_MOTORS_ON) != 0]
        normal = on[on["stamp_ns"] < self.t_fault] if hasattr(self, "t_fault") else on
        if len(normal) < 2:
            raise StepFailed(f"only {len(normal)} state messages with the motors on")
        in_time = 100.0 * float(np.mean((normal["flags"] & FLAG_REPLY_MISSING) == 0))
        span_s = (int(rec["stamp_ns"][-1]) - int(rec["stamp_ns"][0])) / 1e9
        ticks = int(rec["tick"][-1]) - int(rec["tick"][0]) + 1
        measured_hz = (ticks - 1) / span_s if span_s > 0 else 0.0
        gaps = int(np.count_nonzero(np.diff(rec["seq"].astype(np.int64)) != 1))
        self.figures.update(ticks=ticks, measured_hz=measured_hz, in_time=in_time)
        figures = {"ticks": ticks, "state_messages": int(len(rec)), "seq_gaps": gaps,
                   "measured_rate_hz": round(measured_hz, 2), "configured_rate_hz": self.rate_hz,
                   "ticks_motors_on_before_fault": int(len(normal)), "replies_in_time_pct": round(in_time, 3),
                   "overruns": int(rec["overruns"][-1]), "jitter_p99_us": float(rec["jitter_p99_us"][-1]),
                   "compute_p99_us": float(rec["compute_p99_us"][-1]),
                   "jitter_max_us": float(rec["jitter_us"].max()), "compute_max_us": float(rec["compute_us"].max())}
        problems = []
        if in_time < self.args.min_in_time:
            problems.append(f"every reply in time on {in_time:.2f} % of the ticks (want >= {self.args.min_in_time})")
        if abs(measured_hz - self.rate_hz) > 0.02 * self.rate_hz:
            problems.append(f"measured {measured_hz:.1f} Hz, configured {self.rate_hz:g} Hz")
        if problems:
            raise StepFailed("; ".join(problems) + f" ({figures})")
        return figures

    def step_stop(self) -> dict:
        figures = {}
        for name in ("daemon", "sim"):
            proc = self.procs.get(name)
            if proc is None:
                continue
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            try:
                rc = proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                raise StepFailed(f"{name} still running {STOP_TIMEOUT_S:.0f} s after SIGTERM") from None
            figures[f"{name}_exit"], figures[f"{name}_stop_s"] = rc, round(time.monotonic() - t0, 2)
            if rc not in (0, -signal.SIGTERM) or (name == "daemon" and rc != 0):
                raise StepFailed(f"{name} exited {rc} on SIGTERM")
        return figures

    def cleanup(self) -> None:
        if self.states is not None:
            self.states.close()
        if self.client is not None:
            self.client.close()
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()

    def summary(self) -> str:
        f = self.figures
        parts = [f"{len(self.cfg['buses'])} buses" if hasattr(self, "cfg") else "no config"]
        if "ticks" in f:
            parts.append(f"{f['ticks']} ticks at {f['measured_hz']:.0f} Hz, replies in time {f['in_time']:.2f} %")
        if "goal_error_mrad" in f:
            parts.append(f"goal error {f['goal_error_mrad']:.1f} mrad")
        if "rms_mrad" in f:
            parts.append(f"tracking rms {f['rms_mrad']:.1f} mrad")
        if "fault_detect_ms" in f:
            parts.append(f"fault stop {f['fault_detect_ms']:.0f} ms (motors off {f['fault_off_ms']:.0f} ms)")
        return ", ".join(parts)


def main() -> int:
    args = parse_args()
    verdict = Verdict.from_env("full")
    shared = Path(os.environ["HIL_SHARED"])
    channels = os.environ.get("HIL_CHANNELS", "vcan0 vcan1").split()
    sc = Scenario(args, verdict, shared)
    # A failed blocking step ends the sequence (what follows needs it); the processes are always stopped.
    blocking = {"vcan links", "config", "daemon and simulator up", "enable"}
    steps = [("vcan links", lambda: check_links(channels, shared)), ("config", sc.step_config),
             ("daemon and simulator up", sc.step_start), ("beltarmctl status --json", sc.step_cli_status),
             ("enable", sc.step_enable),
             ("goto", sc.step_goto), ("track trajectory", sc.step_run),
             ("fault: motor stops answering", sc.step_fault), ("reset, enable, disable", sc.step_recover)]
    try:
        for name, run in steps:
            with verdict.step(name) as fig:
                fig.update(run())
            if name in blocking and not verdict.data["steps"][-1]["ok"]:
                break
        if sc.states is not None:
            with verdict.step("loop figures") as fig:
                fig.update(sc.step_loop())
        if sc.procs:
            with verdict.step("SIGTERM") as fig:
                fig.update(sc.step_stop())
    finally:
        sc.cleanup()
    return verdict.finish(sc.summary())


if __name__ == "__main__":
    sys.exit(main())
