#!/usr/bin/env python3
"""Does run preparation disturb the loop? The daemon's compute time with and without runs being prepared.

    tools/bench_prepare.py [--seconds S] [--every S] [--json]

``beltarmd`` on the embedded default (the simulated arm as its child process), enabled, holding. Two
phases of ``--seconds`` each, read from the state stream (compute_us: state in -> commands ready; overruns):
``quiet`` (nothing asked), then ``preparing``: a ``run`` query every ``--every`` s for a copy of
paper_actuation whose time step is 2 ms, so that each one is loaded, checked and corrected for the
feed-forward (``control.tracking.trajectory_correction``, ~0.1 s of Python) — in the gateway process
(``beltarmd.daemon.prepare``), not in the control process — and then refused
by the loop ("trajectory step 2 ms differs"), so the arm holds throughout and only the preparation
differs between the phases. Prints compute p50/p99/max and overruns per phase; the lead's quiet-machine
run gives the figures (``docs/benchmarks.md``). With ``--json`` the last line is
``{"quiet": {...}, "preparing": {...}, "runs": {"sent", "refused_as_expected"}}``.
"""
import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import numpy as np  # noqa: E402

from beltarmd.planning.library import load_trajectory, save_trajectory  # noqa: E402
from campaign.harness import Rig  # noqa: E402


def figures(records) -> dict:
    c = records["compute_us"].astype(float)
    if len(c) == 0:
        return {"ticks": 0}
    return {"ticks": int(len(c)), "compute_p50_us": float(np.percentile(c, 50)),
            "compute_p99_us": float(np.percentile(c, 99)), "compute_max_us": float(c.max()),
            "overruns": int(records["overruns"][-1]) - int(records["overruns"][0])}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--every", type=float, default=0.25, help="s between run queries in the preparing phase")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-prepare-") as work:
        traj = load_trajectory(ROOT / "config" / "trajectories" / "paper_actuation.npz")
        traj.time = np.arange(len(traj.time)) * 2e-3              # refused by the loop, after the preparation
        wrong = save_trajectory(Path(work) / "paper_2ms.npz", traj)
        rig = Rig(Path(work))
        try:
            rig.request("enable")
            rig.wait_mode("HOLD")
            time.sleep(1.0)
            m = rig.log.mark()
            time.sleep(args.seconds)
            quiet = rig.log.array(m)
            m = rig.log.mark()
            sent = refused = 0
            end = time.monotonic() + args.seconds
            while time.monotonic() < end:
                reply = rig.client.request("run", trajectory=str(wrong), timeout_s=5.0)
                sent += 1
                refused += (not reply.get("ok")) and "differs from the loop period" in reply.get("reason", "")
                time.sleep(args.every)
            preparing = rig.log.array(m)
            mode = rig.status()["mode"]
        finally:
            rig.close()
    out = {"quiet": figures(quiet), "preparing": figures(preparing),
           "runs": {"sent": sent, "refused_as_expected": int(refused)}, "mode_after": mode,
           "machine": {"cpus": os.cpu_count(), "loadavg": os.getloadavg()}}
    print(f"{'phase':10s} {'ticks':>7s} {'compute p50':>12s} {'p99':>8s} {'max':>8s} {'overruns':>9s}")
    for name in ("quiet", "preparing"):
        f = out[name]
        print(f"{name:10s} {f.get('ticks', 0):7d} {f.get('compute_p50_us', float('nan')):10.0f}us "
              f"{f.get('compute_p99_us', float('nan')):6.0f}us {f.get('compute_max_us', float('nan')):6.0f}us "
              f"{f.get('overruns', 0):9d}")
    print(f"runs prepared: {sent} sent, {refused} refused by the loop as expected; mode after: {mode}; "
          f"load average {os.getloadavg()[0]:.1f}")
    if args.json:
        print(json.dumps(out))
    return 0 if refused == sent and mode == "HOLD" else 1


if __name__ == "__main__":
    sys.exit(main())
