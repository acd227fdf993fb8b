"""goto with each profile through the running daemon, on the compliant simulated arm (embedded default).

    .venv/bin/python tools/bench_goals.py [--pairs N] [--cycles K] [--seed S] [--config FILE] [--json]
    .venv/bin/python tools/bench_goals.py --offline [--pairs N] [--python-kernels]   (the planner alone)
    .venv/bin/python tools/bench_goals.py --plan-only [--pairs N]   (through the daemon, nothing subscribed)

Starts ``beltarmd`` (simulated motors + the plant FMU with its belts), enables it and, for N random goal
pairs (a, b) within 80 % of the joint ranges (fixed seed; default 200; ``--pairs 10`` is the quick mode),
moves a -> b once per profile (smooth, energy, time), each time from rest at a (reached by a smooth
goto). Per move:

- planning time: the goal's ``received_s`` (the gateway process took the query) -> ``first_motion_s`` (its
  first command), from the goal record (both CLOCK_MONOTONIC of the daemon's machine); beside it the
  planner's own figures (``planner_ms``: receipt -> plan and correction done; ``planner_wait_ms``: receipt
  -> the planner starts; ``planner_cpu_ms``: the CPU time the planner process got meanwhile, the rest of
  ``planner_ms`` it waited for a core);
- tracking error against the plant's truth, every profile alike: the reference each tick of the goal used
  against the truth of its time (``beltarmd.sim.truth.tracking_against_truth``: both CLOCK_MONOTONIC);
- motor energy loss and peak motor power from the truth (applied motor torque x motor velocity, 1 ms
  samples) over the move and 0.1 s after: loss = -sum_j int min(zeta_j mu_dot_j, 0) dt;
- residual vibration: the truth's peak deviation from the goal (norm over the joints) 0.1-0.5 s after the
  planned end, as ``beltarm cosim`` reports it;
- the largest commanded |zeta| (state stream), the planned duration, fallbacks, whether the energy plan
  was solved with the braking loss in its cost (``planning.energy_loss_weight``);
- the loss floor of the pair: max(0, PE(a) - PE(b)) on the arm as built, the potential energy a lowering
  move hands the motors whatever the plan (``smooth.loss_floor_ratio_median``: that floor against the
  smooth move's loss, the lowest loss ratio any plan could reach).

Then ``--cycles K`` (default 10) of the pairs again, each moved a -> b with ``energy`` 3 more times (a pick
cycle: the planner starts from the plan it remembers): ``"cycles": {plan_ms_p50, plan_ms_p95,
loss_ratio_median, loss_in_cost_fraction, ...}`` in the summary.

Ratios are against the smooth move between the same poses (the energy profile's duration is the smooth
move's rounded up to a knot, so that is the smooth move of the same duration). ``--json`` ends with one
line: {"pairs": N, "profiles": {"energy": {...}, "time": {...}, "smooth": {...}}, "cycles": {...}, "faults": n} (
``faults``: how often the arm was found in FAULT between moves and reset, e.g. deadlines missed on a busy
machine; the rows of such moves count as ``failed``).
Every figure is computed over the moves that produced it and carries their count beside it (``KEY_n``):
rates and ratios over the moves that reached their goal with their own profile (a fallback is not an
energy or time plan), ratios against the smooth move of the same pair when that one reached too. A figure
no move produced is null, never NaN (the JSON is strict). ``not_planned`` names each move that failed, was
refused or fell back (pair, state, what was used, the reason); ``fallbacks`` / ``failed`` count them.
Timing figures depend on the machine's load: say what else ran.

Beside the moves, another client (a process of its own, off the loop's core as ``bench_query_floor``'s client;
``--probe-anywhere``: wherever the kernel puts it) asks ``status`` every QUERY_PERIOD_S (its own client id, within its
rate): ``"queries"``: its answer time p50/p99/max (ms) over the whole benchmark, and the same over the
queries sent while a goal was being planned (between a goto's send and its first motion), the figure that
says whether short queries wait for planning, and the share answered from the gateway's snapshot.
``"floor"``: cyclictest on the loop's core and priority, FLOOR_S before and after the moves. ``--hog``: the
moves under ``stress-ng --cpu`` on every core but the loop's (``bench_loop.Hog``).

``--plan-only``: the same moves with no subscriber (no state or truth stream to this process, so neither the
gateway nor the simulator sends one): planning time from the goal record, fallbacks and durations only, the
planner beside the simulator as a user's goal sees it without the bench's recording.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from beltarmd.client import Client  # noqa: E402
from beltarmd.planning import PROFILES  # noqa: E402
from beltarmd.description.config import load_config  # noqa: E402
from beltarmd.io.zenoh_interface import STATE_DTYPE  # noqa: E402
from beltarmd.planning.power import SpacePower  # noqa: E402
from beltarmd.sim.truth import (RESIDUAL_WINDOW_S, decode_truths, residual_against_truth,  # noqa: E402
                                tracking_against_truth, truth_key)
from bench_loop import Hog, cyclictest, free_endpoint, merged_floor  # noqa: E402  (tools/ is the script's directory)

CYCLE_REPEATS = 3                   # --cycles: each pair moved again this many times
FLOOR_S = 10                        # cyclictest on the loop's core and priority before and after the moves
VENV_BIN = Path(sys.executable).parent


def goal_pairs(config, n: int, seed: int):
    lower = np.array(config.control.joint_lower_rad) * 0.8
    upper = np.array(config.control.joint_upper_rad) * 0.8
    rng = np.random.default_rng(seed)
    return [(rng.uniform(lower, upper), rng.uniform(lower, upper)) for _ in range(n)]


class Recorder:
    """State and truth messages with their arrival time (CLOCK_MONOTONIC), kept in lists."""

    def __init__(self, client: Client, arm_id: str):
        self.states, self.truths = [], []
        self.subs = [client.subscribe_state(lambda b: self._add(self.states, b)),
                     client.session.declare_subscriber(truth_key(arm_id),
                                                       lambda s: self._add(self.truths, s.payload.to_bytes()))]

    def _add(self, where, payload):
        where.append((time.monotonic(), payload))

    def window(self, t0: float, t1: float):
        """The state records (STATE_DTYPE array) and the truth (``decode_truths``) that arrived in [t0, t1]."""
        states = np.array([np.frombuffer(p, STATE_DTYPE)[0] for t, p in list(self.states) if t0 <= t <= t1],
                          dtype=STATE_DTYPE)
        truth = decode_truths([p for t, p in list(self.truths) if t0 <= t <= t1])
        return states, truth

    def clear(self):
        self.states.clear()
        self.truths.clear()


def move_figures(rec: Recorder, goal: dict, duration_s: float, target) -> dict:
    t0 = goal["first_motion_s"]
    end_s = t0 + duration_s
    states, truth = rec.window(t0 - 0.002, end_s + 0.1)                 # the move and 0.1 s after
    power = SpacePower.of(truth["motor_torque"] * truth["motor_velocity"], 1e-3) if len(truth["time"]) else None
    out = {"loss_J": power.loss_J if power else float("nan"), "peak_W": power.peak_W if power else float("nan"),
           "max_motor_torque_Nm": float(np.abs(states["motor_torque_cmd"]).max()) if len(states) else float("nan")}
    # tracking error, every profile alike: the plant's truth against the reference the controller used, each
    # state matched with the truth of its own time (both on CLOCK_MONOTONIC: sim.truth.tracking_against_truth)
    tracking = tracking_against_truth(states, truth, select=states["goal_id"] == goal["id"] & 0xFFFF)
    out["rms_mrad"] = 1e3 * tracking["rms_rad"]
    _, after = rec.window(end_s, end_s + RESIDUAL_WINDOW_S[1] + 0.05)
    out["residual_mrad"] = 1e3 * residual_against_truth(after, end_s, target)   # as beltarm cosim has it
    return out


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def stat(values, how: str = "median", q: float = 95) -> dict:
    """``{"value", "n"}``: the median (or ``how="p"``: the q-th percentile, ``"max"``) over the finite values
    only, with how many there were; ``value`` None when there were none (never NaN)."""
    v = [float(x) for x in values if _finite(x)]
    if not v:
        return {"value": None, "n": 0}
    value = {"median": np.median, "max": np.max}.get(how, lambda a: np.percentile(a, q))(v)
    return {"value": float(value), "n": len(v)}


def _put(out: dict, key: str, figure: dict) -> None:
    """``key`` = the figure's value (None if no pair produced it) and ``key + "_n"`` = the pairs behind it."""
    out[key], out[key + "_n"] = figure["value"], figure["n"]


