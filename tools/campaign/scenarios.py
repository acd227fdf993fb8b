"""The campaign's scenarios: each drives the daemon (through zenoh, as any client would), injects a fault in
the simulator at run time and judges what the daemon did from its replies, ``status`` and the state
messages it published (every tick). Each returns ``(held, detail)``: the pass criterion and what was measured.

Scenarios share one daemon (``Campaign.rig``) and bring it back to HOLD between them; those that end the
daemon (signals) start their own.
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

from beltarmd.daemon.realtime import keep_off_core

from .harness import FLAG_MOTORS_ON, FLAG_REPLY_MISSING, MODES, REPO, Rig, jitter_figures

SCENARIOS: list = []
TRAJECTORY = "hop"                     # planned once per campaign (beltarm plan), see Campaign.trajectory_dir
HOME = [0.0, 0.0, 0.0, 0.0]
FAR = [0.8, 0.8, 1.0, 3.0]            # a goto that lasts about 0.6 s (joint 1 at 3 rad/s, 10 rad/s^2)
JITTER_P99_GOAL_US = 50.0
JITTER_WAKE_SLACK_US = 180.0           # cyclictest p99.9 at FIFO 80 on this VM, 2026-12-21: 172-184 us
SAFE_STOP_S = 2.0                      # SIGTERM/SIGINT: stopped and motors off within this (the loop's stamps)
EXIT_HANG_S = 30.0                     # ... and the process gone within this (a hang, not a timing bound)


def scenario(name: str, ci: bool = False):
    """Register ``fn(campaign) -> (held, detail)``; ``ci``: part of the short subset run in the test suite."""
    def register(fn):
        SCENARIOS.append((name, fn, ci))
        return fn
    return register


class Campaign:
    """The shared daemon, its work directory and what the scenarios need to know about the arm."""

    def __init__(self, workdir: Path):
        self.workdir = Path(workdir)
        self.trajectory_dir = self.workdir / "trajectories"
        self._rig = None
        self.rigs: list[Rig] = []
        self.after_failure = False      # the last scenario run did not hold (or broke): see _home

    def run(self, fn) -> tuple[bool, str]:
        """``fn(self)``, the scenario's ``(held, detail)``; notes whether it held."""
        self.after_failure = True
        held, detail = fn(self)
        self.after_failure = not held
        return held, detail

    def plan_trajectory(self) -> None:
        """A short iLQR trajectory (0.6 s, home to a pose) for the tracking scenarios."""
        path = self.trajectory_dir / f"{TRAJECTORY}.npz"
        if path.exists():
            return
        self.trajectory_dir.mkdir(parents=True, exist_ok=True)
        subprocess.run([str(Path(sys.executable).parent / "beltarm"), "plan", "--q0", "0", "0", "0", "0",
                        "--qf", "0.5", "0.4", "0.3", "0.2", "--tf", "0.6", "--max-iterations", "60",
                        "--output", str(path), "--quiet"], check=True, capture_output=True, cwd=REPO)

    @property
    def rig(self) -> Rig:
        if self._rig is None or not self._rig.daemon.alive():
            self.plan_trajectory()
            self._rig = self.new_rig("shared")
        return self._rig

    def new_rig(self, name: str, overrides: dict | None = None) -> Rig:
        """A daemon of its own. Its loop is pinned to core 0 (``control.cpu``): other beltarmd instances on
        this shared machine take the default, the last core, and two real-time loops on one core would
        starve each other."""
        self.plan_trajectory()
        if name != "shared":
            self.stop_shared()
        overrides = {**(overrides or {}), "control": {"cpu": 0, **(overrides or {}).get("control", {})}}
        rig = Rig(self.workdir, overrides=overrides, trajectory_dir=self.trajectory_dir, name=name)
        self.rigs.append(rig)
        return rig

    def stop_shared(self) -> None:
        """Two daemons on two cores cannot both run in real time (two spinning loops, two simulators just
        below them): a scenario with a daemon of its own stops the shared one, which starts again when
        next asked for."""
        if self._rig is not None and self._rig.daemon.alive():
            self._rig.close()
        self._rig = None

    def close(self) -> None:
        for rig in self.rigs:
            if rig.daemon.alive() or rig.daemon.returncode is None:
                rig.close()


# ---------------------------------------------------------------------------------------------- helpers
def _home(c: Campaign, rig: Rig) -> None:
    """The arm at HOME in HOLD before a scenario: a goto home that does not reach fails the scenario with
    its reason. A scenario that faults the arm on purpose resets it itself (the operator's reset); a FAULT
    left by one that held is a defect, named here (resetting it would pass the check on a second try);
    after one that did not hold (:meth:`Campaign.run`) the arm is brought back."""
    s = rig.status()
    if s["mode"] == "FAULT" and not c.after_failure:
        raise RuntimeError(f"the arm was left in FAULT by the scenario before, which held: {s['faults']}")
    rig.recover()
    g = rig.client.goto(HOME, wait=True, timeout_s=10)
    if g.get("state") != "reached":
        raise RuntimeError(f"could not go home before the scenario: {g}")
    time.sleep(0.1)          # past the goal rate limit (a goto home from home is over at once)


def _counters(rig: Rig) -> dict:
    return rig.faults()["counters"]


def _delta(after: dict, before: dict) -> dict:
    return {k: after[k] - before[k] for k in after}


def _bus_delta(after: dict, before: dict) -> dict:
    """Differences of the bus statistics (per-motor lists summed, per-bus dicts summed)."""
    out = {}
    for k, v in after.items():
        if isinstance(v, list):
            out[k] = int(sum(v) - sum(before[k]))
        elif isinstance(v, dict):
            out[k] = int(sum(v.values()) - sum(before[k].values()))
        elif isinstance(v, (int, float)):
            out[k] = v - before[k]
    return out


def _fault_watch(records: np.ndarray, answering=slice(None)) -> dict:
    """The first FAULT in ``records`` and the stretch of ticks with a reply missing just before it; speeds
    of the motors in ``answering`` (rad/s, measured: a silent motor's is stale)."""
    fault = np.flatnonzero(records["mode"] == MODES["FAULT"])
    if len(fault) == 0:
        return {"fault": False}
    f = int(fault[0])
    missing = (records["flags"] & FLAG_REPLY_MISSING) != 0
    s = f
    while s > 0 and missing[s - 1]:
        s -= 1
    last_ok = max(s - 1, 0)
    stamps = records["stamp_ns"].astype(np.int64)
    after = records[f:]
    damping = after[(after["mode"] == MODES["FAULT"]) & ((after["flags"] & FLAG_MOTORS_ON) != 0)]
    return {"fault": True, "index": f, "latency_ms": (stamps[f] - stamps[last_ok]) * 1e-6,
            "last_ok": last_ok, "missing_before": f - s,
            "damping_ticks": int(len(damping)),
            "speed_at_fault": float(np.abs(records["motor_velocity"][f][answering]).max()),
            "speed_after_damping": (float(np.abs(damping["motor_velocity"][-1][answering]).max()) if len(damping)
                                    else math.nan),
            "speed_max_damping": (float(np.abs(damping["motor_velocity"][:, answering]).max()) if len(damping)
                                  else math.nan),
            "motors_off_after": bool(len(after) and not after["flags"][-1] & FLAG_MOTORS_ON),
            "torque_while_damping": float(np.abs(damping["motor_torque_cmd"]).max()) if len(damping) else 0.0}


