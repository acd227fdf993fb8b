"""The checks of the full HIL scenario (tools/hil/scenario.py): commands through zenoh, judged on the state.

Every check returns its figures or raises StepFailed naming what did not hold. Timings come from the
daemon's state messages (``stamp_ns`` is its CLOCK_MONOTONIC at the tick, the same clock as this
process's ``time.monotonic_ns()`` inside the one VM).
"""
from __future__ import annotations

import json
import subprocess
import threading
import time
from pathlib import Path

import numpy as np

from beltarmd.client import Client, ClientError
from beltarmd.io.zenoh_interface import FLAG_MOTORS_ON, FLAG_REPLY_MISSING, MODE_NAMES, STATE_DTYPE
from verdict import StepFailed
from wire import drop_frames

REPO = Path(__file__).resolve().parents[2]
BELTARMCTL = REPO / ".venv" / "bin" / "beltarmctl"
MODE = {name: i for i, name in enumerate(MODE_NAMES)}
START_TIMEOUT_S = 300.0   # Python start-up of the daemon and the simulator under emulation (CI: 98-113 s)
CTL_TIMEOUT_S = 120.0     # one beltarmctl call, its own start-up included
QUERY_TIMEOUT_S = 30.0    # a reply to a query under emulation: a run's preparation (gateway process) took 6-10 s+
STATUS_KEYS = ("mode", "joint_angle", "joint_velocity", "motor_angle", "motor_torque", "faults", "loop")
LOOP_KEYS = ("rate_hz", "ticks", "overruns", "jitter_p99_us", "jitter_max_us", "compute_p50_us", "compute_p99_us")


def brief(value, limit: int = 300) -> str:
    text = json.dumps(value, default=str)
    return text if len(text) <= limit else text[:limit] + "..."


def describe(record) -> str:
    mode = MODE_NAMES[record["mode"]] if record["mode"] < len(MODE_NAMES) else record["mode"]
    return (f"tick {record['tick']} mode {mode} flags {record['flags']:#x} "
            f"theta {np.round(record['joint_angle'].astype(float), 3).tolist()}")


def mode_is(name: str):
    return lambda record: record["mode"] == MODE[name]


MISSED_DEADLINE_FACTOR = 3.0   # the goal's and the run's error bounds, this many times wider when deadlines were missed


def deadlines_missed(records) -> int:
    """Deadlines the loop skipped between the first and the last of ``records`` (their ``overruns``)."""
    return int(records["overruns"][-1]) - int(records["overruns"][0]) if len(records) > 1 else 0

class StateLog:
    """Every state message of the run, as received (decoded in bulk with STATE_DTYPE when asked)."""

    def __init__(self, client: Client):
        self._payloads: list[bytes] = []
        self._lock = threading.Lock()
        self._sub = client.subscribe_state(self._on_payload)

    def _on_payload(self, payload: bytes) -> None:  # zenoh's thread: keep it short
        if len(payload) == STATE_DTYPE.itemsize:
            with self._lock:
                self._payloads.append(payload)

    def records(self, since_ns: int = 0) -> np.ndarray:
        with self._lock:
            blob = b"".join(self._payloads)
        rec = np.frombuffer(blob, STATE_DTYPE)
        return rec[rec["stamp_ns"] >= since_ns]

    def last(self):
        with self._lock:
            payload = self._payloads[-1] if self._payloads else None
        return None if payload is None else np.frombuffer(payload, STATE_DTYPE)[0]

    def wait_for(self, what: str, predicate, timeout_s: float):
        """The first record received from now on for which predicate(record) holds."""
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