def _ratio(x, y):
    return x / y if _finite(x) and _finite(y) and y > 0 else None


def not_planned(r: list) -> list:
    """The moves that did not produce a plan of their profile: {pair, state, used, reason} each."""
    return [{"pair": x["pair"], "state": x["state"], "used": x.get("used"), "reason": x.get("reason")}
            for x in r if x["state"] != "reached" or x["fallback"]]


def summarise(rows: dict, pairs: int) -> dict:
    """Per profile: each figure over the moves that produced it (``*_n`` beside it); the moves that failed,
    were refused or fell back named (``not_planned``). Ratios pair a planned move with the smooth move of the
    same pair, both reached."""
    out = {}
    smooth = {x["pair"]: x for x in rows["smooth"]}
    for name, r in rows.items():
        s = _plan_figures(r)
        planned = [x for x in r if x["state"] == "reached" and not x["fallback"]]
        _put(s, "rms_mrad_p95", stat([x["rms_mrad"] for x in planned], "p"))
        _put(s, "max_motor_torque_Nm", stat([x["max_motor_torque_Nm"] for x in planned], "max"))
        _put(s, "loss_J_median", stat([x["loss_J"] for x in planned]))
        _put(s, "duration_s_median", stat([x["duration_s"] for x in planned]))
        _put(s, "residual_mrad_p95", stat([x["residual_mrad"] for x in planned], "p"))

        def against_smooth(key):
            return [_ratio(x[key], smooth[x["pair"]][key]) for x in planned
                    if smooth.get(x["pair"], {}).get("state") == "reached"]
        if name == "energy":
            _put(s, "loss_ratio_median", stat(against_smooth("loss_J")))
            s["loss_in_cost_fraction"] = float(np.mean([bool(x.get("loss_in_cost")) for x in planned])) if planned else None
        if name == "smooth":   # what no plan can beat: the potential energy a lowering move gives the motors
            _put(s, "loss_floor_ratio_median", stat([_ratio(x["loss_floor_J"], x["loss_J"]) for x in planned]))
        if name == "time":
            _put(s, "duration_ratio_median", stat(against_smooth("duration_s")))
        out[name] = s
    return {"pairs": pairs, "profiles": out}