def _watchdog_limit_ms(rig: Rig, records: np.ndarray, watch: dict) -> tuple[float, str]:
    """The watchdog's limit after the last reply before ``watch``'s FAULT, and how it is made up: the later
    of ``missing_reply_time_s`` and the ``missing_reply_ticks``-th tick without the reply, as the loop ran
    them (the state records' stamps: a loop that overran ran fewer ticks per ms than its rate)."""
    s = rig.config().safety
    n, time_ms = s.missing_reply_ticks, s.missing_reply_time_s * 1e3
    stamps = records["stamp_ns"].astype(np.int64)
    first_missing, last_ok = watch["index"] - watch["missing_before"], watch["last_ok"]
    nth = first_missing + n - 1
    ticks_ms = (stamps[nth] - stamps[last_ok]) * 1e-6 if nth < len(stamps) else math.inf
    limit = max(time_ms, ticks_ms)
    how = f"{time_ms:.0f} ms" if time_ms >= ticks_ms else f"{n} ticks, which took {ticks_ms:.0f} ms here"
    return limit, how


def _flowing(records: np.ndarray, seconds: float) -> tuple[bool, str]:
    """State kept flowing: a message for >= 99 % of the ticks the loop executed (the sequence counter: a
    jump is a lost message), few gaps, and the loop ran on (at least half its rate: a busy machine runs
    fewer ticks, each still published)."""
    if len(records) < 2:
        return False, "no state messages"
    seq = records["seq"].astype(np.int64)
    gaps = int((np.diff(seq) != 1).sum())
    received = (len(records) - 1) / max(int(seq[-1] - seq[0]), 1)
    span_s = (int(records["stamp_ns"][-1]) - int(records["stamp_ns"][0])) * 1e-9
    rate = (len(records) - 1) / span_s
    rate_hz = float(np.median(1e9 / np.maximum(np.diff(records["stamp_ns"].astype(np.int64)), 1)))
    return (received >= 0.99 and gaps <= 5 and rate >= 0.5 * rate_hz,
            f"state {rate:.0f} msg/s over {span_s:.2f} s, {received:.1%} of the published ones, {gaps} gaps")


BUSY_OVERRUN_FRACTION = 0.005          # a loop that misses more of its deadlines at rest runs on a busy machine


def _overrun_fraction(records: np.ndarray) -> float:
    """Deadlines the loop missed per tick within ``records`` (the state's cumulative ``overruns``)."""
    if len(records) < 2:
        return 0.0
    return (int(records["overruns"][-1]) - int(records["overruns"][0])) / (len(records) - 1)


def _safe_under_load(status: dict) -> bool:
    """What must hold on a busy machine when timing cannot: HOLD, or a FAULT that is the overrun-streak
    safe stop (the loop could not keep its deadlines, so it stopped the arm) and nothing else."""
    if status["mode"] in ("HOLD", "MOVING") and not status["faults"]:
        return True
    return (status["mode"] == "FAULT" and bool(status["faults"])
            and all("deadlines missed in a row" in f for f in status["faults"]))


def _states(goals) -> list:
    """The final states of goal records, with the reason of those that did not end well."""
    return [g.get("state") if g.get("state") in ("reached", "done") else f"{g.get('state')}: {g.get('reason')}"
            for g in goals]


END_TICKS = 20      # the run's end pose: the median error over its last this many tracking ticks


def _run(rig: Rig, timeout_s=10.0) -> dict:
    """The trajectory run to its end; ``result["truth"]``: the daemon's measured joint angles against the
    plant's truth (the simulator's own stream) over the run's tracking ticks (``estimate_against_truth``);
    ``result["end_error_rad"]``: the median of |measured - reference| over the last ``END_TICKS`` of them
    (the report's final error is one tick's: a reply lost or late there is the estimate's, not the pose's)."""
    m, t = rig.log.mark(), rig.truth_mark()
    result = rig.client.run(TRAJECTORY, wait=True, timeout_s=timeout_s)
    time.sleep(0.05)
    rec = rig.log.array(m)
    tracking = rec["mode"] == MODES["TRACKING"]
    result["truth"] = rig.estimate_against_truth(rec, tracking, t)
    end = rec[tracking][-END_TICKS:]
    error = np.linalg.norm(end["joint_angle"].astype(float) - end["reference_joint_angle"].astype(float), axis=1)
    result["end_error_rad"] = float(np.median(error)) if len(end) else math.nan
    result["overrun_fraction"] = _overrun_fraction(rec[tracking])
    return result