class ArmChecks:
    def __init__(self, args, cfg: dict, shared: Path, check_alive):
        self.args, self.cfg, self.shared, self.check_alive = args, cfg, shared, check_alive
        self.arm_id = cfg["arm_id"]
        self.endpoint = cfg["zenoh"]["listen"][0]
        self.rate_hz = float(cfg["control"]["rate_hz"])
        self.torque_limit_Nm = max(m["torque_limit_Nm"] for m in cfg["motors"])
        self.fault_motor = next(m for m in cfg["motors"] if m["name"] == args.fault_motor)
        self.client: Client | None = None
        self.states: StateLog | None = None
        self.t_inject_ns: int | None = None     # just before the fault's filter is set up
        self.figures: dict = {}

    # ------------------------------------------------------------------ helpers
    def command(self, name: str, *args, **kwargs) -> dict:
        """A client request (enable, goto, ...); StepFailed when refused, unanswered or not reached."""
        t0 = time.monotonic()
        try:                     # asked once: a query that is not answered is a failed step
            reply = getattr(self.client, name)(*args, **kwargs)
        except ClientError as exc:
            raise StepFailed(f"{name}: {exc}") from None
        print(f"hil: {name} -> {brief(reply)} ({time.monotonic() - t0:.1f} s)", flush=True)
        if not reply.get("ok", True) or reply.get("timed_out") or reply.get("state") in ("not_reached", "aborted"):
            faults = ""
            if name != "status" and "FAULT" in json.dumps(reply):  # the verdict names the fault, not only the mode
                faults = f" (faults {brief(self.command('status').get('faults'))})"
            raise StepFailed(f"{name} {brief(args)}: {brief(reply)}{faults}")
        return reply

    def ensure_hold(self, after_failure: bool) -> None:
        """HOLD before a check. After a failed step the arm is brought back (reset a FAULT, enable), so each
        check runs on its own; after a passed one it must still hold: a FAULT or DISABLED then is a defect the
        step names (recovering from it would pass the check on a second try)."""
        status = self.command("status")
        mode = status["mode"]
        if mode == "HOLD":
            return
        if mode in ("MOVING", "TRACKING"):  # a motion still going: it ends in HOLD
            self.states.wait_for("mode HOLD", mode_is("HOLD"), 30.0)
            return
        if not after_failure:
            raise StepFailed(f"the arm left HOLD after the last check passed: {mode} "
                             f"(faults {brief(status.get('faults'))})")
        print(f"hil: arm in {mode} after a failed check, back to HOLD for the next one", flush=True)
        if mode == "FAULT":  # reset only once the damping is over and the motors are off
            self.states.wait_for("the motors off", lambda r: not r["flags"] & FLAG_MOTORS_ON,
                                 self.cfg["control"]["damping_time_s"] + 10.0)
            self.command("reset")
            self.states.wait_for("mode DISABLED after reset", mode_is("DISABLED"), 10.0)
        self.command("enable")
        self.states.wait_for("mode HOLD", mode_is("HOLD"), 10.0)

    def close(self) -> None:
        """Keep every state message for a look afterwards (SHARED/states.npy, STATE_DTYPE records)."""
        if self.states is not None:
            self.states.close()
            np.save(self.shared / "states.npy", self.states.records())
        if self.client is not None:
            self.client.close()

    # ------------------------------------------------------------------ checks
    def connect(self) -> dict:
        """The daemon listens, answers status and publishes state."""
        t0 = time.monotonic()
        deadline = t0 + START_TIMEOUT_S
        while self.client is None:  # client mode: opening fails until the daemon listens
            self.check_alive()
            try:
                self.client = Client(self.endpoint, arm_id=self.arm_id, timeout_s=QUERY_TIMEOUT_S,
                                     raise_refused=False)
            except ClientError:
                if time.monotonic() > deadline:
                    raise StepFailed(f"the daemon did not listen on {self.endpoint} within "
                                     f"{START_TIMEOUT_S:.0f} s") from None
                time.sleep(1.0)
        self.states = StateLog(self.client)
        while self.states.last() is None:
            self.check_alive()
            if time.monotonic() > deadline:
                raise StepFailed(f"no state message from the daemon within {START_TIMEOUT_S:.0f} s")
            time.sleep(0.2)
        status = self.command("status")   # listening and publishing: it answers the first time
        return {"waited_s": round(time.monotonic() - t0, 1), "mode": status.get("mode"),
                "first_state": describe(self.states.last())}

    def enable(self) -> dict:
        self.command("enable")
        return {"state": describe(self.states.wait_for("mode HOLD", mode_is("HOLD"), 10.0))}

    def goto(self) -> dict:
        goal = np.array(self.args.goal)
        t0 = time.monotonic()
        self.command("goto", goal.tolist(), wait=True, timeout_s=60.0)
        waited_s = time.monotonic() - t0
        settled = self.states.wait_for("mode HOLD after the move", mode_is("HOLD"), 5.0)
        time.sleep(0.5)
        settling = self.states.records(since_ns=int(settled["stamp_ns"]))
        recent = settling[-10:]
        error = np.abs(recent["joint_angle"].astype(float).mean(axis=0) - goal)
        self.figures["goal_error_mrad"] = float(error.max() * 1e3)
        tolerance = self.cfg["safety"]["goal_tolerance_rad"]
        # A missed deadline leaves every motor on its last command for another period (40 ms at 50 Hz): a kick
        # the hold gains of the emulated loop settle in about a second. The error is judged against the goal
        # tolerance when the loop kept its deadlines while settling; else against MISSED_DEADLINE_FACTOR
        # times it, the count said (the daemon's own verdict, reached, holds either way).
        missed = deadlines_missed(settling)
        bound = tolerance if missed == 0 else MISSED_DEADLINE_FACTOR * tolerance
        if error.max() > bound:
            raise StepFailed(f"joint error at the goal {np.round(error * 1e3, 2).tolist()} mrad, over "
                             f"{bound * 1e3:g} mrad (safety.goal_tolerance_rad = {tolerance}"
                             f"{f' x {MISSED_DEADLINE_FACTOR:g}: {missed} deadlines missed while settling' if missed else ''})")
        return {"goal_rad": goal.tolist(), "goal_error_mrad": round(self.figures["goal_error_mrad"], 2),
                "per_joint_mrad": np.round(error * 1e3, 2).tolist(), "goto_wait_s": round(waited_s, 1),
                "deadlines_missed_settling": missed, "bound_mrad": bound * 1e3}

    def track(self, after_failure: bool = False) -> dict:
        self.ensure_hold(after_failure)
        names = [self.args.trajectory] if self.args.trajectory else self.command("list")["trajectories"]
        if not names:
            raise StepFailed("the daemon's trajectory library is empty")
        refused = {}
        t_start_ns = time.monotonic_ns()
        for name in names:  # the first one the daemon accepts
            try:
                reply = self.client.run(name, wait=True, timeout_s=120.0)
            except ClientError as exc:
                raise StepFailed(f"run {name}: {exc}") from None
            print(f"hil: run {name} -> {brief(reply)}", flush=True)
            if reply.get("ok", True):
                break
            refused[name] = reply.get("reason")
        else:
            raise StepFailed(f"the daemon refused every trajectory of its library: {refused}")
        if reply.get("state") != "done" or not reply.get("report"):
            raise StepFailed(f"run {name}: {brief(reply)}")
        report = reply["report"]
        rms, final = report["rms_error_rad"] * 1e3, report["final_error_rad"] * 1e3
        self.figures["rms_mrad"] = rms
        # the errors are judged against the lock-step bounds when the loop kept its deadlines through the run;
        # a missed one leaves the motors on their last command for another period (a kick), so then against
        # MISSED_DEADLINE_FACTOR times them, the count said (the daemon's path tolerance held: it is done)
        during = self.states.records(since_ns=t_start_ns)
        missed = deadlines_missed(during)
        factor = 1.0 if missed == 0 else MISSED_DEADLINE_FACTOR
        max_rms, max_final = factor * self.args.max_rms_mrad, factor * self.args.max_final_mrad
        why = f" ({factor:g} x the bound: {missed} deadlines missed during the run)" if missed else ""
        problems = []
        if rms > max_rms:
            problems.append(f"rms error {rms:.1f} mrad > {max_rms:.1f}{why}")
        if final > max_final:
            problems.append(f"final error {final:.1f} mrad > {max_final:.1f}{why}")
        if report["max_motor_torque_Nm"] > self.torque_limit_Nm + 1e-9:
            problems.append(f"max motor torque {report['max_motor_torque_Nm']:.2f} Nm > {self.torque_limit_Nm} Nm")
        if problems:
            raise StepFailed(f"{name}: " + "; ".join(problems))
        return {"trajectory": name, "refused": refused, "deadlines_missed": missed, "max_rms_mrad": max_rms,
                "max_final_mrad": max_final, **report}

    def fault(self, after_failure: bool = False) -> dict:
        """Drop one motor's replies on the wire: FAULT in time, damping within the limits, motors off."""
        motor, safety, control = self.fault_motor, self.cfg["safety"], self.cfg["control"]
        channel = self.cfg["buses"][motor["bus"]]["channel"]
        period_s = 1.0 / self.rate_hz
        self.ensure_hold(after_failure)
        index = self.cfg["motors"].index(motor)
        # the loop figures end here: from now on tc sets the filter up, which drops frames before it returns
        self.t_inject_ns = time.monotonic_ns()
        before = self.states.last()
        if before["mode"] != MODE["HOLD"]:
            raise StepFailed(f"the arm left HOLD before {motor['name']}'s replies were dropped "
                             f"({describe(before)}; faults {self.command('status').get('faults')})")
        with drop_frames(channel, can_id=self.cfg["can"]["reply_can_id"], first_byte=motor["can_id"]) as dropped:
            print(f"hil: replies of {motor['name']} (id {motor['can_id']}) dropped on {channel}", flush=True)
            self.states.wait_for("FAULT and the motors off",
                                 lambda r: r["mode"] == MODE["FAULT"] and not r["flags"] & FLAG_MOTORS_ON,
                                 control["damping_time_s"] + 20.0)
            n_dropped = dropped()
        # tc takes up to seconds under emulation and drops frames before it returns: the replies stopped at
        # the first tick of the run of ticks without this motor's reply that ends in the FAULT (its stamp;
        # the drop began within the period before; a late reply earlier is not the drop). Before it the arm
        # held (a FAULT before it would be the first FAULT); the FAULT must name this motor (below).
        since = self.states.records(since_ns=self.t_inject_ns)
        first_fault = int(np.argmax(since["mode"] == MODE["FAULT"]))
        start = first_fault
        while start > 0 and since["motor_fresh"][start - 1, index] == 0:
            start -= 1
        if start == first_fault:
            raise StepFailed(f"the arm faulted while {motor['name']} still answered "
                             f"(faults {self.command('status').get('faults')}; {n_dropped} frames dropped)")
        t_fault = int(since["stamp_ns"][start])
        after = self.states.records(since_ns=t_fault)
        in_fault = after[after["mode"] == MODE["FAULT"]]
        off = in_fault[(in_fault["flags"] & FLAG_MOTORS_ON) == 0]
        damping = in_fault[(in_fault["flags"] & FLAG_MOTORS_ON) != 0]
        detect_ms = (int(in_fault["stamp_ns"][0]) - t_fault) / 1e6
        off_ms = (int(off["stamp_ns"][0]) - t_fault) / 1e6
        max_cmd = float(np.abs(damping["motor_torque_cmd"]).max()) if len(damping) else 0.0
        damping_s = (off_ms - detect_ms) / 1e3
        self.figures["fault_detect_ms"], self.figures["fault_off_ms"] = detect_ms, off_ms
        status = self.command("status")
        # FAULT once the motor missed missing_reply_ticks in a row spanning missing_reply_time_s: the ticks
        # as the loop ran them (the state stamps; an overrunning guest runs fewer than its rate), 3 more ticks
        n = safety["missing_reply_ticks"]
        ticks_ms = ((int(after["stamp_ns"][n - 1]) - t_fault) / 1e6 if len(after) >= n
                    else n * period_s * 1e3)
        detect_limit_ms = max(ticks_ms, safety["missing_reply_time_s"] * 1e3) + 3 * period_s * 1e3
        off_limit_ms = detect_limit_ms + (control["damping_time_s"] + 3 * period_s) * 1e3
        figures = {"motor": motor["name"], "channel": channel, "dropped_frames": n_dropped,
                   "fault_detect_ms": round(detect_ms, 1), "detect_limit_ms": round(detect_limit_ms, 1),
                   "motors_off_ms": round(off_ms, 1), "off_limit_ms": round(off_limit_ms, 1),
                   "damping_ticks": int(len(damping)), "damping_s": round(damping_s, 3),
                   "damping_max_cmd_Nm": round(max_cmd, 3),
                   "faults": status.get("faults"), "mode_after": status.get("mode")}
        problems = []
        if n_dropped == 0:
            problems.append("tc dropped no frame: the motor's replies were not silenced")
        if detect_ms > detect_limit_ms:
            problems.append(f"FAULT {detect_ms:.1f} ms after the replies stopped (limit {detect_limit_ms:.0f} ms)")
        if off_ms > off_limit_ms:
            problems.append(f"motors off {off_ms:.1f} ms after the fault (limit {off_limit_ms:.0f} ms)")
        if damping_s < control["damping_time_s"] - 2 * period_s:
            problems.append(f"motors off {damping_s * 1e3:.0f} ms after the FAULT, before the "
                            f"{control['damping_time_s'] * 1e3:.0f} ms of damping (control.damping_time_s)")
        if max_cmd > self.torque_limit_Nm + 1e-9:
            problems.append(f"damping commanded {max_cmd:.2f} Nm, over the torque limit")
        if motor["name"] not in json.dumps(status.get("faults")):
            problems.append(f"the daemon's faults {status.get('faults')} do not name {motor['name']}")
        if (self.states.records(since_ns=int(off["stamp_ns"][0]))["flags"] & FLAG_MOTORS_ON).any():
            problems.append("the motors came back on before a reset")
        if problems:
            raise StepFailed("; ".join(problems) + f" ({figures})")
        return figures

    def recover(self) -> dict:
        """The motor answers again: reset, enable (no new fault), disable (motors off)."""
        self.command("reset")
        self.states.wait_for("mode DISABLED after reset", mode_is("DISABLED"), 10.0)
        self.command("enable")
        hold = self.states.wait_for("mode HOLD after the re-enable", mode_is("HOLD"), 10.0)
        time.sleep(1.0)
        since = self.states.records(since_ns=int(hold["stamp_ns"]))
        if (since["mode"] == MODE["FAULT"]).any():
            raise StepFailed(f"FAULT again after the re-enable: {self.command('status').get('faults')}")
        self.command("disable")
        disabled = self.states.wait_for("mode DISABLED, motors off",
                                        lambda r: r["mode"] == MODE["DISABLED"] and not r["flags"] & FLAG_MOTORS_ON,
                                        10.0)
        return {"held_ticks": int(len(since)), "final": describe(disabled)}

    def cli_status(self) -> dict:
        """``beltarmctl status --json``, the command-line contract: one JSON object with its keys."""
        cmd = [str(BELTARMCTL), "--connect", self.endpoint, "--arm", self.arm_id,
               "--query-timeout", str(QUERY_TIMEOUT_S), "status", "--json"]
        t0 = time.monotonic()
        try:
            proc = subprocess.run(cmd, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  timeout=CTL_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            raise StepFailed(f"beltarmctl status --json did not return within {CTL_TIMEOUT_S:.0f} s") from None
        (self.shared / "ctl.log").write_text(f"$ {' '.join(cmd)}\n-> {proc.returncode}\n{proc.stdout}{proc.stderr}")
        try:
            status = json.loads(proc.stdout.strip().splitlines()[-1])
        except (ValueError, IndexError):
            raise StepFailed(f"beltarmctl status --json exited {proc.returncode}, printed no JSON: "
                             f"{(proc.stdout + proc.stderr).strip()[-300:]}") from None
        missing = [k for k in STATUS_KEYS if k not in status] + \
                  [f"loop.{k}" for k in LOOP_KEYS if k not in status.get("loop", {})]
        if proc.returncode != 0 or missing:
            raise StepFailed(f"beltarmctl status --json exited {proc.returncode}, keys missing: {missing}")
        return {"seconds": round(time.monotonic() - t0, 1), "mode": status["mode"], "loop": status["loop"]}

    def loop_figures(self) -> dict:
        """From every state message: ticks, rate, replies in time (motors on, before the fault)."""
        rec = self.states.records()
        on = rec[(rec["flags"] & FLAG_MOTORS_ON) != 0]
        normal = on[on["stamp_ns"] < self.t_inject_ns] if self.t_inject_ns is not None else on
        if len(normal) < 2:
            raise StepFailed(f"only {len(normal)} state messages with the motors on")
        in_time = 100.0 * float(np.mean((normal["flags"] & FLAG_REPLY_MISSING) == 0))
        span_s = (int(rec["stamp_ns"][-1]) - int(rec["stamp_ns"][0])) / 1e9
        ticks = int(rec["tick"][-1]) - int(rec["tick"][0]) + 1
        measured_hz = (ticks - 1) / span_s if span_s > 0 else 0.0
        gaps = int(np.count_nonzero(np.diff(rec["seq"].astype(np.int64)) != 1))
        # every deadline either met or counted: between two state messages the deadlines (their stamps) advance
        # by one period per tick executed plus one per deadline the loop skipped (counted in "overruns")
        period_ns = 1e9 / self.rate_hz
        elapsed = np.diff(rec["stamp_ns"].astype(np.int64)) / period_ns
        accounted = np.diff(rec["tick"].astype(np.int64)) + np.diff(rec["overruns"].astype(np.int64))
        unaccounted = int(np.count_nonzero(np.abs(elapsed - accounted) > 0.01))
        deadlines = int(round(elapsed.sum()))
        skipped = deadlines_missed(rec)
        missed_pct = 100.0 * skipped / deadlines if deadlines else 0.0
        self.figures.update(ticks=ticks, measured_hz=measured_hz, in_time=in_time, missed_pct=missed_pct)
        min_in_time = (self.args.min_in_time if self.args.min_in_time is not None
                       else 100.0 * (1.0 - self.cfg["safety"]["max_reply_loss_fraction"]))
        figures = {"ticks": ticks, "state_messages": int(len(rec)), "seq_gaps": gaps,
                   "measured_rate_hz": round(measured_hz, 2), "configured_rate_hz": self.rate_hz,
                   "deadlines": deadlines, "deadlines_skipped": skipped, "missed_pct": round(missed_pct, 2),
                   "unaccounted_steps": unaccounted,
                   "ticks_motors_on_before_fault": int(len(normal)), "replies_in_time_pct": round(in_time, 3),
                   "min_in_time_pct": min_in_time,
                   "overruns": int(rec["overruns"][-1]), "jitter_p99_us": float(rec["jitter_p99_us"][-1]),
                   "compute_p99_us": float(rec["compute_p99_us"][-1]),
                   "jitter_max_us": float(rec["jitter_us"].max()), "compute_max_us": float(rec["compute_us"].max())}
        try:                    # the daemon's own count per bus (late, missing, send errors) and per motor
            status = self.command("status")
            figures["bus_stats"] = status.get("bus_stats")
            figures["motor_replies"] = status.get("motor_replies")
        except StepFailed as exc:
            figures["bus_stats"] = f"status: {exc}"
        problems = []
        # replies: the daemon's own bound (it faults when a motor loses more than safety.max_reply_loss_fraction);
        # how many deadlines a slow guest misses is the emulator's speed, not a property of the daemon (CI saw
        # 44-49 Hz at 50), so the rate is judged by its accounting, not by a fraction of the configured rate
        if in_time < min_in_time:
            problems.append(f"every reply in time on {in_time:.2f} % of the ticks (want >= {min_in_time:g})")
        if unaccounted:
            problems.append(f"{unaccounted} steps between state messages where the deadlines advanced by other than "
                            f"the ticks executed plus the deadlines counted as skipped")
        if problems:
            raise StepFailed("; ".join(problems) + f" ({figures})")
        return figures

    def summary(self) -> str:
        f = self.figures
        parts = [f"{len(self.cfg['buses'])} buses"]
        if "ticks" in f:
            parts.append(f"{f['ticks']} ticks at {f['measured_hz']:.0f} Hz ({f['missed_pct']:.1f} % of the deadlines "
                         f"skipped, each counted), replies in time {f['in_time']:.2f} %")
        if "goal_error_mrad" in f:
            parts.append(f"goal error {f['goal_error_mrad']:.1f} mrad")
        if "rms_mrad" in f:
            parts.append(f"tracking rms {f['rms_mrad']:.1f} mrad")
        if "fault_detect_ms" in f:
            parts.append(f"fault stop {f['fault_detect_ms']:.0f} ms (motors off {f['fault_off_ms']:.0f} ms)")
        return ", ".join(parts)