def _plan_figures(r: list) -> dict:
    """A profile's rows: planning time p50 / p95 (ms, over the moves that started, ``plan_ms_n``), fallbacks
    (count and fraction of all moves), moves not reached, and each move without its plan named."""
    plan = [x["plan_ms"] for x in r]
    out = {"moves": len(r)}
    _put(out, "plan_ms_p50", stat(plan))
    out["plan_ms_p95"] = stat(plan, "p")["value"]
    for key in ("planner_ms", "planner_cpu_ms", "planner_wait_ms"):     # where the time went (planner's figures)
        values = [x.get(key, np.nan) for x in r]
        out[f"{key}_p50"] = stat(values)["value"]
        out[f"{key}_p95"] = stat(values, "p")["value"]
    out["fallbacks"] = int(sum(bool(x["fallback"]) for x in r))
    out["fallback_fraction"] = out["fallbacks"] / len(r) if r else None
    out["failed"] = int(sum(x["state"] != "reached" for x in r))
    out["not_planned"] = not_planned(r)
    return out


def summarise_plans(rows: dict) -> dict:
    """--plan-only: per profile :func:`_plan_figures`, and the time profile's duration ratio (the time plans
    used, against the smooth move of the same pair)."""
    out = {name: _plan_figures(r) for name, r in rows.items()}
    smooth = {x["pair"]: x for x in rows["smooth"]}
    _put(out["time"], "duration_ratio_median", stat(
        [_ratio(x["duration_s"], smooth[x["pair"]]["duration_s"]) for x in rows["time"]
         if x["state"] == "reached" and not x["fallback"] and x["pair"] in smooth]))
    return out


