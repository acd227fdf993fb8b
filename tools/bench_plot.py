#!/usr/bin/env python3
"""How long `beltarm plot` takes on a long recording (target: a 30 s recording in <= 3 s).

Writes a synthetic recording the way the daemon does (``beltarmd.daemon.recorder.Recorder``: one tick
record per ms, and the simulator's truth per ms) of ``--seconds`` s, then times ``beltarm plot`` on it as a
user runs it (a fresh process: imports included) and prints one line (``--json``: one JSON object).

    tools/bench_plot.py [--seconds 30] [--json]
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def write_recording(path: Path, seconds: float) -> int:
    from beltarmd.control.record import STATE_DTYPE, STATE_VERSION
    from beltarmd.daemon.recorder import Recorder
    from beltarmd.description.config import load_config
    from beltarmd.sim.truth import N_VALUES

    config = load_config()
    recorder = Recorder(config)
    recorder.start(path)
    n = int(seconds * 1000)
    rec = np.zeros(1, STATE_DTYPE)
    rec["version"] = STATE_VERSION
    t0 = time.monotonic_ns()
    truth = np.zeros(N_VALUES, "<f8")             # time, joint_angle[4], ... (beltarmd.sim.truth)
    for k in range(n):
        t = k * 1e-3
        q = 0.5 * np.sin(2 * np.pi * 0.2 * t + np.arange(4))
        r = rec[0]
        r["stamp_ns"], r["seq"], r["tick"], r["mode"], r["flags"] = t0 + k * 1_000_000, k + 1, k, 3, 4
        r["joint_angle"], r["reference_joint_angle"] = q, q + 1e-3
        r["motor_angle"], r["motor_velocity"] = q * 3.0, np.cos(t + np.arange(4))
        r["motor_torque_cmd"], r["motor_torque"] = np.sin(3 * t + np.arange(4)), np.sin(3 * t + np.arange(4))
        r["jitter_us"], r["compute_us"] = 20 + 10 * np.random.rand(), 80 + 20 * np.random.rand()
        recorder.state(rec.tobytes())
        truth[0], truth[1:5] = t, q
        recorder.truth(truth.tobytes(), t0 + k * 1_000_000)
        if k % 200 == 0:
            time.sleep(0.02)                       # the writer thread keeps up (its ring holds seconds)
    recorder.stop()
    return n


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-plot-") as tmp:
        mcap = Path(tmp) / "run.mcap"
        ticks = write_recording(mcap, args.seconds)
        start = time.monotonic()
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        subprocess.run([str(Path(sys.executable).parent / "beltarm"), "plot", str(mcap), "--output",
                        str(Path(tmp) / "run.png")], check=True, capture_output=True, cwd=REPO)
        wall = time.monotonic() - start
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        size = mcap.stat().st_size
    out = {"recording_s": args.seconds, "states": ticks, "mcap_MB": size / 1e6, "plot_wall_s": wall,
           "plot_cpu_s": cpu}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"beltarm plot of a {args.seconds:g} s recording ({ticks} states + truth, {size / 1e6:.1f} MB): "
              f"{wall:.2f} s wall, {cpu:.2f} s CPU")
    return 0


if __name__ == "__main__":
    sys.exit(main())
