"""The machine's floor for a zenoh query: a bare queryable answering `status`-sized replies, no daemon.

    .venv/bin/python tools/bench_query_floor.py [--queries 600] [--every 0.05] [--hog] [--json]

What `status` through the daemon cannot beat on this machine: a process with a zenoh peer session and one
queryable that answers every query at once with a fixed JSON reply of ``--reply-bytes`` (3 kB, a status
reply's size), and a client process (a zenoh client session, as ``beltarmd.client.Client`` opens it)
asking it every ``--every`` s, both with the daemon's session settings (``io.zenoh_interface.session_config``:
tcp on 127.0.0.1, no scouting, no shared memory). Printed: the round trip p50 / p99 / max (ms), the
queryable's own callback time p50 / p99 (the reply's build and send in its process), and the floor of the
loop's core beside it (cyclictest, as ``bench_goals``). Both processes run off the loop's core, as the gateway does. ``--hog``:
``stress-ng --cpu 1`` on that core (``bench_loop.Hog``), as a planner computing beside the gateway.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tools"))


FLOOR_S = 10.0          # cyclictest on the loop's core and priority, before and after the queries


def ask(session, n: int, every_s: float) -> list:
    rtt = []
    for _ in range(n):
        t0 = time.perf_counter()
        replies = list(session.get("floor/status", timeout=5.0))
        rtt.append(time.perf_counter() - t0)
        if not replies:
            raise SystemExit("a query got no reply")
        time.sleep(every_s)
    return rtt


def serve(endpoint: str, reply_bytes: int, ready, stop, times) -> None:
    from beltarmd.io.zenoh_interface import open_session, session_config
    section = {"mode": "peer", "listen": [endpoint], "connect": [], "multicast_scouting": False}
    session = open_session(session_config(section, mode="peer", listen=[endpoint], connect=[]), "floor")
    reply = json.dumps({"ok": True, "pad": "x" * max(0, reply_bytes - 20)}).encode()
    spent = []

    def answer(query):
        t0 = time.perf_counter()
        query.reply(query.key_expr, reply)
        spent.append(time.perf_counter() - t0)

    queryable = session.declare_queryable("floor/status", answer)
    ready.set()
    stop.wait()
    times.extend(spent)
    queryable.undeclare()
    session.close()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--queries", type=int, default=600)
    p.add_argument("--every", type=float, default=0.05)
    p.add_argument("--reply-bytes", type=int, default=3000)
    p.add_argument("--hog", action="store_true")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    from bench_loop import Hog, cyclictest, free_endpoint, merged_floor
    from beltarmd.daemon.realtime import loop_core
    from beltarmd.description.config import load_config
    from beltarmd.io.zenoh_interface import open_session, session_config

    config = load_config()
    core, priority = loop_core(config.control.cpu), config.control.realtime_priority
    floor_before = cyclictest(FLOOR_S, priority, core)
    others = set(os.sched_getaffinity(0)) - {core}
    if others:                                    # both ends off the loop's core, as the gateway and a client
        os.sched_setaffinity(0, others)
    endpoint = free_endpoint()
    manager = mp.Manager()
    ready, stop, times = manager.Event(), manager.Event(), manager.list()
    server = mp.get_context("spawn").Process(target=serve, args=(endpoint, args.reply_bytes, ready, stop, times))
    server.start()
    try:
        if not ready.wait(60):
            raise SystemExit("the queryable did not start")
        section = {"mode": "client", "listen": [], "connect": [endpoint], "multicast_scouting": False}
        session = open_session(session_config(section, mode="client", listen=[], connect=[endpoint]), "floor client")
        hog = Hog(core) if args.hog else contextlib.nullcontext()
        with hog:
            rtt = ask(session, args.queries, args.every)
        session.close()
    finally:
        stop.set()
        server.join(30)
    floor = merged_floor([floor_before, cyclictest(FLOOR_S, priority, core)])
    ms = np.array(rtt[10:]) * 1e3                 # the first queries open the route
    cb = np.array(list(times)[10:]) * 1e3
    out = {"queries": int(len(ms)), "hog": bool(args.hog), "rtt_p50_ms": float(np.percentile(ms, 50)),
           "rtt_p99_ms": float(np.percentile(ms, 99)), "rtt_max_ms": float(ms.max()),
           "callback_p50_ms": float(np.percentile(cb, 50)) if len(cb) else None,
           "callback_p99_ms": float(np.percentile(cb, 99)) if len(cb) else None,
           "floor": {k: floor.get(k) for k in ("p50_us", "p99_us", "max_us")}}
    print(f"zenoh query floor{' (hog)' if args.hog else ''}: round trip p50 / p99 / max {out['rtt_p50_ms']:.2f} / "
          f"{out['rtt_p99_ms']:.2f} / {out['rtt_max_ms']:.2f} ms over {out['queries']}, the queryable's callback "
          f"p50 / p99 {out['callback_p50_ms']:.3f} / {out['callback_p99_ms']:.3f} ms; floor p50 / p99 "
          f"{out['floor']['p50_us']} / {out['floor']['p99_us']} us", flush=True)
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
