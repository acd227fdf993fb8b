#!/usr/bin/env python3
"""What recording costs: the loop thread's share per state (``Recorder.state``: store the bytes, copy the
the record's bytes) and the writer thread's per message (JSON + MCAP), against the state message's ``tobytes``
that the loop runs anyway to publish.

    .venv/bin/python tools/bench_record.py
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from beltarmd.control.controller import Controller
from beltarmd.control.supervisor import GoalSupervisor
from beltarmd.control.record import StateMessage
from beltarmd.daemon import recorder as recorder_module
from beltarmd.daemon.recorder import Recorder
from beltarmd.description.config import load_config
from beltarmd.model.arm import load_arm


def percentiles(ns: np.ndarray) -> str:
    p50, p99, p999 = np.percentile(ns, [50, 99, 99.9])
    return f"p50 {p50 / 1e3:.2f} us, p99 {p99 / 1e3:.2f} us, p99.9 {p999 / 1e3:.2f} us, max {ns.max() / 1e3:.1f} us"


def main() -> None:
    argparse.ArgumentParser(description=__doc__.split("\n\n")[0]).parse_args()
    config = load_config()
    controller = Controller(load_arm(config))
    record = StateMessage()
    n = 4096                                       # within the ring (4 s at 1 kHz): the writer is held back
    recorder_module.FLUSH_INTERVAL_S = 3600.0      # the writer waits: the loop's share alone, then the writer's
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        rec = Recorder(config, GoalSupervisor(controller))
        encode_ns, state_ns = np.empty(n), np.empty(n)
        rec.start(path)
        for k in range(n):
            t0 = time.perf_counter_ns()
            record.stamp_ns[0], record.tick[0], record.seq[0] = k * 1_000_000, k, k + 1
            payload = record.tobytes()
            t1 = time.perf_counter_ns()
            rec.state(payload)
            t2 = time.perf_counter_ns()
            encode_ns[k], state_ns[k] = t1 - t0, t2 - t1
        t0 = time.perf_counter()
        rec.stop()                                 # the writer drains all n states now
        writer_s = time.perf_counter() - t0
        size = path.stat().st_size
    print(f"loop thread, StateMessage.tobytes (runs anyway): {percentiles(encode_ns)}")
    print(f"loop thread, Recorder.state (the recording's share): {percentiles(state_ns)}")
    print(f"writer thread: {n} states in {writer_s * 1e3:.1f} ms = {writer_s / n * 1e6:.1f} us per state "
          f"({writer_s / n * 1e3 * 100:.1f} % of one core at 1 kHz); file {size / n:.0f} bytes per state (zstd)")


if __name__ == "__main__":
    main()