def clean(obj):
    """``obj`` for JSON: NaN and infinities as null (no figure the JSON claims is NaN)."""
    if isinstance(obj, dict):
        return {k: clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer)):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def dumps(obj) -> str:
    return json.dumps(clean(obj), allow_nan=False, default=str)


class LossFloor:
    """max(0, PE(a) - PE(b)) (J) on the arm as built: the potential energy a lowering move hands the motors,
    which they absorb (the loss; nothing in the rigid model dissipates it), whatever the plan."""

    def __init__(self, config):
        import pinocchio as pin
        from beltarmd.model.arm import load_arm
        arm = load_arm(config)
        self._energy = lambda q, model=arm.model, data=arm.model.createData(): pin.computePotentialEnergy(model, data, q)

    def __call__(self, a, b) -> float:
        return max(0.0, float(self._energy(a) - self._energy(b)))


QUERY_PERIOD_S = 0.05


def _probe(endpoint: str, cpus, stop, out) -> None:
    """The probe process: ``status`` every QUERY_PERIOD_S until ``stop``; (sent_s, answer_s, snapshot) rows to ``out``;
    on ``cpus`` (None: wherever the kernel puts it)."""
    if cpus:
        os.sched_setaffinity(0, cpus)
    client = Client(endpoint, timeout_s=5.0, raise_refused=False)
    samples = []
    while not stop.wait(QUERY_PERIOD_S):
        t0 = time.monotonic()
        try:
            snapshot = "snapshot_age_s" in client.status()
        except Exception:             # unanswered in 5 s: counted at that time
            snapshot = False
        samples.append((t0, time.monotonic() - t0, snapshot))
    out.put(samples)


class QueryProbe:
    """``status`` asked every QUERY_PERIOD_S by a client in a process of its own (its own client id and
    interpreter: what another user's client sees, not this process's threads); each answer's time (s) and
    when it was sent (the daemon's clock is this machine's CLOCK_MONOTONIC)."""

    def __init__(self, endpoint: str, cpus=None):
        import multiprocessing
        ctx = multiprocessing.get_context("spawn")      # a fresh interpreter (this one has zenoh's threads)
        self._stop, self._out = ctx.Event(), ctx.Queue()
        self._process = ctx.Process(target=_probe, args=(endpoint, cpus, self._stop, self._out), daemon=True,
                                    name="bench-status-probe")
        self._process.start()
        self.samples = []                # (sent_s, answer_s, snapshot)

    def figures(self, planning: list) -> dict:
        """p50/p99/max answer time (ms), overall and for queries sent inside one of the ``planning``
        windows ((start_s, end_s): a goto's send to its first motion)."""
        self._stop.set()
        self.samples = self._out.get(timeout=30)
        self._process.join(10)
        sent = np.array([t for t, _, _ in self.samples])
        ms = np.array([a for _, a, _ in self.samples]) * 1e3
        snapshot = np.array([s for _, _, s in self.samples], bool)
        inside = np.zeros(len(sent), bool)
        for a, b in planning:
            inside |= (sent >= a) & (sent <= b)

        def fig(sel):
            x = ms[sel]
            return ({"n": int(len(x)), "p50_ms": float(np.percentile(x, 50)), "p99_ms": float(np.percentile(x, 99)),
                     "max_ms": float(x.max()), "from_snapshot_pct": float(100 * snapshot[sel].mean())}
                    if len(x) else {"n": 0})
        return {"all": fig(np.ones(len(ms), bool)), "while_planning": fig(inside)}