# ---------------------------------------------------------------------------------------------- 1, 2: reply loss
@scenario("loss_1pct_tracking", ci=True)
def loss_1pct(c: Campaign):
    rig = c.rig
    _home(c, rig)
    base = _run(rig)
    _home(c, rig)
    counters, bus = _counters(rig), rig.status()["bus_stats"]
    rig.faults(drop_fraction=0.01)
    lossy = _run(rig)
    rig.faults(drop_fraction=0.0)
    dropped = _delta(_counters(rig), counters)["dropped"]
    missing = _bus_delta(rig.status()["bus_stats"], bus)["missing"]
    s = rig.status()
    if base.get("state") != "done" or lossy.get("state") != "done":
        return False, (f"run not done: baseline {base.get('state')} {base.get('reason')}, 1 % loss "
                       f"{lossy.get('state')} {lossy.get('reason')}")
    b, r = base["report"], lossy["report"]
    bound_rms = max(5e-3, 1.5 * b["rms_error_rad"])
    tb, tr = base["truth"], lossy["truth"]      # the measured state against the plant's truth
    bound_truth = max(3e-3, 2.0 * tb["rms_rad"])
    # the premise is 1 % loss: where the machine itself made many more replies late (missing beyond the
    # dropped ones) or the loop missed deadlines, tracking is not judged, only that the run went on (printed)
    own_late = missing - dropped
    busy = (own_late > dropped // 2 or max(base["overrun_fraction"], lossy["overrun_fraction"]) > BUSY_OVERRUN_FRACTION)
    tracked = (r["rms_error_rad"] <= bound_rms and lossy["end_error_rad"] <= base["end_error_rad"] + 1e-3
               and tr["rms_rad"] <= bound_truth)
    held = (tracked or busy) and s["mode"] == "HOLD" and dropped > 0 and missing >= dropped
    note = (f"; busy machine ({own_late} replies late beyond the dropped, deadlines missed "
            f"{lossy['overrun_fraction']:.1%} of the run's ticks): tracking not judged" if busy and not tracked else "")
    return held, (f"rms {r['rms_error_rad'] * 1e3:.2f} mrad (no loss {b['rms_error_rad'] * 1e3:.2f}, bound "
                  f"{bound_rms * 1e3:.1f}), end (median of the last {END_TICKS} ticks) "
                  f"{lossy['end_error_rad'] * 1e3:.2f} mrad (no loss {base['end_error_rad'] * 1e3:.2f}, bound +1.0), "
                  f"final tick {r['final_error_rad'] * 1e3:.2f} (no loss {b['final_error_rad'] * 1e3:.2f}); measured vs the plant's truth rms {tr['rms_rad'] * 1e3:.2f} mrad "
                  f"(no loss {tb['rms_rad'] * 1e3:.2f}, bound {bound_truth * 1e3:.1f}); "
                  f"{dropped} replies dropped, {missing} missing counted; "
                  f"{s['mode']}{note}")


@scenario("loss_10pct_policy")
def loss_10pct(c: Campaign):
    """10 % loss: with the default policy (safety.max_reply_loss_fraction above 10 %) the run goes on with
    every stale tick flagged in the state; a daemon configured stricter (5 %) faults."""
    expected = 1 - 0.9 ** 4                       # ticks with at least one of 4 replies lost
    rig = c.rig
    limit = rig.config().safety.max_reply_loss_fraction
    _home(c, rig)
    m = rig.log.mark()
    rig.faults(drop_fraction=0.10)
    run = _run(rig)
    rig.faults(drop_fraction=0.0)
    rec = rig.log.array(m)
    flagged = float(((rec["flags"] & FLAG_REPLY_MISSING) != 0).mean()) if len(rec) else 0.0
    report = run.get("report") or {}
    go_on = (run.get("state") == "done" if limit > 0.1 else run.get("state") == "aborted") and flagged >= 0.8 * expected
    strict = c.new_rig("strict-loss", {"safety": {"max_reply_loss_fraction": 0.05}})
    try:
        _home(c, strict)
        strict.faults(drop_fraction=0.10)
        t0 = time.monotonic()
        strict.request("run", trajectory=TRAJECTORY, client=strict.client.client_id)
        s = strict.wait_mode("FAULT", timeout_s=3.0)
        dt = time.monotonic() - t0
    finally:
        strict.close()
    reason = s["faults"][-1] if s["faults"] else ""
    faults = s["mode"] == "FAULT" and "max_reply_loss_fraction" in reason
    return go_on and faults, (
        f"default policy (FAULT above {limit:.0%} per window): run {_states([run])}, rms "
        f"{report.get('rms_error_rad', math.nan) * 1e3:.2f} mrad, {flagged:.0%} of the ticks flagged 'reply missing' "
        f"(expected >= {expected:.0%}); max_reply_loss_fraction 0.05: {s['mode']} after {dt:.2f} s: '{reason}'")


# ---------------------------------------------------------------------------------------------- 3-5: silence, bus-off
@scenario("silence_burst_50ms_one_bus", ci=True)
def silence_burst(c: Campaign):
    rig = c.rig
    _home(c, rig)
    bus = "can0"
    motors = [i for i, m in enumerate(rig.config().motors) if m.bus == bus]
    m = rig.log.mark()
    t0 = time.monotonic()
    rig.faults(silent_motors=motors)
    time.sleep(0.05)
    rig.faults(silent_motors=[])
    time.sleep(rig.config().control.damping_time_s + 0.3)
    rec = rig.log.array(m)
    w = _fault_watch(rec)
    flowing, flow = _flowing(rec, time.monotonic() - t0)
    if not w["fault"]:
        return False, f"no FAULT ({flow})"
    limit, how = _watchdog_limit_ms(rig, rec, w)
    expected_damping = rig.config().control.damping_time_s * 1e3
    held = (limit - 1.0 <= w["latency_ms"] <= limit + 10.0 and w["damping_ticks"] >= 0.9 * expected_damping
            and w["motors_off_after"] and flowing)
    rig.recover()                                    # the operator's reset
    return held, (f"motors {motors} on {bus} silent 50 ms: FAULT {w['latency_ms']:.1f} ms after their last reply "
                  f"(watchdog: {how}), damping {w['damping_ticks']} ticks, then motors off; {flow}")


@scenario("motor_silent_for_good", ci=True)
def motor_silent(c: Campaign):
    rig = c.rig
    _home(c, rig)
    m = rig.log.mark()
    t0 = time.monotonic()
    rig.request("goto", joint_angle=FAR, client=rig.client.client_id)
    time.sleep(0.25)                              # mid-motion
    rig.faults(silent_motors=[2])
    time.sleep(rig.config().control.damping_time_s + 0.3)
    s = rig.status()
    rec = rig.log.array(m)
    w = _fault_watch(rec, answering=[0, 1, 3])
    flowing, flow = _flowing(rec, time.monotonic() - t0)
    rig.clear_faults()
    if not w["fault"]:
        return False, f"no FAULT: {s['mode']} ({flow})"
    limit, how = _watchdog_limit_ms(rig, rec, w)
    expected_damping = rig.config().control.damping_time_s * 1e3
    held = (limit - 1.0 <= w["latency_ms"] <= limit + 10.0 and "m3" in s["faults"][0]
            and w["damping_ticks"] >= 0.9 * expected_damping and w["speed_at_fault"] > 1.0
            and w["speed_max_damping"] <= 1.2 * w["speed_at_fault"]         # braked, never driven ...
            and w["speed_after_damping"] < 0.75 * w["speed_at_fault"]       # ... though gravity pulls it down
            and w["motors_off_after"] and flowing)
    rig.recover()                                    # the operator's reset
    return held, (f"motor m3 silent mid-move: FAULT {w['latency_ms']:.1f} ms after its last reply (watchdog: "
                  f"{how}): '{s['faults'][0]}'; the others damped {w['damping_ticks']} ticks "
                  f"(by the motors' kd), their speed {w['speed_at_fault']:.1f} rad/s at the fault, "
                  f"at most {w['speed_max_damping']:.1f}, {w['speed_after_damping']:.1f} at the end (falling, damped), "
                  f"then off; {flow}")


@scenario("bus_off_and_reset", ci=True)
def bus_off(c: Campaign):
    rig = c.rig
    _home(c, rig)
    m = rig.log.mark()
    rig.faults(bus_off=["can1"])
    s = rig.wait_mode("FAULT", timeout_s=2.0)
    w = _fault_watch(rig.log.array(m))
    detected = s["bus"].get("can1") == "bus-off"
    reason = s["faults"][-1] if s["faults"] else ""
    time.sleep(rig.config().control.damping_time_s + 0.1)
    rig.request("reset")
    enable_off = rig.request("enable")           # the bus is still off: enabling must not stick
    time.sleep(0.1)
    still_off = rig.status()
    rig.faults(bus_off=[])
    end = time.monotonic() + 2.0
    while rig.status()["bus"].get("can1") != "ok" and time.monotonic() < end:
        time.sleep(0.02)
    time.sleep(rig.config().control.damping_time_s + 0.1)
    reset = rig.request("reset")
    enable = rig.request("enable")
    goal = rig.client.goto([0.1, 0.1, 0.0, 0.0], wait=True, timeout_s=10)
    # with the bus still off, enable is refused (the motors on can1 are silent) or, if it went through, faults
    held = (s["mode"] == "FAULT" and "bus-off" in reason and detected and still_off["mode"] in ("FAULT", "DISABLED")
            and not (enable_off.get("ok") and still_off["mode"] == "HOLD")
            and reset.get("ok") and enable.get("ok") and goal.get("state") == "reached")
    return held, (f"FAULT {w.get('latency_ms', float('nan')):.1f} ms after the last good tick: '{reason}', bus "
                  f"state {s['bus']}; enable while off -> {enable_off.get('mode') or enable_off.get('reason')} then "
                  f"{still_off['mode']}; "
                  f"bus back: reset {reset.get('mode')}, enable {enable.get('mode')}, goto {goal.get('state')}")


# ---------------------------------------------------------------------------------------------- 6, 7: bad replies
@scenario("corrupt_and_out_of_range_replies", ci=True)
def corrupt_replies(c: Campaign):
    rig = c.rig
    _home(c, rig)
    counters, bus = _counters(rig), rig.status()["bus_stats"]
    m = rig.log.mark()
    rig.faults(corrupt_fraction=0.01, out_of_range_fraction=0.01)
    goals = [rig.client.goto(q, wait=True, timeout_s=10) for q in (FAR, HOME)]
    rig.faults(corrupt_fraction=0.0, out_of_range_fraction=0.0)
    time.sleep(0.05)
    injected = _delta(_counters(rig), counters)
    d = _bus_delta(rig.status()["bus_stats"], bus)
    rec = rig.log.array(m)
    mu = rec["motor_angle"].astype(float)
    jump = float(np.abs(np.diff(mu, axis=0)).max()) if len(mu) > 1 else 0.0
    rim = float(np.abs(mu).max())
    bad = injected["corrupted"] + injected["out_of_range"]
    rejected = d["rejected_range"] + d["rejected_implausible"] + d["rejected_length"]
    s = rig.status()
    # a corrupted position used would jump by half the range (25 rad), an out-of-range one sit at the rim
    # every bad reply rejected (a reply both out of range and corrupted counts twice but is rejected once);
    # a few valid replies may be rejected too (the plausibility check judges against the last accepted one)
    held = (bad > 0 and 0.95 * bad <= rejected <= 1.2 * bad + 2 and jump < 1.0 and rim < 20.0
            and all(g.get("state") == "reached" for g in goals) and s["mode"] == "HOLD")
    return held, (f"{injected['corrupted']} corrupted + {injected['out_of_range']} out-of-range replies injected, "
                  f"{rejected} rejected{f' ({rejected - bad} valid ones among them)' if rejected > bad else ''} "
                  f"(length {d['rejected_length']}, range {d['rejected_range']}, implausible "
                  f"{d['rejected_implausible']}); largest motor-angle step between state messages {jump * 1e3:.0f} "
                  f"mrad, "
                  f"largest |mu| {rim:.2f} rad (the rim is 25): none used; goals {_states(goals)}")


@scenario("unknown_can_ids", ci=True)
def unknown_ids(c: Campaign):
    rig = c.rig
    _home(c, rig)
    counters, bus = _counters(rig), rig.status()["bus_stats"]
    rig.faults(unknown_id_fraction=0.02)
    goals = [rig.client.goto(q, wait=True, timeout_s=10) for q in (FAR, HOME)]
    rig.faults(unknown_id_fraction=0.0)
    time.sleep(0.05)
    injected = _delta(_counters(rig), counters)["unknown_id"]
    counted = _bus_delta(rig.status()["bus_stats"], bus)["unknown_id"]
    s = rig.status()
    held = (injected > 0 and counted == injected and all(g.get("state") == "reached" for g in goals)
            and s["mode"] == "HOLD")
    return held, (f"{injected} replies with unknown ids injected, {counted} counted as unknown_id and ignored; "
                  f"goals {_states(goals)}, {s['mode']}")


# ---------------------------------------------------------------------------------------------- 8, 9: bad input
def _bad_trajectories(c: Campaign) -> dict:
    """Trajectory files made from the good one: absurd time steps and durations, a NaN, a reversed clock."""
    import dataclasses

    from beltarmd.planning.library import load_trajectory
    good = load_trajectory(c.trajectory_dir / f"{TRAJECTORY}.npz")
    out_dir = c.trajectory_dir / "invalid"      # inside the library (run by path), not among its names
    out_dir.mkdir(exist_ok=True)
    made = {}

    def variant(name, **changes):   # written with numpy directly: save_trajectory would refuse them
        path = out_dir / f"{name}.npz"
        np.savez(path, **{k: np.asarray(v, dtype=float) for k, v in
                          {**{f.name: getattr(good, f.name) for f in dataclasses.fields(good)
                              if f.name not in ("gain_space", "meta")}, **changes}.items()},
                 gain_space=np.array(good.gain_space), meta=np.array(json.dumps(good.meta)))
        made[name] = str(path)
    variant("hour_long_steps", time=good.time * 6000.0)            # 1 h for 600 steps: dt 6 s
    variant("microsecond", time=good.time * 1e-3)                  # 0.6 ms in all
    variant("reversed_clock", time=good.time[::-1].copy())
    nan = good.joint_angle.copy()
    nan[100, 1] = np.nan
    variant("nan_angle", joint_angle=nan)
    far = good.joint_angle.copy()
    far[300:, 0] = 3.5                                            # beyond joint 1's limit of 3.3 rad
    variant("outside_limits", joint_angle=far)
    return made


@scenario("invalid_goals_refused", ci=True)
def invalid_goals(c: Campaign):
    rig = c.rig
    _home(c, rig)
    before = rig.status()
    goal_id = before["goal"]["id"] if before["goal"] else 0
    m = rig.log.mark()
    cases = {
        "nan": {"joint_angle": [float("nan"), 0, 0, 0]}, "inf": {"joint_angle": [0, float("inf"), 0, 0]},
        "-inf": {"joint_angle": [0, 0, float("-inf"), 0]}, "three": {"joint_angle": [0.1, 0.1, 0.1]},
        "five": {"joint_angle": [0.1] * 5}, "empty": {"joint_angle": []}, "missing": {},
        "outside_limits": {"joint_angle": [0, 3.1, 0, 0]}, "far_outside": {"joint_angle": [1e6, 0, 0, 0]},
        "huge_int": {"joint_angle": [10 ** 400, 0, 0, 0]}, "string": {"joint_angle": "0000"},
        "strings": {"joint_angle": ["0.1", "0", "0", "0"]}, "bools": {"joint_angle": [True, False, False, False]},
        "mapping": {"joint_angle": {"a": 1, "b": 2, "c": 3, "d": 4}}, "nested": {"joint_angle": [[0.1], 0, 0, 0]},
        "null": {"joint_angle": None}, "duration_field": {"joint_angle": [0.1, 0.1, 0, 0], "duration_s": -1},
        "absurd_duration": {"joint_angle": [0.1, 0.1, 0, 0], "duration_s": 1e9},
    }
    results = {}
    for name, args in cases.items():
        results[f"goto:{name}"] = rig.request("goto", **args)
    for name, path in _bad_trajectories(c).items():
        results[f"run:{name}"] = rig.request("run", trajectory=path)
    for name, args in {"no_such": {"trajectory": "no-such-trajectory"}, "not_npz": {"trajectory": "/etc/hostname"},
                       "number": {"trajectory": 7}, "feedback": {"trajectory": TRAJECTORY, "feedback": "bang-bang"},
                       "feedforward_str": {"trajectory": TRAJECTORY, "feedforward": "no"}}.items():
        results[f"run:{name}"] = rig.request("run", **args)
    time.sleep(0.1)
    after = rig.status()
    rec = rig.log.array(m)
    accepted = [k for k, r in results.items() if r.get("ok") or not r.get("reason")]
    # nothing moves: the reference stays where HOLD put it; the arm itself may still settle there (within
    # the goal tolerance: the goto home before counts as reached inside it)
    moved = float(np.abs(np.asarray(after["joint_angle"]) - np.asarray(before["joint_angle"])).max())
    ref_moved = float(np.abs(np.asarray(after["reference_joint_angle"])
                             - np.asarray(before["reference_joint_angle"])).max())
    modes = sorted({int(x) for x in rec["mode"]})
    new_goal = (after["goal"]["id"] if after["goal"] else 0) != goal_id
    held = (not accepted and not new_goal and ref_moved < 1e-9 and moved < rig.config().safety.goal_tolerance_rad
            and modes == [MODES["HOLD"]])
    sample = "; ".join(f"{k}: {results[k]['reason'][:60]}" for k in ("goto:nan", "goto:string", "run:hour_long_steps"))
    return held, (f"{len(results)} bad goals, {len(results) - len(accepted)} refused with a reason"
                  f"{' (accepted: ' + str(accepted) + ')' if accepted else ''}; "
                  f"{'a new goal' if new_goal else 'no new goal'}, the reference moved {ref_moved * 1e3:.3f} mrad, "
                  f"the arm {moved * 1e3:.2f} mrad (settling in HOLD), modes seen {[k for k, v in MODES.items() if v in modes]}. e.g. {sample}")


@scenario("fuzzed_payloads")
def fuzzed_payloads(c: Campaign, examples: int = 10_000):
    from .fuzz import fuzz_daemon
    rig = c.rig
    _home(c, rig)
    out = fuzz_daemon(rig, examples)
    timing = _timing_ok(out["jitter_fuzz"], out["jitter_quiet"])
    busy = out["quiet_overrun_fraction"]
    safe = out["mode_after"] == "HOLD"
    if not timing and busy > BUSY_OVERRUN_FRACTION:   # a busy machine: jitter not judged, the safe stop allowed
        timing, safe = True, _safe_under_load({"mode": out["mode_after"], "faults": out["faults"]})
        out["faults"] = list(out["faults"]) + [f"busy machine: the loop missed {busy:.1%} of its deadlines in the "
                                               f"quiet pauses, so the jitter is not judged"]
    held = (out["cases"] >= examples and not out["failures"] and safe
            and not out["new_goal"] and out["daemon_alive"] and not out["tracebacks"] and timing)
    fails = f"; failures e.g. {out['failures'][:2]}" if out["failures"] else ""
    return held, (f"{out['cases']} malformed payloads ({out['distinct']} distinct) on {len(out['keys']) - 1} keys "
                  f"in {out['seconds']:.1f} s, "
                  f"each answered with a reason ({out['refused_rate_limit']} of them 'too many requests'), "
                  f"{out['estop_cases']} on estop: stopped anyway, payload ignored; {out['mode_after']} throughout"
                  f"{' ' + str(out['faults']) if out['faults'] else ''}; jitter p99 "
                  f"{out['jitter_fuzz']['p99_us']:.0f} us while fuzzed vs {out['jitter_quiet']['p99_us']:.0f} us in "
                  f"the pauses between (compute p99 {out['jitter_fuzz']['compute_p99_us']:.0f} vs "
                  f"{out['jitter_quiet']['compute_p99_us']:.0f} us), {out['overruns']} overruns in {out['ticks']} "
                  f"ticks; "
                  f"{out['tracebacks']} tracebacks in the daemon's log{fails}")


def _rss_mb(pid: int) -> float:
    """Resident memory of process ``pid`` (MB; nan when it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return math.nan


def _gateway_pid(rig: Rig) -> int | None:
    """The daemon's gateway process (``python -m beltarmd.daemon.gateway``), or None."""
    out = subprocess.run(["pgrep", "-P", str(rig.daemon.proc.pid)], capture_output=True, text=True).stdout
    for pid in map(int, out.split()):
        try:
            if b"beltarmd.daemon.gateway" in Path(f"/proc/{pid}/cmdline").read_bytes():
                return pid
        except OSError:
            continue
    return None


ESTOP_FLOOD_GROWTH_MB = 64.0     # the control and the gateway process may each grow this much (allocator, zenoh)
ESTOP_FLOOD_LOG_BYTES = 100_000  # the daemon's log may grow this much for the whole flood


@scenario("viewer_floods_estop_with_large_reasons")
def estop_flood(c: Campaign, estops: int = 100, reason_bytes: int = 900_000):
    """A client allowed to estop (every viewer is) sends ``estops`` estops with ``reason_bytes`` reasons, some
    with a forged log line in them, as fast as it gets replies: each one answered and the arm in FAULT, the
    gateway process the same one and answering ``status``, the control and gateway processes' memory and the log
    bounded, the faults kept short; once the flood stops, a reset clears the FAULT and the arm moves again."""
    rig = c.rig
    _home(c, rig)
    gateway = _gateway_pid(rig)
    daemon_pid = rig.daemon.proc.pid
    rss0 = {"control": _rss_mb(daemon_pid), "gateway": _rss_mb(gateway) if gateway else math.nan}
    log0 = len(rig.daemon.output())
    forged = "\n2026-12-23 10:00:00,000 beltarmd INFO mode FAULT -> DISABLED (reset)\n"
    bad, t0 = [], time.monotonic()
    for i in range(estops):
        reply = rig.request("estop", reason=f"flood {i}{forged if i % 10 == 0 else ' '}" + "r" * reason_bytes)
        if not (reply.get("ok") and reply.get("mode") == "FAULT"):
            bad.append(reply)
    seconds = time.monotonic() - t0
    status = rig.status()
    rss1 = {"control": _rss_mb(daemon_pid), "gateway": _rss_mb(gateway) if gateway else math.nan}
    growth = {k: rss1[k] - rss0[k] for k in rss0}
    log_growth = len(rig.daemon.output()) - log0
    forged_lines = rig.daemon.output()[log0:].count("\n2026-12-23 10:00:00,000")
    faults = status.get("faults", [])
    same_gateway = gateway is not None and _gateway_pid(rig) == gateway and status.get("gateway_restarts") == 0
    rig.recover()                                    # the operator's reset once the flood stopped
    g = rig.client.goto(HOME, wait=True, timeout_s=10)
    held = (not bad and status.get("mode") == "FAULT" and same_gateway
            and all(v <= ESTOP_FLOOD_GROWTH_MB for v in growth.values())
            and log_growth <= ESTOP_FLOOD_LOG_BYTES and forged_lines == 0
            and len(faults) <= 16 and all(len(f) <= 200 for f in faults) and g.get("state") == "reached")
    return held, (f"{estops} estops with {reason_bytes / 1e3:.0f} kB reasons in {seconds:.1f} s: {estops - len(bad)} "
                  f"answered FAULT{', e.g. ' + str(bad[0])[:120] if bad else ''}; gateway process "
                  f"{'the same, answering' if same_gateway else 'NOT the same'} (restarts {status.get('gateway_restarts')}); "
                  f"RSS growth control {growth['control']:+.1f} MB, gateway {growth['gateway']:+.1f} MB (bound "
                  f"{ESTOP_FLOOD_GROWTH_MB:g}); log +{log_growth} bytes (bound {ESTOP_FLOOD_LOG_BYTES}), forged lines "
                  f"{forged_lines}; faults {len(faults)} kept (longest {max(map(len, faults), default=0)} chars), "
                  f"{status.get('faults_dropped')} dropped, {status.get('estops_coalesced')} estops coalesced; "
                  f"after the reset a goto home: {g.get('state')}")


def _off_the_loop_core(pid: int, rig: Rig) -> None:
    """Keep a client process (started just now, no threads yet) off the loop's core: on the arm's computer
    the loop has its core to itself (isolcpus) and clients run elsewhere; on this 2-core machine a
    client flooding from the loop's own core measures the kernel's scheduler, not the daemon."""
    keep_off_core(pid, rig.status()["realtime"].get("cpu"))


# ---------------------------------------------------------------------------------------------- 10: flood
def _timing_ok(loaded: dict, quiet: dict) -> bool:
    """Jitter p99 within the goal (50 us), or within what the same run measured quiet: at most twice the
    quiet p99 plus one of this VM's own late wake-ups (JITTER_WAKE_SLACK_US: cyclictest's p99.9 at the
    loop's priority here). A loop spinning to its deadlines has a quiet p99 of 1-30 us, so a bound of the
    goal alone would judge the machine's wake-ups, not the payloads."""
    if loaded["p99_us"] <= JITTER_P99_GOAL_US:
        return True
    return loaded["p99_us"] <= 2.0 * quiet["p99_us"] + JITTER_WAKE_SLACK_US


FLOOD_SENDER = textwrap.dedent("""
    import json, sys, threading, time
    from beltarmd.client import Client
    from beltarmd.io.zenoh_interface import JSON_ENCODING, key
    endpoint, arm, n, rate = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
    c = Client(endpoint, arm, client_id=f"flood-{sys.argv[5]}", liveliness=False,
               raise_refused=False)
    counts = {"ok": 0, "too many goals": 0, "too many requests": 0, "other": 0, "error": 0}
    lock = threading.Lock()
    def on_reply(reply):
        if reply.ok is None:
            kind = "error"
        else:
            r = json.loads(reply.ok.payload.to_string())
            why = r.get("reason", "")
            kind = "ok" if r.get("ok") else next((k for k in ("too many goals", "too many requests")
                                                  if k in why), "other")
        with lock:
            counts[kind] += 1
    k = key(arm, "goto")
    payloads = [json.dumps({"joint_angle": [0.05 * (i % 2), 0.05 * (i % 2), 0.0, 0.0]}) for i in range(2)]
    t0 = time.monotonic()
    for i in range(n):
        c.session.get(k, handler=on_reply, payload=payloads[i % 2], encoding=JSON_ENCODING, timeout=5.0)
        ahead = t0 + (i + 1) / rate - time.monotonic()
        if ahead > 0:
            time.sleep(ahead)
    sent_s = time.monotonic() - t0
    end = time.monotonic() + 6.0
    while sum(counts.values()) < n and time.monotonic() < end:
        time.sleep(0.02)
    print(json.dumps({"sent_s": sent_s, **counts}), flush=True)
    c.close()
""")


@scenario("goal_flood_10k_per_s")
def goal_flood(c: Campaign, goals: int = 10_000, rate_hz: float = 10_000.0, senders: int = 2):
    """Two sender processes aim at 10 000 goals/s together (this machine's Python may not get there: the
    rate reached is reported). Every goal must be answered: accepted, or refused by the goal rate limit
    (safety.goal_rate_limit_hz) or by the query rate limit of the gateway process (safety.query_rate_limit_hz).
    The senders run off the loop's core (:func:`_off_the_loop_core`)."""
    rig = c.rig
    _home(c, rig)
    m = rig.log.mark()
    time.sleep(1.0)
    quiet_rec = rig.log.array(m)
    quiet = jitter_figures(quiet_rec)
    s0 = rig.status()
    m = rig.log.mark()
    procs = [subprocess.Popen([sys.executable, "-c", FLOOD_SENDER, rig.endpoint, rig.arm_id, str(goals // senders),
                               str(rate_hz / senders), str(i)], stdout=subprocess.PIPE, text=True, cwd=REPO)
             for i in range(senders)]
    for p in procs:
        _off_the_loop_core(p.pid, rig)
    outs = []
    for p in procs:
        out, _ = p.communicate(timeout=120)
        outs.append(json.loads(out.strip().splitlines()[-1]))
    flood = jitter_figures(rig.log.array(m))
    s = rig.status()
    total = {k: sum(o[k] for o in outs) for k in ("ok", "too many goals", "too many requests", "other", "error")}
    sent_s = max(o["sent_s"] for o in outs)
    answered = total["ok"] + total["too many goals"] + total["too many requests"]
    timing = _timing_ok(flood, quiet)
    busy = _overrun_fraction(quiet_rec)
    if timing or busy <= BUSY_OVERRUN_FRACTION:
        held, how = (answered == goals and total["ok"] >= 1 and timing and s["mode"] in ("HOLD", "MOVING")
                     and not s["faults"]), ""
    else:   # the machine is busy: the loop missed deadlines before the flood; judged on what must still hold
        flowing, flow = _flowing(rig.log.array(m), 0.0)
        held = (answered + total["other"] == goals and total["ok"] >= 1 and _safe_under_load(s) and flowing
                and rig.daemon.alive())
        how = (f" [busy machine: the loop missed {busy:.1%} of its deadlines at rest before the flood, so the "
               f"jitter is not judged; judged: every goal answered, HOLD or the overrun-streak safe stop, "
               f"daemon alive, {flow}; faults {s['faults']}]")
    return held, (f"{goals} goals from {senders} processes in {sent_s:.2f} s ({goals / sent_s:.0f}/s reached): "
                  f"{total['ok']} accepted, {total['too many goals']} 'too many goals', {total['too many requests']} "
                  f"'too many requests', {total['other']} other, {goals - answered - total['other']} unanswered; "
                  f"jitter p99 {flood['p99_us']:.0f} us (max {flood['max_us']:.0f}) during the flood vs "
                  f"{quiet['p99_us']:.0f} us quiet (goal {JITTER_P99_GOAL_US:.0f} us), "
                  f"{s['loop']['overruns'] - s0['loop']['overruns']} overruns; {s['mode']}{how}")


# ---------------------------------------------------------------------------------------------- 11: client vanishes
VANISHING_CLIENT = textwrap.dedent("""
    import sys, time
    from beltarmd.client import Client
    c = Client(sys.argv[1], sys.argv[2], client_id="vanishing", raise_refused=False)
    print(c.goto([float(v) for v in sys.argv[3:7]], deadman=True), flush=True)   # it asked for the dead-man
    time.sleep(60)
""")


@scenario("client_vanishes_mid_motion", ci=True)
def client_vanishes(c: Campaign):
    rig = c.rig
    _home(c, rig)
    if rig.config().safety.client_liveliness != "hold":
        return False, "safety.client_liveliness is not 'hold'"
    proc = subprocess.Popen([sys.executable, "-c", VANISHING_CLIENT, rig.endpoint, rig.arm_id,
                             *map(str, FAR)], stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        reply = proc.stdout.readline()
        time.sleep(0.2)
        mode_before = rig.status()["mode"]
        m = rig.log.mark()
        t_kill = time.monotonic_ns()
        proc.kill()                                # SIGKILL: no goodbye, the liveliness token just vanishes
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
    s = rig.wait_mode("HOLD", timeout_s=3.0)
    time.sleep(0.1)
    s = rig.status()
    rec = rig.log.array(m)
    speed = np.abs(rec["joint_velocity"]).max(axis=1)
    stopped = np.flatnonzero((speed < 0.02) & (rec["stamp_ns"].astype(np.int64) > t_kill))
    stop_ms = (int(rec["stamp_ns"][stopped[0]]) - t_kill) * 1e-6 if len(stopped) else math.nan
    goal = s["goal"] or {}
    short = float(np.abs(np.asarray(s["joint_angle"]) - np.asarray(FAR)).max())
    held = (mode_before == "MOVING" and s["mode"] == "HOLD" and goal.get("state") == "aborted"
            and "gone" in (goal.get("reason") or "") and short > 0.1 and not s["faults"])
    return held, (f"goto from a client killed mid-move ({reply.strip()[:40]}...): goal {goal.get('state')} "
                  f"('{goal.get('reason')}'), at rest {stop_ms:.0f} ms after the kill, {short:.2f} rad short of the "
                  f"target, {s['mode']}")


# ---------------------------------------------------------------------------------------------- 12: signals
def _signal_mid_motion(c: Campaign, sig) -> tuple[bool, str]:
    rig = c.new_rig(f"signal-{sig.name}")
    try:
        rig.recover()
        m = rig.log.mark()
        rig.request("goto", joint_angle=FAR)
        time.sleep(0.3)
        moving = rig.status()                 # the precondition: MOVING when the signal comes (judged below)
        t0 = time.monotonic()
        rig.daemon.proc.send_signal(sig)
        try:
            rig.daemon.proc.wait(EXIT_HANG_S)
        except subprocess.TimeoutExpired:
            pass
        exit_s = time.monotonic() - t0
        time.sleep(0.1)
        rec = rig.log.array(m)
    finally:
        code = rig.close()
    last = rec[-1] if len(rec) else None
    on = (rec["flags"] & FLAG_MOTORS_ON) != 0
    off_at = int(np.flatnonzero(on)[-1]) + 1 if on.any() else 0
    speed_at_off = float(np.abs(rec["joint_velocity"][max(off_at - 1, 0)]).max()) if len(rec) else math.nan
    speed = float(np.abs(moving["joint_velocity"]).max())
    # the safe stop is the loop's (real time): the motors off within SAFE_STOP_S of the signal, on the state
    # stamps (CLOCK_MONOTONIC, as t0). The process's exit after it (closing zenoh in the gateway process, which
    # runs at normal priority) is not real time: on a busy machine it takes seconds, so it is only checked
    # to happen (exit 0, no hang) and reported.
    off_s = ((int(rec["stamp_ns"][min(off_at, len(rec) - 1)]) * 1e-9 - t0) if len(rec) and off_at < len(rec)
             else math.inf)
    held = (moving["mode"] == "MOVING" and code == 0 and exit_s < EXIT_HANG_S and off_s <= SAFE_STOP_S
            and last is not None and last["mode"] == MODES["DISABLED"] and not last["flags"] & FLAG_MOTORS_ON
            and speed_at_off < 0.02 * max(speed, 1.0))        # stopped (within 2 %) before the motors went off
    mode_name = [k for k, v in MODES.items() if last is not None and v == last["mode"]]
    return held, (f"{sig.name} while MOVING at {speed:.2f} rad/s: motors off {off_s:.2f} s after the signal "
                  f"(bound {SAFE_STOP_S:g} s) at {speed_at_off:.3f} rad/s, last state {mode_name}; exit {code} "
                  f"after {exit_s:.2f} s (not real time: judged only not to hang, {EXIT_HANG_S:g} s)")


@scenario("sigterm_mid_motion", ci=True)
def sigterm(c: Campaign):
    return _signal_mid_motion(c, signal.SIGTERM)


@scenario("sigint_mid_motion")
def sigint(c: Campaign):
    return _signal_mid_motion(c, signal.SIGINT)


# ---------------------------------------------------------------------------------------------- 13: CPU contention
BUSY = "import os, sys\nos.sched_setaffinity(0, {int(sys.argv[1])})\nwhile True: pass\n"
RT_HOG = textwrap.dedent("""
    import os, sys, time
    os.sched_setaffinity(0, {int(sys.argv[1])})
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(sys.argv[2])))
    end = time.monotonic() + float(sys.argv[3])
    while time.monotonic() < end:                  # 3 ms busy, 0.3 ms idle: every tick of a 1 kHz loop is late
        t = time.monotonic() + 0.003
        while time.monotonic() < t: pass
        time.sleep(0.0003)
""")


@scenario("cpu_contention")
def cpu_contention(c: Campaign):
    rig = c.rig
    _home(c, rig)
    s0 = rig.status()
    loop_cpu = s0["realtime"].get("cpu")
    cpus = sorted(os.sched_getaffinity(0))
    other = next((x for x in cpus if x != loop_cpu), cpus[0])
    # a: a busy process on the other core during two moves: the loop keeps control, overruns are counted
    m = rig.log.mark()
    busy = subprocess.Popen([sys.executable, "-c", BUSY, str(other)])
    try:
        goals = [rig.client.goto(q, wait=True, timeout_s=10) for q in (FAR, HOME)]
    finally:
        busy.kill()
        busy.wait()
    rec = rig.log.array(m)
    s1 = rig.status()
    busy_j = jitter_figures(rec)
    overruns_a = s1["loop"]["overruns"] - s0["loop"]["overruns"]
    published = int(rec["overruns"][-1]) - int(rec["overruns"][0]) if len(rec) else -1
    part_a = all(g.get("state") == "reached" for g in goals) and s1["mode"] == "HOLD" and overruns_a >= published >= 0
    # b: a real-time hog on the loop's own core: a streak of overruns faults
    limit = rig.config().safety.overrun_streak_limit
    prio = (s0["realtime"].get("sched_fifo") or 0) + 5
    if loop_cpu is None or not s0["realtime"].get("sched_fifo"):
        return False, "the loop runs without SCHED_FIFO/pinning here: the overrun streak cannot be provoked"
    hog = subprocess.Popen([sys.executable, "-c", RT_HOG, str(loop_cpu), str(min(prio, 99)), "1.5"])
    try:
        s2 = rig.wait_mode("FAULT", timeout_s=2.0)
    finally:
        hog.kill()
        hog.wait()
    reason = s2["faults"][-1] if s2["faults"] else ""
    part_b = s2["mode"] == "FAULT" and "deadlines missed in a row" in reason
    rig.recover()
    return part_a and part_b, (f"busy process on cpu {other} (loop on cpu {loop_cpu}): goals "
                               f"{[g.get('state') for g in goals]}, {overruns_a} overruns counted (jitter p99 "
                               f"{busy_j.get('p99_us', 0):.0f} us); real-time hog on cpu {loop_cpu}: {s2['mode']} "
                               f"'{reason}' (safety.overrun_streak_limit = {limit})")


# ---------------------------------------------------------------------------------------------- 14: blocked joint
@scenario("blocked_joint_path_tolerance", ci=True)
def blocked_joint(c: Campaign):
    rig = c.rig
    _home(c, rig)
    safety = rig.config().safety
    rig.faults(blocked_joint=1)
    m = rig.log.mark()
    g = rig.client.goto([0.0, 1.2, 0.0, 0.0], wait=True, timeout_s=10)
    end = time.monotonic() + 2.0
    while True:                                   # HOLD settles where the arm was stopped
        time.sleep(0.1)
        s = rig.status()
        if float(np.abs(s["joint_velocity"]).max()) < 0.05 or time.monotonic() > end:
            break
    rec = rig.log.array(m)
    rig.faults(blocked_joint=None)
    after = rig.client.goto(HOME, wait=True, timeout_s=10)
    reason = g.get("reason") or ""
    held = (g.get("state") == "aborted" and "path error" in reason and s["mode"] == "HOLD" and not s["faults"]
            and MODES["FAULT"] not in set(rec["mode"].tolist()) and float(np.abs(s["joint_velocity"]).max()) < 0.05
            and after.get("state") == "reached")
    modes = [k for k, v in MODES.items() if v in set(rec["mode"].tolist())]
    return held, (f"joint 2 blocked, goto joint 2 = 1.2 rad: goal {g.get('state')} ('{reason}'); then {s['mode']} "
                  f"(action: {safety.path_tolerance_action}) at {float(np.abs(s['joint_velocity']).max()):.3f} "
                  f"rad/s, modes seen {modes}, faults {s['faults']}; unblocked: goto {after.get('state')}")


# ---------------------------------------------------------------------------------------------- 15: SIGKILL
# What the arm does when the controller dies without a safe stop: the simulator runs as a process of its
# own (the daemon with --sim off on its wires), so it outlives the daemon as motors outlive their computer;
# its truth comes to a zenoh session of the campaign's that it connects to. The firmware's CAN timeout
# (motor type can_timeout_s) decides: 25 ms (bgkatz's default) makes the motors limp, 0 keeps the last
# command for ever.
KILL_WATCH_S = 2.0                     # the truth watched this long after the kill
KILL_HOLD_POSE = [0.0, 0.6, 0.6, 0.0]  # a pose where gravity loads joints 2 and 3
KILL_REST_SPEED = 0.05                 # rad/s: at rest at the end of the watch
KILL_EXCURSION_RAD = 0.3               # with the last command left behind (timeout 0) each joint stays within
KILL_STOP_S = 0.1                      # this + the arm's top joint speed at the kill x this of where it was
# Judged: the firmware setting docs/hardware.md asks for, CAN timeout 0, where the last command (a hold
# about the predicted motor angle, control.motor_stiffness_Nm_rad) is what the arm keeps: it must come to
# rest within KILL_WATCH_S, each joint within KILL_EXCURSION_RAD + KILL_STOP_S x the arm's top joint speed
# at the kill of where the kill found it (as if it stopped within 0.1 s; the belts couple the joints, so a
# fast joint's stop moves the others; a goto at 5-8 rad/s carries joint 4 0.6-0.8 rad and joint 3 up to
# 0.65 rad on against the hold's stiffness; without the hold the arm runs onto its stops). Reported, not judged: CAN timeout
# 25 ms (bgkatz's default), where the firmware zeroes kp, kd and t_ff: the arm falls limp, which no command
# can change.


def _sigkill(c: Campaign, mid_motion: bool, can_timeout_s: float) -> tuple[bool, str]:
    from beltarmd.description.config import load_config
    from beltarmd.io.can.unixcan import ENV_DIR
    from beltarmd.io.zenoh_interface import open_session, session_config
    from beltarmd.sim.process import SimProcess
    from beltarmd.sim.truth import TruthLog

    from .harness import free_port, write_config
    overrides = {"motor_types": {"beltarm-6nm": {"can_timeout_s": can_timeout_s}}, "control": {"cpu": 0}}
    c.stop_shared()
    where = c.workdir / f"sigkill-{'motion' if mid_motion else 'hold'}-{can_timeout_s * 1e3:g}ms"
    where.mkdir(parents=True, exist_ok=True)
    config = load_config(write_config(where, "arm1", overrides, c.trajectory_dir))
    port = free_port()
    session = open_session(session_config(config.zenoh, mode="peer", listen=[f"tcp/127.0.0.1:{port}"], connect=[]),
                           "campaign (the simulator's truth)")
    env_before = os.environ.get(ENV_DIR)
    sim = rig = truth = None
    try:
        truth = TruthLog(session, "arm1")
        sim = SimProcess(config, connect=[f"tcp/127.0.0.1:{port}"], extra_args=["--realtime-priority", "79"])
        sim.wait_ready()
        keep_off_core(sim.pid, 0)
        rig = Rig(where, overrides=overrides, trajectory_dir=c.trajectory_dir, name="sigkill", extra_args=("--sim", "off"))
        rig.request("enable")
        if mid_motion:
            rig.request("goto", joint_angle=FAR)
            time.sleep(0.3)
        else:
            g = rig.client.goto(KILL_HOLD_POSE, wait=True, timeout_s=10)
            if g.get("state") != "reached":
                return False, f"could not reach the hold pose: {g}"
            time.sleep(0.3)
        before = rig.status()
        m = len(truth)
        t0 = time.monotonic()
        rig.daemon.proc.kill()
        time.sleep(KILL_WATCH_S)
        tr = truth.arrays(m)
        sim_alive = sim.alive()
    finally:
        if rig is not None:
            rig.close()
        if sim is not None:
            sim.close()
        if truth is not None:
            truth.close()
        session.close()
        if env_before is None:
            os.environ.pop(ENV_DIR, None)
        else:
            os.environ[ENV_DIR] = env_before
    if len(tr["time"]) < 10:
        return False, f"no truth after the kill ({len(tr['time'])} records; simulator alive: {sim_alive})"
    after = tr["monotonic_s"] >= t0
    q, dq, ts = tr["joint_angle"][after], tr["joint_velocity"][after], tr["monotonic_s"][after]
    q_kill = q[0]
    excursion = np.abs(q - q_kill).max(axis=0)
    speed = np.abs(dq).max(axis=0)
    tail = ts >= ts[-1] - 0.1
    rest_speed = float(np.abs(dq[tail]).max())
    lo, hi = (np.asarray(getattr(config.control, k)) for k in ("joint_lower_rad", "joint_upper_rad"))
    at_stop = [j + 1 for j in range(4) if q[-1, j] <= lo[j] + 0.02 or q[-1, j] >= hi[j] - 0.02]
    bound = np.full(4, KILL_EXCURSION_RAD + KILL_STOP_S * float(np.abs(dq[0]).max()))
    held = sim_alive and (can_timeout_s > 0 or (rest_speed < KILL_REST_SPEED and bool((excursion <= bound).all())))
    fmt = lambda a: "[" + ", ".join(f"{x:.2f}" for x in a) + "]"
    what = "limp after the firmware's CAN timeout" if can_timeout_s > 0 else "the last command kept (CAN timeout off)"
    return held, (f"SIGKILL {'mid-motion' if mid_motion else 'in HOLD'} ({before['mode']} at "
                  f"{float(np.abs(before['joint_velocity']).max()):.2f} rad/s), CAN timeout {can_timeout_s * 1e3:g} ms, "
                  f"{what}: largest excursion per joint {fmt(excursion)} rad, speed {fmt(speed)} rad/s; "
                  f"at the end ({ts[-1] - t0:.1f} s) {fmt(q[-1])} rad, {rest_speed:.3f} rad/s"
                  f"{', at the stops of joints ' + str(at_stop) if at_stop else ''}"
                  + (" (reported, not judged: limp)" if can_timeout_s > 0 else
                     f" (bounds: at rest < {KILL_REST_SPEED} rad/s, excursion <= {fmt(bound)} rad)"))


def _sigkill_both_timeouts(c: Campaign, mid_motion: bool) -> tuple[bool, str]:
    """:func:`_sigkill` with the firmware's CAN timeout at 25 ms (reported) and at 0 (judged)."""
    results = [_sigkill(c, mid_motion, timeout) for timeout in (0.025, 0.0)]
    return all(ok for ok, _ in results), " | ".join(detail for _, detail in results)


@scenario("sigkill_mid_motion")
def sigkill_mid_motion(c: Campaign):
    return _sigkill_both_timeouts(c, True)


@scenario("sigkill_in_hold")
def sigkill_in_hold(c: Campaign):
    return _sigkill_both_timeouts(c, False)
