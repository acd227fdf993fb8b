"""The daemon's loop timing beside the machine's own floor, quiet and under a CPU hog, with CPU per thread.

    .venv/bin/python tools/bench_loop.py [--duration 30] [--conditions quiet,hog] [--json]
    .venv/bin/python tools/bench_loop.py --no-sim [--duration 10]   # the loop alone (rigid-arm double)
    .venv/bin/python tools/bench_loop.py --profile [--duration 10]  # where the loop thread's time goes
    .venv/bin/python tools/bench_loop.py --viewer [--conditions quiet]  # with a Foxglove viewer streaming

Per condition (``quiet``; ``hog``: ``stress-ng --cpu N --taskset`` on every core but the loop's, or busy
Python processes where stress-ng is missing): cyclictest (Debian ``rt-tests``, installed with apt-get when
missing) at the loop's SCHED_FIFO priority and core for ``--duration`` s, then the daemon for
``--duration`` s, then cyclictest again; the floor is both cyclictest runs together. Printed: the loop's
jitter (wake-up after the deadline) and compute (state in -> commands ready) p50/p99/p99.9/max, the
ratio of the loop's jitter p99 to the floor's, overruns against the floor's wake-ups >= 500 us late over
the same number of ticks (the machine's own stalls), the replies' arrival after the send, the state
stream's rate and gaps, the goto latency (put -> the end of the tick whose command is the move's first: that tick's
deadline plus the compute p50), and the CPU of each process and thread of the daemon in DISABLED, HOLD and TRACKING (the loop
thread also without its spin before the deadlines: ``control.spin_us``).

Default: ``beltarmd`` (the embedded default) runs as a subprocess on a port of its own: ``--phase`` s
DISABLED, ``--phase`` s HOLD, the library trajectory ``paper_actuation`` (TRACKING), then gotos every
``--goal-every`` s until ``--duration`` is over. ``--no-sim`` runs the loop in this process against the
rigid-arm double of the tests (no CAN frames, no simulator, no zenoh): the loop's own cost.
``--json``: one line ``{"conditions": [{"condition": "quiet"|"hog", "floor": {...}, "loop": {...},
"ratio_p99": x, ...}], "machine": {...}}``. Targets: jitter p99 <= 0.5 x the floor's p99;
compute p50 <= 50 us, p99 <= 100 us; loop thread's work <= 20 % of its core, gateway process <= 5 %.
Run it on an otherwise quiet machine (root: SCHED_FIFO, pinning, mlock).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
POSES = ([0.4, 0.6, -0.4, 0.5], [-0.4, 0.2, 0.4, -0.5])


def stop_daemon(proc) -> None:
    """SIGTERM a daemon started by a benchmark, SIGKILL if it has not ended within 10 s."""
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


LATE_US = 500.0          # a wake-up this late is a stall of the machine (no code beats it)
CLK_TCK = os.sysconf("SC_CLK_TCK")
CPUS = frozenset(os.sched_getaffinity(0))   # at start: --no-sim pins this process's main thread later


def _as_started() -> None:
    """preexec_fn of the processes started here: normal policy on every core, whatever this thread now is
    (``--no-sim`` makes it SCHED_FIFO and pins it; a child would inherit both)."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    os.sched_setaffinity(0, CPUS)


def ensure_tool(name: str, package: str) -> bool:
    """``name`` on PATH, installing Debian's ``package`` with apt-get when it is missing (root)."""
    if shutil.which(name):
        return True
    for cmd in (["apt-get", "install", "-y", package], ["apt-get", "update"], ["apt-get", "install", "-y", package]):
        try:
            subprocess.run(cmd, capture_output=True, timeout=600, check=False)
        except (OSError, subprocess.TimeoutExpired):
            return False
        if shutil.which(name):
            return True
    return shutil.which(name) is not None


def histogram_figures(counts: np.ndarray, overflow: int, max_us: float) -> dict:
    """p50/p99/p99.9 (upper edge of the 1 us bin) and the count >= LATE_US of a latency histogram."""
    n = int(counts.sum()) + overflow
    if n == 0:
        return {"samples": 0}
    cumulative = np.cumsum(counts)

    def pct(p):
        i = int(np.searchsorted(cumulative, p / 100.0 * n))
        return max_us if i >= len(counts) else min(float(i + 1), max_us)
    return {"samples": n, "p50_us": pct(50), "p99_us": pct(99), "p999_us": pct(99.9), "max_us": max_us,
            "late_500us": int(counts[int(LATE_US):].sum()) + overflow}