def move(client: Client, rec: Recorder, faults: list, i: int, a, b, profile: str) -> dict:
    """To rest at a (smooth; after a fault, on a busy machine: reset first), then a -> b with ``profile``."""
    for _ in range(3):
        mode = client.status()["mode"]
        if mode == "FAULT":
            faults.append(client.status()["faults"][-1:])
            client.reset()
        if mode in ("FAULT", "DISABLED"):
            client.enable()
        if client.goto(a.tolist(), profile="smooth", wait=True, timeout_s=20).get("state") == "reached":
            break
    time.sleep(0.05)
    if rec is not None:
        rec.clear()
    sent_s = time.monotonic()
    reply = client.goto(b.tolist(), profile=profile)
    plan = reply.get("plan") or {}
    row = {"pair": i, "profile": profile, "fallback": bool(plan.get("fallback")) or not reply.get("ok"),
           "duration_s": plan.get("planned_duration_s") or reply.get("duration_s", np.nan),
           "plan_ms": np.nan, "rms_mrad": np.nan, "loss_J": np.nan, "peak_W": np.nan, "residual_mrad": np.nan,
           "max_motor_torque_Nm": np.nan, "state": "refused", "reason": reply.get("reason"),
           "loss_in_cost": plan.get("loss_in_cost"), "planner_ms": plan.get("planning_ms", np.nan),
           "planner_cpu_ms": plan.get("planner_cpu_ms", np.nan), "planner_wait_ms": plan.get("planner_wait_ms", np.nan),
           "used": plan.get("used", profile if reply.get("ok") else "refused")}
    if reply.get("ok"):
        goal = client.wait_goal(reply["goal_id"], reply["duration_s"] + 10)
        time.sleep(RESIDUAL_WINDOW_S[1] + 0.05)
        row["state"], row["reason"] = goal["state"], goal.get("reason")
        if goal.get("first_motion_s") and goal.get("received_s"):
            row["plan_ms"] = 1e3 * (goal["first_motion_s"] - goal["received_s"])
            row["planning_window_s"] = [sent_s, goal["first_motion_s"]]
            if rec is not None:
                row.update(move_figures(rec, goal, row["duration_s"], b))
    return row


def print_row(row: dict, label: str = "") -> None:
    print(f"pair {row['pair']:3d} {row['profile']:6s} {label:8s}{row['state']:11s} plan {row['plan_ms']:7.1f} ms "
          f"(planner {row['planner_ms']:6.1f}, its CPU {row.get('planner_cpu_ms', np.nan):6.1f})  "
          f"T {row['duration_s']:.3f} s  loss {row['loss_J']:7.2f} J  peak {row['peak_W']:6.0f} W  "
          f"rms {row['rms_mrad']:6.2f} mrad  resid {row['residual_mrad']:6.2f} mrad  "
          f"|zeta| {row['max_motor_torque_Nm']:.2f} Nm{'  FALLBACK' if row['fallback'] else ''}"
          f"{'  ' + str(row['reason']) if row['state'] != 'reached' else ''}", flush=True)


def summarise_cycles(cycles: list, rows: dict, n: int) -> dict:
    """The repeats of the first pairs (energy): planning time and loss against the smooth move of the pair,
    each over the moves that produced it (``*_n``)."""
    if not cycles:
        return {"pairs": 0}
    smooth = {r["pair"]: r for r in rows["smooth"]}
    planned = [r for r in cycles if r["state"] == "reached" and not r["fallback"]]
    out = {"pairs": n, **_plan_figures(cycles)}
    _put(out, "loss_ratio_median", stat([_ratio(r["loss_J"], smooth[r["pair"]]["loss_J"]) for r in planned
                                         if smooth.get(r["pair"], {}).get("state") == "reached"]))
    out["loss_in_cost_fraction"] = float(np.mean([bool(r.get("loss_in_cost")) for r in planned])) if planned else None
    _put(out, "rms_mrad_p95", stat([r["rms_mrad"] for r in planned], "p"))
    return out


