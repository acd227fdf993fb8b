"""The daemon's loop timing: 60 s against the simulated arm, state at 1 kHz to a subscriber, a goal every
few seconds.

    .venv/bin/python tools/bench_loop.py [--seconds 60] [--goal-every 3] [--json]
    .venv/bin/python tools/bench_loop.py --profile [--seconds 10]    # where the loop thread's time goes
    .venv/bin/python tools/bench_loop.py --no-sim [--seconds 10]     # the loop alone (rigid-arm double)

Default: ``beltarmd`` (the embedded default: simulated motors + plant FMU in its process) runs as a
subprocess on a port of its own; this process subscribes to ``state``, sends ``enable`` and then a
``goto`` every ``--goal-every`` seconds, alternating between two poses, and finally asks ``status``.

Printed: jitter (wake-up after the deadline) p50/p99/p99.9/max, compute (state in -> commands ready)
p50/p99/max, overruns, the subscriber's message rate and gaps, and the goto latency (put -> the deadline
at which the first command of the move went out; both CLOCK_MONOTONIC on this machine).
Goal (issue 6): jitter p99 <= 50 us, max <= 1 ms, 0 overruns; compute p99 <= 250 us; goto <= 3 ms.

``--profile`` runs the daemon in this process under cProfile (the loop thread only) and prints the
functions that take the loop's time. ``--no-sim`` runs the loop in this process against the rigid-arm
double of the tests (no CAN frames, no simulator thread, no zenoh), which separates the loop's own cost
from what the in-process simulator (a Python thread sharing the GIL) adds.
"""
from __future__ import annotations

import argparse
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

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
POSES = ([0.4, 0.6, -0.4, 0.5], [-0.4, 0.2, 0.4, -0.5])


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def drive(client, seconds: float, goal_every: float) -> dict:
    """Subscribe, enable, send goals; returns the subscriber's and the goals' figures."""
    from beltarmd.io.zenoh_link import STATE_DTYPE

    seqs = []
    sub = client.subscribe_state(lambda payload: seqs.append(int(np.frombuffer(payload, STATE_DTYPE)["seq"][0])))
    client.enable()
    latencies, parts, refused, reached = [], [], [], 0
    start = time.monotonic()
    next_goal, k = start + 0.5, 0
    while time.monotonic() < start + seconds:
        now = time.monotonic()
        if now >= next_goal:
            t_put = time.monotonic()
            reply = client.goto(POSES[k % 2])
            if reply.get("ok"):
                done = client.wait_goal(reply["goal_id"], goal_every)
                reached += done["state"] == "reached"
                if done.get("first_motion_s"):
                    latencies.append((done["first_motion_s"] - t_put) * 1e3)
                    parts.append(((done["received_s"] - t_put) * 1e3, (done["accepted_s"] - done["received_s"]) * 1e3,
                                  (done["first_motion_s"] - done["accepted_s"]) * 1e3))
            else:
                refused.append(reply.get("reason"))
            k += 1
            next_goal += goal_every
        time.sleep(0.05)
    sub.undeclare()
    elapsed = time.monotonic() - start
    s = np.array(seqs)
    return {"messages": len(s), "rate_hz": len(s) / elapsed, "gaps": int((np.diff(s) != 1).sum()) if len(s) > 1 else 0,
            "goals": k, "goals_reached": reached, "goals_refused": refused,
            "goto_latency_ms": {"p50": float(np.percentile(latencies, 50)) if latencies else None,
                                "max": float(max(latencies)) if latencies else None, "n": len(latencies),
                                # put -> daemon's zenoh thread, -> the tick that accepted it, -> its first command out
                                "parts_p50": np.median(parts, axis=0).tolist() if parts else None}}


