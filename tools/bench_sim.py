#!/usr/bin/env python3
"""The simulated arm through the daemon: fresh daemons in a row, and what the simulator costs.

    .venv/bin/python tools/bench_sim.py fresh [--runs N] [--trajectory NAME[,NAME]] [--hog] [--json]
    .venv/bin/python tools/bench_sim.py cpu [--seconds S] [--hog] [--json]

``fresh``: N fresh daemons one after the other (the embedded default), each tracking the trajectory with
belt_lqr once (``tools/bench_tracking.py --daemon``'s run, against the simulator's truth); per trajectory:
runs done, rms / final / max error (mrad) min, median and max, max/min rms, the aborts with reasons.
``cpu``: one daemon; the simulator process's CPU per thread (% of one core) over ``S`` s in DISABLED, HOLD
and TRACKING (the paper trajectory run again and again), and the replies' start after the end of the
command they answer, in wire time (the simulator's own histogram, from ``sim/faults``).
Both measure the machine's floor beside them: cyclictest at the loop's priority (SCHED_FIFO 80) and core
(1), before and after. ``--hog``: ``stress-ng --cpu 1`` on the core that is not the loop's meanwhile.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import numpy as np  # noqa: E402

from bench_loop import Hog, cpu_share, cpu_times, cyclictest, free_endpoint, merged_floor, stop_daemon  # noqa: E402
from bench_tracking import daemon_rows  # noqa: E402

LOOP_PRIORITY, LOOP_CORE = 80, 1
FLOOR_S = 10


def steal_ticks() -> int:
    with open("/proc/stat") as f:
        return int(f.readline().split()[8])


def floor_around(measure):
    """cyclictest, ``measure()``, cyclictest again; (result, floor figures, steal s during the measure)."""
    before = cyclictest(FLOOR_S, LOOP_PRIORITY, LOOP_CORE)
    steal0 = steal_ticks()
    result = measure()
    steal = (steal_ticks() - steal0) / os.sysconf("SC_CLK_TCK")
    after = cyclictest(FLOOR_S, LOOP_PRIORITY, LOOP_CORE)
    floor = merged_floor([before, after])
    return result, {k: floor.get(k) for k in ("samples", "p50_us", "p99_us", "p999_us", "max_us", "error")
                    if k in floor}, steal


def fresh(args) -> dict:
    names = args.trajectory.split(",")

    def measure():
        rows = {name: [] for name in names}
        for k in range(args.runs):
            for name in names:
                try:
                    row = daemon_rows(None, [name], ["ff+belt_lqr"])[f"{name} ff+belt_lqr"]
                except Exception as exc:  # noqa: BLE001 - a daemon that did not come up is a result too
                    row = {"goal_state": "error", "reason": str(exc)}
                rows[name].append(row)
                print(f"  run {k + 1}/{args.runs} {name}: {row.get('goal_state')} rms "
                      f"{row.get('rms_error_mrad', float('nan')):.3f} final {row.get('final_error_mrad', float('nan')):.3f}"
                      f" overruns {row.get('overruns')}"
                      + (f" ({row['reason']})" if row.get("reason") else ""), file=sys.stderr, flush=True)
        return rows

    rows, floor, steal = floor_around(measure)
    out = {"runs": args.runs, "hog": args.hog, "floor": floor, "steal_s": steal, "trajectories": {}}
    for name, rs in rows.items():
        done = [r for r in rs if r.get("goal_state") == "done"]
        fig = {"done": len(done), "aborted": [r.get("reason") for r in rs if r.get("goal_state") != "done"]}
        for key in ("rms_error_mrad", "final_error_mrad", "max_error_mrad"):
            v = np.array([r[key] for r in done], float)
            if len(v):
                fig[key] = {"min": float(v.min()), "median": float(np.median(v)), "max": float(v.max())}
        if len(done):
            rms = np.array([r["rms_error_mrad"] for r in done])
            fig["rms_max_over_min"] = float(rms.max() / rms.min())
            fig["rms_each"] = [round(float(x), 3) for x in rms]
            fig["overruns_each"] = [r.get("overruns") for r in done]
        out["trajectories"][name] = fig
    return out


def sim_pid(daemon_pid: int) -> int:
    for task in os.listdir(f"/proc/{daemon_pid}/task"):
        with open(f"/proc/{daemon_pid}/task/{task}/children") as f:
            for child in f.read().split():
                with open(f"/proc/{child}/cmdline", "rb") as c:
                    if b"sim" in c.read().split(b"\0"):
                        return int(child)
    raise RuntimeError("no simulator process under the daemon")


def cpu(args) -> dict:
    from beltarmd.client import Client
    endpoint = free_endpoint()
    proc = subprocess.Popen([str(Path(sys.executable).parent / "beltarmd"), "--listen", endpoint],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        end = time.monotonic() + 90
        while True:
            try:
                client = Client(endpoint, timeout_s=5.0, raise_refused=False)
                if client.status().get("motors") == "answering":
                    break
            except Exception:  # noqa: BLE001 - not up yet
                pass
            if time.monotonic() > end or proc.poll() is not None:
                raise RuntimeError("beltarmd did not come up")
            time.sleep(0.5)
        pid = sim_pid(proc.pid)

        def sim_faults() -> dict:
            replies = list(client.session.get(f"beltarm/{client.arm_id}/sim/faults", payload="{}", timeout=5.0))
            return json.loads(replies[0].ok.payload.to_string())

        def phase(seconds, during=None):
            t0, c0, f0 = time.monotonic(), cpu_times(pid), sim_faults()
            if during is None:
                time.sleep(seconds)
            else:
                during(seconds)
            t1, c1, f1 = time.monotonic(), cpu_times(pid), sim_faults()
            share = cpu_share(c0, c1, t1 - t0)
            replies = f1["counters"]["replies"] - f0["counters"]["replies"]
            commands = f1["counters"]["commands"] - f0["counters"]["commands"]
            return {"seconds": round(t1 - t0, 2), "process_percent": round(share["process"], 1),
                    "threads_percent": share["threads"], "commands": commands, "replies": replies,
                    "replies_missing": commands - replies, "late_commands":
                    f1["counters"]["late_commands"] - f0["counters"]["late_commands"]}

        def track(seconds):
            stop = time.monotonic() + seconds
            while time.monotonic() < stop:
                client.run("paper_actuation", wait=True)

        out = {}

        def measure():
            out["DISABLED"] = phase(args.seconds)
            client.enable()
            time.sleep(0.5)
            out["HOLD"] = phase(args.seconds)
            out["TRACKING"] = phase(args.seconds, track)
            out["wire"] = sim_faults()["wire"]
            return out

        _, floor, steal = floor_around(measure)
        client.disable()
        client.close()
        return {"hog": args.hog, "floor": floor, "steal_s": steal, "phases": out}
    finally:
        stop_daemon(proc)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    f = sub.add_parser("fresh")
    f.add_argument("--runs", type=int, default=20)
    f.add_argument("--trajectory", default="paper_actuation")
    c = sub.add_parser("cpu")
    c.add_argument("--seconds", type=float, default=20.0)
    for q in (f, c):
        q.add_argument("--hog", action="store_true", help="stress-ng --cpu 1 on the core that is not the loop's")
        q.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    run = fresh if args.what == "fresh" else cpu
    if args.hog:
        with Hog(LOOP_CORE) as hog:
            out = run(args)
            out["hog"] = hog.how
    else:
        out = run(args)
    out["date"] = time.strftime("%Y-%m-%d %H:%M")
    print(json.dumps(out, indent=None if args.json else 1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
