"""goto with each profile through the running daemon, on the compliant simulated arm (embedded default).

    .venv/bin/python tools/bench_goals.py [--pairs N] [--seed S] [--config FILE] [--json]

Starts ``beltarmd`` (simulated motors + the plant FMU with its belts), enables it and, for N random goal
pairs (a, b) within 80 % of the joint ranges (fixed seed; default 200; ``--pairs 10`` is the quick mode),
moves a -> b once per profile (smooth, energy, time), each time from rest at a (reached by a smooth
goto). Per move:

- planning time: the goal's ``received_s`` (the link process took the query) -> ``first_motion_s`` (its
  first command), from the goal record (both CLOCK_MONOTONIC of the daemon's machine);
- tracking error against the plant's truth: planned profiles, the run report's rms (the controller's own
  record: truth against the reference, tick by tick); smooth, the truth paired by arrival with the state
  stream's ticks against the ruckig reference replanned here (±1 tick of alignment);
- motor energy loss and peak motor power from the truth (applied motor torque x motor velocity, 1 ms
  samples) over the move and 0.1 s after: loss = -sum_j int min(zeta_j mu_dot_j, 0) dt;
- the largest commanded |zeta| (state stream), the planned duration, fallbacks.

Ratios are against the smooth move between the same poses (the energy profile's duration is the smooth
move's rounded up to a knot, so that is the smooth move of the same duration). ``--json`` ends with one
line: {"pairs": N, "profiles": {"energy": {...}, "time": {...}, "smooth": {...}}, "faults": n} (issue 14;
``faults``: how often the arm was found in FAULT between moves and reset, e.g. deadlines missed on a busy
machine; the rows of such moves count as ``failed``).
Timing figures depend on the machine's load: say what else ran.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from beltarmd.client import Client  # noqa: E402
from beltarmd.control.goals import MovePlanner  # noqa: E402
from beltarmd.description.config import load_config  # noqa: E402
from beltarmd.io.zenoh_link import STATE_DTYPE  # noqa: E402
from beltarmd.sim.truth import decode_truth, truth_key  # noqa: E402
from bench_loop import free_endpoint  # noqa: E402  (tools/ is the script's directory)

PROFILES = ("smooth", "energy", "time")
VENV_BIN = Path(sys.executable).parent


def goal_pairs(config, n: int, seed: int):
    lower = np.array(config["control"]["joint_lower_rad"]) * 0.8
    upper = np.array(config["control"]["joint_upper_rad"]) * 0.8
    rng = np.random.default_rng(seed)
    return [(rng.uniform(lower, upper), rng.uniform(lower, upper)) for _ in range(n)]


class Recorder:
    """State and truth messages with their arrival time (CLOCK_MONOTONIC), kept in lists."""

    def __init__(self, client: Client, arm_id: str):
        self.states, self.truths = [], []
        self._lock = threading.Lock()
        self.subs = [client.subscribe_state(lambda b: self._add(self.states, b)),
                     client.session.declare_subscriber(truth_key(arm_id),
                                                       lambda s: self._add(self.truths, s.payload.to_bytes()))]

    def _add(self, where, payload):
        where.append((time.monotonic(), payload))

    def window(self, t0: float, t1: float):
        states = [np.frombuffer(p, STATE_DTYPE)[0] for t, p in list(self.states) if t0 <= t <= t1]
        truths = [(t, decode_truth(p)) for t, p in list(self.truths) if t0 <= t <= t1]
        return states, truths

    def clear(self):
        self.states.clear()
        self.truths.clear()


def move_figures(rec: Recorder, goal: dict, duration_s: float, start, target, planner: MovePlanner):
    t0 = goal["first_motion_s"]
    states, truths = rec.window(t0 - 0.002, t0 + duration_s + 0.1)
    tq = np.array([t["motor_torque"] for _, t in truths])
    mv = np.array([t["motor_velocity"] for _, t in truths])
    power = tq * mv
    dt = 1e-3
    out = {"loss_J": float(-np.minimum(power, 0.0).sum() * dt) if len(power) else float("nan"),
           "peak_W": float(np.abs(power).max()) if len(power) else float("nan"),
           "max_motor_torque_Nm": float(max((np.abs(s["motor_torque_cmd"]).max() for s in states), default=np.nan))}
    report = goal.get("report")
    if report is not None:
        out["rms_mrad"] = 1e3 * report["rms_error_rad"] if report.get("truth") else float("nan")
    else:   # smooth: truth by arrival against the ruckig reference at the state's tick
        moving = [s for s in states if s["goal_id"] == goal["id"] & 0xFFFF]
        if not moving or not truths:
            out["rms_mrad"] = float("nan")
        else:
            move = planner.plan(np.asarray(start), np.zeros(4), np.zeros(4), np.asarray(target))
            tick0 = int(moving[0]["tick"])
            truth_times = np.array([t for t, _ in truths])
            truth_q = np.array([t["joint_angle"] for _, t in truths])
            state_times = [t for t, p in list(rec.states) if t0 - 0.002 <= t <= t0 + duration_s + 0.1]
            p, v, a = np.zeros(4), np.zeros(4), np.zeros(4)
            errors = []
            for s, ts in zip(states, state_times):
                k = int(s["tick"]) - tick0
                if k < 0 or k * 1e-3 > move.duration_s:
                    continue
                move.sample(k * 1e-3, p, v, a)
                i = int(np.argmin(np.abs(truth_times - ts)))
                errors.append(np.linalg.norm(truth_q[i] - p))
            out["rms_mrad"] = 1e3 * float(np.sqrt(np.mean(np.square(errors)))) if errors else float("nan")
    return out


def summarise(rows: dict, pairs: int) -> dict:
    out = {}
    smooth = rows["smooth"]
    for name, r in rows.items():
        plan = np.array([x["plan_ms"] for x in r])
        s = {"plan_ms_p50": float(np.nanpercentile(plan, 50)), "plan_ms_p95": float(np.nanpercentile(plan, 95)),
             "fallback_fraction": float(np.mean([x["fallback"] for x in r])),
             "rms_mrad_p95": float(np.nanpercentile([x["rms_mrad"] for x in r], 95)),
             "max_motor_torque_Nm": float(np.nanmax([x["max_motor_torque_Nm"] for x in r])),
             "loss_J_median": float(np.nanmedian([x["loss_J"] for x in r])),
             "duration_s_median": float(np.median([x["duration_s"] for x in r])),
             "failed": int(sum(x["state"] != "reached" for x in r))}
        if name == "energy":
            s["loss_ratio_median"] = float(np.nanmedian([x["loss_J"] / y["loss_J"] for x, y in zip(r, smooth)]))
        if name == "time":
            s["duration_ratio_median"] = float(np.median([x["duration_s"] / y["duration_s"] for x, y in zip(r, smooth)]))
        out[name] = s
    return {"pairs": pairs, "profiles": out}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--pairs", type=int, default=200)
    p.add_argument("--seed", type=int, default=14)
    p.add_argument("--config")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    config = load_config(args.config)
    endpoint = free_endpoint()
    cmd = [str(VENV_BIN / "beltarmd"), "--listen", endpoint] + (["--config", args.config] if args.config else [])
    daemon = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    planner = MovePlanner(config["control"])
    rows = {name: [] for name in PROFILES}
    try:
        client = None
        end = time.monotonic() + 120
        while client is None:
            try:
                client = Client(endpoint, timeout_s=30.0, raise_refused=False)
                client.status()
            except Exception:
                client = None
                if time.monotonic() > end or daemon.poll() is not None:
                    raise SystemExit("bench_goals: the daemon did not start")
                time.sleep(1.0)
        rec = Recorder(client, config.arm_id)
        faults = []
        client.enable()
        for i, (a, b) in enumerate(goal_pairs(config, args.pairs, args.seed)):
            for name in PROFILES:
                for _ in range(3):                    # to rest at a; after a fault (a busy machine): reset first
                    mode = client.status()["mode"]
                    if mode == "FAULT":
                        faults.append(client.status()["faults"][-1:])
                        client.reset()
                    if mode in ("FAULT", "DISABLED"):
                        client.enable()
                    if client.goto(a.tolist(), profile="smooth", wait=True, timeout_s=20).get("state") == "reached":
                        break
                time.sleep(0.05)
                rec.clear()
                reply = client.goto(b.tolist(), profile=name)
                plan = reply.get("plan") or {}
                row = {"pair": i, "fallback": bool(plan.get("fallback")) or not reply.get("ok"),
                       "duration_s": plan.get("planned_duration_s", reply.get("duration_s", np.nan)),
                       "plan_ms": np.nan, "rms_mrad": np.nan, "loss_J": np.nan, "peak_W": np.nan,
                       "max_motor_torque_Nm": np.nan, "state": "refused", "reason": reply.get("reason")}
                if reply.get("ok"):
                    goal = client.wait_goal(reply["goal_id"], reply["duration_s"] + 10)
                    time.sleep(0.15)
                    row["state"], row["reason"] = goal["state"], goal.get("reason")
                    if goal.get("first_motion_s") and goal.get("received_s"):
                        row["plan_ms"] = 1e3 * (goal["first_motion_s"] - goal["received_s"])
                        row.update(move_figures(rec, goal, row["duration_s"], a, b, planner))
                rows[name].append(row)
                if not args.json:
                    print(f"pair {i:3d} {name:6s} {row['state']:11s} plan {row['plan_ms']:7.1f} ms  "
                          f"T {row['duration_s']:.3f} s  loss {row['loss_J']:7.2f} J  peak {row['peak_W']:6.0f} W  "
                          f"rms {row['rms_mrad']:6.2f} mrad  |zeta| {row['max_motor_torque_Nm']:.2f} Nm"
                          f"{'  FALLBACK' if row['fallback'] else ''}"
                          f"{'  ' + str(row['reason']) if row['state'] != 'reached' else ''}", flush=True)
        summary = summarise(rows, args.pairs)
        summary["faults"] = len(faults)
    finally:
        daemon.terminate()
        try:
            daemon.wait(30)
        except subprocess.TimeoutExpired:
            daemon.kill()
    if args.json:
        print(json.dumps({"rows": rows}, default=float))
    else:
        for name, s in summary["profiles"].items():
            print(f"{name:6s} " + "  ".join(f"{k} {v:.3g}" for k, v in s.items()))
    print(json.dumps(summary) if args.json else "", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