def offline(config, pairs: int, seed: int) -> dict:
    """The planner alone on this process's core (no daemon, no simulator beside it): plan time and the loss
    of each plan's reference against the smooth move's, both by inverse dynamics on the rigid arm as built."""
    import pinocchio as pin
    from beltarmd.planning.power import power_analysis
    from beltarmd.planning.profiles import goal_planner
    planner = goal_planner(config)
    arm = planner.physical
    data = arm.model.createData()

    def loss(t, q, v, a):
        tau = np.array([pin.rnea(arm.model, data, q[k], v[k], a[k]) for k in range(len(t) - 1)])
        return power_analysis(arm.transmission, t, v, tau).motor.loss_J

    out = {"energy": [], "time": []}
    for i, (a, b) in enumerate(goal_pairs(config, pairs, seed)):
        move = planner.smooth.plan(a, np.zeros(4), np.zeros(4), b)
        t = np.arange(int(np.ceil(move.duration_s / 1e-3)) + 1) * 1e-3
        ref = np.zeros((len(t), 3, 4))
        for k, tk in enumerate(t):
            move.sample_into(tk, ref[k])
        smooth_loss = loss(t, ref[:, 0], ref[:, 1], ref[:, 2])
        for profile in out:
            t0, cpu0 = time.perf_counter(), time.process_time()
            plan = planner.plan(a, b, profile)
            t1 = time.perf_counter()
            planner.correction(plan)              # as the daemon's planner process does after each plan
            row = {"pair": i, "plan_ms": 1e3 * (t1 - t0), "correction_ms": 1e3 * (time.perf_counter() - t1),
                   "cpu_ms": 1e3 * (time.process_time() - cpu0), "fallback": plan.trajectory is None,
                   "reason": plan.fallback, "iterations": plan.iterations}
            if plan.trajectory is not None:
                tr = plan.trajectory
                acc = np.gradient(tr.joint_velocity, tr.dt, axis=0)
                row["loss_ratio"] = loss(tr.time, tr.joint_angle, tr.joint_velocity, acc) / smooth_loss
                row["duration_ratio"] = tr.duration_s / move.duration_s
            out[profile].append(row)
    summary = {}
    for profile, rows in out.items():
        s = {"moves": len(rows)}
        _put(s, "plan_ms_p50", stat([r["plan_ms"] for r in rows]))
        s["plan_ms_p95"] = stat([r["plan_ms"] for r in rows], "p")["value"]
        for key in ("correction_ms", "cpu_ms"):           # the correction after the plan; CPU of both
            s[f"{key}_p50"] = stat([r[key] for r in rows])["value"]
            s[f"{key}_p95"] = stat([r[key] for r in rows], "p")["value"]
        s["fallbacks"] = int(sum(r["fallback"] for r in rows))
        s["fallback_fraction"] = s["fallbacks"] / len(rows) if rows else None
        s["not_planned"] = [{"pair": r["pair"], "reason": r["reason"]} for r in rows if r["fallback"]]
        _put(s, "loss_ratio_median", stat([r.get("loss_ratio") for r in rows]))
        _put(s, "duration_ratio_median", stat([r.get("duration_ratio") for r in rows]))
        _put(s, "iterations_median", stat([r["iterations"] for r in rows]))
        summary[profile] = s
    return {"pairs": pairs, "offline": summary}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--pairs", type=int, default=200)
    p.add_argument("--cycles", type=int, default=10, help="pairs moved again (energy) as a pick cycle (default 10)")
    p.add_argument("--seed", type=int, default=14)
    p.add_argument("--config")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plan-only", action="store_true",
                   help="through the daemon with nothing subscribed: planning time, fallbacks, durations")
    p.add_argument("--offline", action="store_true",
                   help="the planner alone in this process (no daemon): plan time, loss and duration ratios")
    p.add_argument("--quintic-starts", action="store_true",
                   help="--offline: also with cold starts solved from the quintic alone (no coarse knots first), same run")
    p.add_argument("--hog", action="store_true", help="stress-ng --cpu on every core but the loop's meanwhile")
    p.add_argument("--probe-anywhere", action="store_true",
                   help="the status probe wherever the kernel puts it (default: off the loop's core, as a client)")
    p.add_argument("--python-kernels", action="store_true",
                   help="--offline: also with the iLQR's Python loops (the compiled kernels' reference), same run")
    args = p.parse_args(argv)
    config = load_config(args.config)
    if args.offline:
        out = offline(config, args.pairs, args.seed)
        if args.python_kernels:
            from beltarmd.planning import kernels
            out["compiled_kernels"] = kernels.available()
            saved, kernels._LIB = kernels._LIB, None
            try:
                out["python_kernels"] = offline(config, args.pairs, args.seed)["offline"]
            finally:
                kernels._LIB = saved
        if args.quintic_starts:
            from beltarmd.planning import profiles
            profiles.COARSE_TO_FINE = False
            try:
                out["quintic_starts"] = offline(config, args.pairs, args.seed)["offline"]
            finally:
                profiles.COARSE_TO_FINE = True
        print(dumps(out), flush=True)
        return 0
    from beltarmd.daemon.realtime import loop_core
    core, priority = loop_core(config.control.cpu), config.control.realtime_priority
    floor_before = cyclictest(FLOOR_S, priority, core)
    if args.hog:
        with Hog(core) as hog:
            code = through_daemon(args, config, core)
            hog_how = hog.how
    else:
        code, hog_how = through_daemon(args, config, core), None
    floor = merged_floor([floor_before, cyclictest(FLOOR_S, priority, core)])
    print(dumps({"floor": floor, "hog": hog_how}) if args.json else
          f"floor (cyclictest FIFO {priority}, cpu {core}, {FLOOR_S} s before and after): p50 {floor.get('p50_us')} "
          f"p99 {floor.get('p99_us')} max {floor.get('max_us')} us; hog: {hog_how}", flush=True)
    return code