def run_subprocess(seconds: float, goal_every: float) -> dict:
    from beltarmd.client import Client

    endpoint = free_endpoint()
    proc = subprocess.Popen([str(Path(sys.executable).parent / "beltarmd"), "--listen", endpoint],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        client = None
        for _ in range(200):                      # until it answers
            try:
                client = Client(endpoint, timeout_s=1.0, raise_refused=False)
                client.status()
                break
            except Exception:
                if client is not None:
                    client.close()
                    client = None
                time.sleep(0.1)
        if client is None:
            raise SystemExit(f"beltarmd did not come up: {proc.stdout.read() if proc.poll() is not None else ''}")
        with client:
            status0 = client.status()
            out = drive(client, seconds, goal_every)
            status = client.status()
        out["loop"] = status["loop"]
        out["realtime"] = status["realtime"]
        out["faults"] = status["faults"]
        out["missing_replies"] = status["missing_replies"]
        out["ticks_before_drive"] = status0["loop"]["ticks"]
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
    return out


def run_profile(seconds: float, goal_every: float) -> None:
    import cProfile
    import pstats

    from beltarmd.client import Client
    from beltarmd.daemon.main import Daemon
    from beltarmd.description.config import load_config

    config = load_config()
    endpoint = free_endpoint()
    daemon = Daemon(config, sim=True, listen=[endpoint])
    profile = cProfile.Profile()
    figures = {}

    def client_side():
        time.sleep(0.5)
        with Client(endpoint, raise_refused=False) as client:
            figures.update(drive(client, seconds, goal_every))
            figures["loop"] = client.status()["loop"]
        daemon.loop.request_stop()

    threading.Thread(target=client_side, daemon=True).start()
    try:
        profile.enable()
        daemon.loop.run(realtime=daemon.realtime)
        profile.disable()
    finally:
        daemon.close()
    print(json.dumps({k: figures.get(k) for k in ("loop", "rate_hz", "goto_latency_ms")}))
    stats = pstats.Stats(profile)
    ticks = figures["loop"]["ticks"]
    print(f"\nloop thread, per tick ({ticks} ticks; cProfile itself slows it down):")
    rows = sorted(stats.stats.items(), key=lambda kv: -kv[1][2])[:25]
    for (file, line, func), (cc, nc, tt, ct, callers) in rows:
        print(f"  {tt / ticks * 1e6:8.1f} us own  {ct / ticks * 1e6:8.1f} us total  {nc / ticks:6.2f} calls  "
              f"{Path(file).name}:{line} {func}")


def run_no_sim(seconds: float) -> dict:
    sys.path.insert(0, str(REPO / "tests"))
    from daemon_fakes import RigidArmBus

    from beltarmd.control.controller import Controller
    from beltarmd.daemon.loop import ControlLoop
    from beltarmd.description.config import load_config
    from beltarmd.model.arm import load_arm

    config = load_config()
    arm = load_arm(config)
    control = config["control"]
    loop = ControlLoop(Controller(arm), RigidArmBus(arm), control["rate_hz"], publish=lambda payload: None,
                       spin_us=control["spin_us"])

    def client_side():
        try:   # like the daemon's other threads: one preempted while holding the GIL would stall the loop
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(max(1, control["realtime_priority"] - 10)))
        except OSError:
            pass
        loop.post("enable")
        end, k = time.monotonic() + seconds, 0
        while time.monotonic() < end:
            loop.post("goto", {"joint_angle": POSES[k % 2]})
            k += 1
            time.sleep(2.0)
        loop.request_stop()

    threading.Thread(target=client_side, daemon=True).start()
    loop.run(realtime={"priority": control["realtime_priority"], "cpu": control["cpu"],
                       "lock_memory": control["lock_memory"]})
    return {"loop": loop.stats.summary(), "realtime": loop.realtime}


def print_figures(out: dict) -> None:
    loop = out["loop"]
    print(f"loop     {loop['rate_hz']:g} Hz, {loop['ticks']} ticks, {loop['overruns']} overruns   realtime {out.get('realtime')}")
    print(f"jitter   p50 {loop['jitter_p50_us']:.0f} us  p99 {loop['jitter_p99_us']:.0f} us  p99.9 "
          f"{loop['jitter_p999_us']:.0f} us  max {loop['jitter_max_us']:.0f} us      (goal p99 <= 50, max <= 1000)")
    print(f"compute  p50 {loop['compute_p50_us']:.0f} us  p99 {loop['compute_p99_us']:.0f} us  p99.9 "
          f"{loop['compute_p999_us']:.0f} us  max {loop['compute_max_us']:.0f} us      (goal p99 <= 250)")
    if "rate_hz" in out:
        lat = out["goto_latency_ms"]
        print(f"state    {out['messages']} messages at {out['rate_hz']:.1f} Hz, {out['gaps']} gaps")
        print(f"goals    {out['goals']} sent, {out['goals_reached']} reached, refused: {out['goals_refused'] or 'none'}")
        if lat["n"]:
            print(f"goto     latency p50 {lat['p50']:.2f} ms  max {lat['max']:.2f} ms over {lat['n']}   (goal <= 3 ms)")
            t, q, o = lat["parts_p50"]
            print(f"         p50 parts: put -> daemon {t:.2f} ms, -> accepting tick {q:.2f} ms, -> first command out {o:.2f} ms")
        print(f"faults   {out.get('faults') or 'none'}   missing replies per motor {out.get('missing_replies')}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--goal-every", type=float, default=3.0)
    p.add_argument("--profile", action="store_true")
    p.add_argument("--no-sim", action="store_true")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.profile:
        run_profile(args.seconds, args.goal_every)
        return 0
    out = run_no_sim(args.seconds) if args.no_sim else run_subprocess(args.seconds, args.goal_every)
    out["machine"] = {"cpus": os.cpu_count(), "load_avg": os.getloadavg()}
    print(json.dumps(out)) if args.json else print_figures(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