def cyclictest(seconds: float, priority: int, core: int) -> dict:
    """cyclictest at ``priority`` (SCHED_FIFO) on ``core``, 1 ms interval, clock_nanosleep to absolute times."""
    if not ensure_tool("cyclictest", "rt-tests"):
        return {"error": "cyclictest not available (apt-get install rt-tests failed)"}
    bins = 10000
    with tempfile.TemporaryDirectory() as tmp:
        hist = Path(tmp) / "hist"
        cmd = ["cyclictest", "-m", "-q", f"-p{priority}", f"-a{core}", "-t1", "-i1000", f"-D{max(1, int(round(seconds)))}",
               f"-h{bins}", f"--histfile={hist}"]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 60, preexec_fn=_as_started)
        except subprocess.TimeoutExpired:
            return {"error": "cyclictest did not end"}
        if proc.returncode != 0 or not hist.exists():
            return {"error": f"cyclictest failed ({proc.returncode}): {proc.stderr.strip()[-300:]}"}
        counts, overflow, max_us = np.zeros(bins, dtype=np.int64), 0, 0.0
        for line in hist.read_text().splitlines():
            if line.startswith("# Histogram Overflows"):
                overflow = int(line.split(":")[1].split()[0])
            elif line.startswith("# Max Latencies"):
                max_us = float(line.split(":")[1].split()[0])
            elif line and line[0].isdigit():
                k, c = line.split()[:2]
                if int(k) < bins:
                    counts[int(k)] = int(c)
    out = histogram_figures(counts, overflow, max_us)
    out["counts"], out["overflow"] = counts, overflow
    return out


def merged_floor(runs: list[dict]) -> dict:
    good = [r for r in runs if "counts" in r]
    if not good:
        return {"error": "; ".join(r.get("error", "?") for r in runs)}
    counts = sum(r["counts"] for r in good)
    out = histogram_figures(counts, sum(r["overflow"] for r in good), max(r["max_us"] for r in good))
    out["runs"] = [{k: v for k, v in r.items() if k not in ("counts", "overflow")} for r in runs]
    return out


class Hog:
    """A CPU hog on every core but ``core`` (stress-ng where installed, else busy Python processes)."""

    def __init__(self, core: int):
        self.cores = sorted(CPUS - {core})
        self.procs: list[subprocess.Popen] = []
        self.how = None

    def __enter__(self):
        if not self.cores:
            self.how = "none (no core but the loop's)"
            return self
        if ensure_tool("stress-ng", "stress-ng"):
            self.how = f"stress-ng --cpu {len(self.cores)} --taskset {','.join(map(str, self.cores))}"
            self.procs.append(subprocess.Popen(self.how.split(), stdout=subprocess.DEVNULL, preexec_fn=_as_started,
                                               stderr=subprocess.DEVNULL, start_new_session=True))
        else:
            self.how = f"{len(self.cores)} busy Python processes on cores {self.cores}"
            for c in self.cores:
                p = subprocess.Popen([sys.executable, "-c", "while True: pass"], start_new_session=True,
                                     preexec_fn=_as_started)
                os.sched_setaffinity(p.pid, {c})
                self.procs.append(p)
        time.sleep(0.5)
        return self

    def __exit__(self, *exc):
        for p in self.procs:                       # each its own session: the hog and its workers only
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        self.procs = []


def _children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(x) for x in f.read().split()]
    except OSError:
        return []


def cpu_times(pid: int) -> dict:
    """{"process": s, "threads": {"name (tid)": s}} of ``pid`` (utime + stime)."""
    def stat_s(path):
        with open(path) as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / CLK_TCK
    out = {"process": stat_s(f"/proc/{pid}/stat"), "threads": {}}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/comm") as f:
                name = f.read().strip()
            key = "loop" if int(tid) == pid else f"{name} ({tid})"
            out["threads"][key] = stat_s(f"/proc/{pid}/task/{tid}/stat")
        except OSError:
            continue
    return out


def cpu_share(before: dict, after: dict, seconds: float) -> dict:
    """% of one core per process and thread between two :func:`cpu_times` snapshots."""
    return {"process": 100 * (after["process"] - before["process"]) / seconds,
            "threads": {k: round(100 * (v - before["threads"].get(k, 0.0)) / seconds, 1)
                        for k, v in after["threads"].items() if v - before["threads"].get(k, 0.0) > 0}}