def through_daemon(args, config, loop_cpu: int) -> int:
    """The moves through a daemon of the embedded default (``args.config``); the figures printed. The status
    probe keeps off ``loop_cpu`` (unless ``--probe-anywhere``), as bench_query_floor's client."""
    endpoint = free_endpoint()
    cmd = [str(VENV_BIN / "beltarmd"), "--listen", endpoint] + (["--config", args.config] if args.config else [])
    daemon = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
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
        rec = None if args.plan_only else Recorder(client, config.arm_id)
        probe = QueryProbe(endpoint, None if args.probe_anywhere else (set(os.sched_getaffinity(0)) - {loop_cpu}) or None)
        faults = []
        floor = LossFloor(config)
        client.enable()
        for i, (a, b) in enumerate(goal_pairs(config, args.pairs, args.seed)):
            for name in PROFILES:
                row = move(client, rec, faults, i, a, b, name)
                row["loss_floor_J"] = floor(a, b)
                rows[name].append(row)
                if not args.json:
                    print_row(row)
        cycles = []                 # a pick cycle: the same pairs again, each a few times (energy)
        for i, (a, b) in enumerate(goal_pairs(config, args.cycles, args.seed)):
            for repeat in range(CYCLE_REPEATS):
                row = move(client, rec, faults, i, a, b, "energy")
                row["repeat"] = repeat + 1
                cycles.append(row)
                if not args.json:
                    print_row(row, f"again {repeat + 1}")
        windows = [r["planning_window_s"] for r in [*sum(rows.values(), []), *cycles] if "planning_window_s" in r]
        queries = probe.figures(windows)
        if args.plan_only:
            print(dumps({"pairs": args.pairs, "plan_only": summarise_plans(rows), "cycles": _plan_figures(cycles),
                         "queries": queries,
                         "faults": len(faults), "fault_reasons": [f[0] for f in faults if f]}), flush=True)
            return 0
        summary = summarise(rows, args.pairs)
        summary["cycles"] = summarise_cycles(cycles, rows, args.cycles)
        summary["faults"] = len(faults)
        summary["queries"] = queries
        summary["fault_reasons"] = [f[0].get("reason", f[0]) if isinstance(f[0], dict) else f[0] for f in faults if f]
    finally:
        daemon.terminate()
        try:
            daemon.wait(30)
        except subprocess.TimeoutExpired:
            daemon.kill()
    if args.json:
        print(dumps({"rows": rows, "cycles": cycles}))
    else:
        for name, s in [*summary["profiles"].items(), ("cycles", summary["cycles"])]:
            print(f"{name:6s} " + "  ".join(f"{k} {v:.3g}" if _finite(v) else f"{k} {v}" for k, v in s.items()
                                          if k != "not_planned"))
            for x in s.get("not_planned", []):
                print(f"       not planned: pair {x['pair']} {x.get('state', '')} {x.get('reason')}")
        for name, q in summary["queries"].items():
            print(f"status {name}: " + "  ".join(f"{k} {v:.3g}" for k, v in q.items()))
    print(dumps(summary) if args.json else "", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
