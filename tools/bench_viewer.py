#!/usr/bin/env python3
"""The viewer's own cost: `beltarm view` on a running beltarmd (the embedded default, 1 kHz state), one
Foxglove WebSocket client subscribed to /joint_states (100 Hz out), then also to the full-rate plot
channel (1 kHz out). Prints the viewer process's CPU share (of one core, from /proc over the window) and
the latency from the state's stamp (the tick's deadline, CLOCK_MONOTONIC as wall time) to the WebSocket
frame's arrival here, p50/p99.

    tools/bench_viewer.py [--connect EP] [--seconds S] [--json]

Without --connect it starts a daemon of its own (embedded default) on a free loopback port.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from websockets.sync.client import connect as ws_connect

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from beltarmd.client import Client, ClientError  # noqa: E402

BIN = Path(sys.executable).parent
TICKS = os.sysconf("SC_CLK_TCK")


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS          # utime + stime


def wait_daemon(endpoint: str, timeout_s: float = 90.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            with Client(endpoint, liveliness=False) as c:
                if c.status().get("motors") == "answering":
                    return
        except ClientError:
            pass
        time.sleep(0.5)
    raise SystemExit(f"no daemon answering at {endpoint} within {timeout_s:g} s")


def measure(ws, subscribe: dict[int, int], seconds: float, pid: int, new: tuple = ()) -> dict:
    """Subscribe ``new`` of ``subscribe`` (subscription id -> channel id), then receive for ``seconds``."""
    ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": s, "channelId": subscribe[s]} for s in new]}))
    end = time.monotonic() + 0.5                # settle
    while time.monotonic() < end:
        try:
            ws.recv(timeout=0.1)
        except TimeoutError:
            pass
    latency, counts = {s: [] for s in subscribe}, {s: 0 for s in subscribe}
    t0, c0 = time.monotonic(), cpu_s(pid)
    while time.monotonic() - t0 < seconds:
        try:
            frame = ws.recv(timeout=0.5)
        except TimeoutError:
            continue
        now = time.time_ns()
        if isinstance(frame, bytes) and frame[0] == 0x01:
            sub, log_time = struct.unpack_from("<IQ", frame, 1)
            if sub not in counts:            # an earlier phase's subscription
                continue
            counts[sub] += 1
            latency[sub].append((now - log_time) * 1e-6)
    wall, cpu = time.monotonic() - t0, cpu_s(pid) - c0
    return {"cpu_percent": 100.0 * cpu / wall,
            "rates_hz": {s: counts[s] / wall for s in subscribe},
            "latency_ms": {s: {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99))}
                           for s, v in latency.items() if v}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", metavar="EP", help="a running daemon (default: start one)")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    procs = []
    try:
        endpoint = args.connect
        if endpoint is None:
            endpoint = free_endpoint()
            procs.append(subprocess.Popen([str(BIN / "beltarmd"), "--listen", endpoint], stdout=subprocess.DEVNULL,
                                          stderr=subprocess.DEVNULL))
        wait_daemon(endpoint)
        with Client(endpoint, liveliness=False) as c:             # the state rate in
            stream = c.newest_states(seconds=2.0)
            for _ in stream:
                pass
            rate_in = stream.summary()["rate_hz"]
        view = subprocess.Popen([str(BIN / "beltarm"), "view", "--connect", endpoint, "--port", "0"],
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        procs.append(view)
        m = re.search(r"ws://127\.0\.0\.1:(\d+)", view.stdout.readline())
        if m is None:
            raise SystemExit("beltarm view did not start")
        with ws_connect(f"ws://127.0.0.1:{m.group(1)}", subprotocols=["foxglove.sdk.v1"]) as ws:
            channels = {}
            while len(channels) < 4:
                frame = ws.recv(timeout=5)
                if isinstance(frame, str) and json.loads(frame)["op"] == "advertise":
                    channels.update({c["topic"]: c["id"] for c in json.loads(frame)["channels"]})
            idle_c0, idle_t0 = cpu_s(view.pid), time.monotonic()
            time.sleep(min(3.0, args.seconds))
            idle = 100.0 * (cpu_s(view.pid) - idle_c0) / (time.monotonic() - idle_t0)
            joint_states = measure(ws, {1: channels["/joint_states"]}, args.seconds, view.pid, new=(1,))
            both = measure(ws, {1: channels["/joint_states"], 2: channels["/beltarm/state"]}, args.seconds,
                           view.pid, new=(2,))
        result = {"state_in_hz": rate_in, "cpu_percent_no_subscriber": idle,
                  "joint_states": {"cpu_percent": joint_states["cpu_percent"], "rate_hz": joint_states["rates_hz"][1],
                                   "latency_ms": joint_states["latency_ms"].get(1)},
                  "joint_states_and_plot": {"cpu_percent": both["cpu_percent"], "plot_rate_hz": both["rates_hz"][2],
                                            "plot_latency_ms": both["latency_ms"].get(2)},
                  "cpus": os.cpu_count()}
        if args.json:
            print(json.dumps(result))
        else:
            js, pl = result["joint_states"], result["joint_states_and_plot"]
            print(f"state in: {rate_in:.0f} Hz; viewer CPU (of one core): {idle:.1f} % with no subscriber, "
                  f"{js['cpu_percent']:.1f} % with /joint_states at {js['rate_hz']:.0f} Hz, "
                  f"{pl['cpu_percent']:.1f} % with /beltarm/state too at {pl['plot_rate_hz']:.0f} Hz")
            print(f"latency state -> WebSocket frame: /joint_states p50 {js['latency_ms']['p50']:.2f} ms, "
                  f"p99 {js['latency_ms']['p99']:.2f} ms; /beltarm/state p50 {pl['plot_latency_ms']['p50']:.2f} ms, "
                  f"p99 {pl['plot_latency_ms']['p99']:.2f} ms ({result['cpus']} CPUs)")
        return 0
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    p.kill()


if __name__ == "__main__":
    sys.exit(main())