class CpuMeter:
    """CPU of the daemon (per thread), of its gateway process and the loop's spin, per phase."""

    def __init__(self, pid: int, client):
        self.pid, self.client = pid, client
        self.gateway = None
        self.phases = {}

    def _snap(self):
        if self.gateway is None:
            kids = _children(self.pid)
            self.gateway = kids[0] if kids else None
        gateway = cpu_times(self.gateway) if self.gateway else None
        return time.monotonic(), cpu_times(self.pid), gateway, self.client.status()["loop"].get("spin_s", 0.0)

    def start(self):
        self._start = self._snap()

    def stop(self, phase: str):
        t1, d1, l1, spin1 = self._snap()
        t0, d0, l0, spin0 = self._start
        seconds = t1 - t0
        daemon = cpu_share(d0, d1, seconds)
        loop = daemon["threads"].get("loop", 0.0)
        spin = 100 * (spin1 - spin0) / seconds
        self.phases[phase] = {"seconds": round(seconds, 2), "daemon_process": round(daemon["process"], 1),
                              "threads": daemon["threads"], "loop_thread": loop, "loop_spin": round(spin, 1),
                              "loop_work": round(loop - spin, 1),
                              "gateway_process": round(cpu_share(l0, l1, seconds)["process"], 1) if l0 and l1 else None}


def drive(client, seconds: float, goal_every: float) -> dict:
    """Subscribe, enable, send goals; returns the subscriber's and the goals' figures."""
    from beltarmd.io.zenoh_interface import STATE_DTYPE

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


class Viewer:
    """``beltarm view`` on the daemon and a Foxglove WebSocket client here subscribed to /joint_states and
    the plot channel for the whole run (``--viewer``): the loop measured with a viewer streaming."""

    def __init__(self, endpoint: str):
        self.port = int(free_endpoint().rsplit(":", 1)[1])
        self.proc = subprocess.Popen([str(Path(sys.executable).parent / "beltarm"), "view", "--connect", endpoint,
                                      "--port", str(self.port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                     preexec_fn=_as_started)
        self.frames = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        from websockets.sync.client import connect
        for _ in range(300):                       # until it listens
            try:
                ws = connect(f"ws://127.0.0.1:{self.port}", subprotocols=["foxglove.sdk.v1"])
                break
            except OSError:
                time.sleep(0.1)
        else:
            return
        with ws:
            subscribed = False
            while not self._stop.is_set():
                try:
                    frame = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                if isinstance(frame, str) and not subscribed:
                    msg = json.loads(frame)
                    if msg.get("op") == "advertise":
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": i, "channelId": c["id"]} for i, c in enumerate(msg["channels"])]}))
                        subscribed = True
                elif isinstance(frame, bytes):
                    self.frames += 1

    def close(self) -> int:
        self._stop.set()
        self._thread.join(5)
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        return self.frames


def run_subprocess(seconds: float, goal_every: float, phase_s: float = 3.0, viewer: bool = False) -> dict:
    from beltarmd.client import Client

    endpoint = free_endpoint()
    log = tempfile.TemporaryFile("w+")           # not a pipe: nobody reads it while the daemon runs
    proc = subprocess.Popen([str(Path(sys.executable).parent / "beltarmd"), "--listen", endpoint],
                            stdout=log, stderr=subprocess.STDOUT, text=True, preexec_fn=_as_started)
    try:
        client = None
        for _ in range(200):                      # until it answers
            try:
                client = Client(endpoint, timeout_s=2.0, raise_refused=False)
                client.status()
                break
            except Exception:
                if client is not None:
                    client.close()
                    client = None
                time.sleep(0.1)
        if client is None:
            log.seek(0)
            raise SystemExit(f"beltarmd did not come up: {log.read()[-2000:]}")
        view = Viewer(endpoint) if viewer else None
        with client:
            started = time.monotonic()
            status0 = client.status()
            cpu = CpuMeter(proc.pid, client)
            cpu.start()
            time.sleep(phase_s)
            cpu.stop("DISABLED")
            client.enable()
            time.sleep(0.2)
            cpu.start()
            time.sleep(phase_s)
            cpu.stop("HOLD")
            cpu.start()
            run = client.run("paper_actuation", wait=True, timeout_s=60)
            cpu.stop("TRACKING")
            out = drive(client, max(goal_every + 1.0, seconds - (time.monotonic() - started)), goal_every)
            status = client.status()
        out["cpu_percent"] = cpu.phases
        out["run"] = {k: run.get(k) for k in ("state", "reason")} | {
            k: (run.get("report") or {}).get(k) for k in ("rms_error_rad", "final_error_rad", "max_error_rad", "truth")}
        out["loop"] = status["loop"]
        out["realtime"] = status["realtime"]
        out["faults"] = status["faults"]
        out["missing_replies"] = status["missing_replies"]
        out["ticks_before_drive"] = status0["loop"]["ticks"]
        if view is not None:
            out["viewer_frames"] = view.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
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
    from beltarmd.control.supervisor import GoalSupervisor
    from beltarmd.daemon.loop import ControlLoop
    from beltarmd.description.config import load_config
    from beltarmd.model.arm import load_arm

    config = load_config()
    arm = load_arm(config)
    control = config.control
    loop = ControlLoop(GoalSupervisor(Controller(arm)), RigidArmBus(arm), control.rate_hz, publish=lambda payload: None,
                       spin_us=control.spin_us)

    def client_side():
        try:   # like the daemon's other threads: one preempted while holding the GIL would stall the loop
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(max(1, control.realtime_priority - 10)))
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
    t0, cpu0 = time.monotonic(), time.thread_time()
    loop.run(realtime={"priority": control.realtime_priority, "cpu": control.cpu,
                       "lock_memory": control.lock_memory})
    elapsed, cpu = time.monotonic() - t0, time.thread_time() - cpu0
    spin = loop.clock.spun_ns * 1e-9
    return {"loop": loop.stats.summary(), "realtime": loop.realtime,
            "cpu_percent": {"HOLD+MOVING": {"loop_thread": round(100 * cpu / elapsed, 1),
                                            "loop_spin": round(100 * spin / elapsed, 1),
                                            "loop_work": round(100 * (cpu - spin) / elapsed, 1)}}}


def run_condition(condition: str, args, control: dict) -> dict:
    """cyclictest, the loop, cyclictest again, under ``condition`` ("quiet" or "hog")."""
    from contextlib import nullcontext

    from beltarmd.daemon.realtime import loop_core

    core, priority = loop_core(control.cpu), control.realtime_priority
    hog = Hog(core) if condition == "hog" else nullcontext()
    with hog:
        before = cyclictest(args.duration, priority, core) if not args.no_floor else {"error": "--no-floor"}
        out = run_no_sim(args.duration) if args.no_sim else run_subprocess(args.duration, args.goal_every, args.phase,
                                                                                    args.viewer)
        after = cyclictest(args.duration, priority, core) if not args.no_floor else {"error": "--no-floor"}
    floor, loop = merged_floor([before, after]), out["loop"]
    result = {"condition": condition, "hog": getattr(hog, "how", None), "floor": floor, "loop": loop,
              "ratio_p99": (loop["jitter_p99_us"] / floor["p99_us"]) if floor.get("p99_us") else None}
    if floor.get("samples"):   # the machine's own stalls over as many ticks as the loop ran
        result["floor_late_500us_per_loop_ticks"] = floor["late_500us"] * loop["ticks"] / floor["samples"]
    result.update({k: v for k, v in out.items() if k != "loop"})
    return result


def print_figures(out: dict) -> None:
    loop, floor = out["loop"], out.get("floor", {})
    print(f"== {out.get('condition', 'quiet')}{' (' + out['hog'] + ')' if out.get('hog') else ''}")
    print(f"loop     {loop['rate_hz']:g} Hz ({loop.get('tick_rate_hz', 0):.1f} Hz executed), {loop['ticks']} ticks, "
          f"{loop['overruns']} overruns   realtime {out.get('realtime')}")
    if floor.get("samples"):
        print(f"floor    cyclictest {floor['samples']} wake-ups: p50 {floor['p50_us']:.0f} us  p99 {floor['p99_us']:.0f} us  "
              f"p99.9 {floor['p999_us']:.0f} us  max {floor['max_us']:.0f} us, {floor['late_500us']} >= 500 us "
              f"({out['floor_late_500us_per_loop_ticks']:.0f} over the loop's ticks)")
    elif floor:
        print(f"floor    {floor.get('error')}")
    ratio = f"   ratio to the floor {out['ratio_p99']:.2f} (goal <= 0.5)" if out.get("ratio_p99") is not None else ""
    print(f"jitter   p50 {loop['jitter_p50_us']:.0f} us  p99 {loop['jitter_p99_us']:.0f} us  p99.9 "
          f"{loop['jitter_p999_us']:.0f} us  max {loop['jitter_max_us']:.0f} us{ratio}")
    print(f"compute  p50 {loop['compute_p50_us']:.0f} us  p99 {loop['compute_p99_us']:.0f} us  p99.9 "
          f"{loop['compute_p999_us']:.0f} us  max {loop['compute_max_us']:.0f} us      (goal p50 <= 50, p99 <= 100)")
    if loop.get("reply_max_us"):
        print(f"replies  last of a tick after the send: p50 {loop['reply_p50_us']:.0f} us  p99 {loop['reply_p99_us']:.0f} us"
              f"  p99.9 {loop['reply_p999_us']:.0f} us  max {loop['reply_max_us']:.0f} us")
    for phase, c in out.get("cpu_percent", {}).items():
        threads = ", ".join(f"{k} {v:.0f}" for k, v in sorted(c.get("threads", {}).items(), key=lambda kv: -kv[1]))
        print(f"cpu      {phase}: loop thread {c['loop_thread']:.0f} % (work {c['loop_work']:.0f} %, spin "
              f"{c['loop_spin']:.0f} %; goal work <= 20)"
              + (f", gateway process {c['gateway_process']:.0f} % (goal <= 5)" if c.get("gateway_process") is not None else "")
              + (f"; process {c['daemon_process']:.0f} %: {threads}" if threads else ""))
    if "run" in out:
        r = out["run"]
        rms, final = r.get("rms_error_rad"), r.get("final_error_rad")
        print(f"run      paper_actuation: {r.get('state')}{' - ' + r['reason'] if r.get('reason') else ''}"
              + (f", rms {rms * 1e3:.2f} mrad, final {final * 1e3:.2f} mrad (truth {r.get('truth')}; goal rms <= 2, "
                 f"final <= 1.5)" if rms is not None else ""))
    if "rate_hz" in out:
        lat = out["goto_latency_ms"]
        print(f"state    {out['messages']} messages at {out['rate_hz']:.1f} Hz, {out['gaps']} gaps")
        print(f"goals    {out['goals']} sent, {out['goals_reached']} reached, refused: {out['goals_refused'] or 'none'}")
        if lat["n"]:
            c50 = loop["compute_p50_us"] * 1e-3      # the accepting tick's command leaves at its end
            print(f"goto     latency p50 {lat['p50'] + c50:.2f} ms  max {lat['max'] + c50:.2f} ms over {lat['n']}   "
                  f"(goal p50 <= 2 ms)")
            t, q, o = lat["parts_p50"]
            print(f"         p50 parts: put -> daemon {t:.2f} ms, -> the tick that accepts it and sends its first "
                  f"command {q + o:.2f} ms, -> that command out at the tick's end {c50:.2f} ms (compute p50)")
        print(f"faults   {out.get('faults') or 'none'}   missing replies per motor {out.get('missing_replies')}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", "--seconds", type=float, default=30.0, dest="duration",
                   help="seconds of the loop, and of each cyclictest run (default 30)")
    p.add_argument("--conditions", default="quiet,hog", help="comma-separated: quiet, hog (default both)")
    p.add_argument("--phase", type=float, default=3.0, help="seconds of DISABLED and of HOLD measured (default 3)")
    p.add_argument("--goal-every", type=float, default=3.0)
    p.add_argument("--no-floor", action="store_true", help="skip cyclictest")
    p.add_argument("--profile", action="store_true")
    p.add_argument("--no-sim", action="store_true")
    p.add_argument("--viewer", action="store_true",
                   help="a beltarm view on the daemon with a WebSocket client subscribed to every channel")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.profile:
        run_profile(args.duration, args.goal_every)
        return 0
    from beltarmd.description.config import load_config
    control = load_config().control
    conditions = [c.strip() for c in args.conditions.split(",") if c.strip()]
    bad = [c for c in conditions if c not in ("quiet", "hog")]
    if bad:
        p.error(f"--conditions: unknown {bad} (quiet, hog)")
    results = []
    for condition in conditions:
        results.append(run_condition(condition, args, control))
        if not args.json:
            print_figures(results[-1])
    machine = {"cpus": os.cpu_count(), "load_avg": os.getloadavg(), "no_sim": args.no_sim,
               "spin_us": control.spin_us, "duration_s": args.duration}
    if args.json:
        print(json.dumps({"conditions": results, "machine": machine}))
    else:
        print(f"machine  {machine}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
