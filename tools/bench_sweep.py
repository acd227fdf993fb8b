"""`beltarm sweep` on one worker and on two: the wall time of each, their ratio, and whether the rows are equal.

    .venv/bin/python tools/bench_sweep.py [--variants 25] [--trajectory paper_actuation,fast_actuation_0p5s]
                                          [--plants nominal,kmu0.8,kmu1.2,payload0.8,payload1.2] [--json]
    .venv/bin/python tools/bench_sweep.py --variants 2 --trajectory fast_actuation_0p5s --plants nominal,kmu1.2

The variants: a grid over BeltWeights' ``theta`` and ``theta_dot``, each its default x 2**k for k in
linspace(-1, 1, ceil(sqrt(N))) (5 x 5 for the default 25), the first N, written to a temporary JSON file.
The sweep (variants x plants x trajectories lock-step co-simulations) runs as ``beltarm sweep --json
--quiet`` in a fresh process, ``--workers 1`` (in that process), then ``--workers 2`` (a LocalCluster of
two worker processes); ``wall_s`` is each sweep's own figure (the cluster's start included, the
interpreter's not), ``process_s`` the whole command's. Target: ``ratio`` (2 workers' wall_s over 1's) <=
0.6 on a 2-core machine, rows identical. ``s_per_run``: one worker's wall_s over the runs (its share of the
plant FMUs and belt gains included), to size a larger sweep.

``"floor"``: cyclictest on the loop's core and priority, FLOOR_S before and after the sweeps
(``bench_loop.cyclictest``), beside the figures: the machine's state while they ran. ``--json``: one line
``{"runs", "variants", "trajectories", "plants", "workers_1": {...}, "workers_2": {...}, "ratio",
"rows_identical", "s_per_run", "floor"}``. Exit 1 when a sweep failed or the rows differ.
"""
from __future__ import annotations

import argparse
import itertools
import json
import math
import subprocess
import sys
import tempfile
import time
from dataclasses import fields
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench_loop import cyclictest, merged_floor  # noqa: E402  (tools/ is the script's directory)

FLOOR_S = 10                # cyclictest before and after the sweeps
GRID = ("theta", "theta_dot")
TRAJECTORIES = "paper_actuation,fast_actuation_0p5s"
PLANTS = "nominal,kmu0.8,kmu1.2,payload0.8,payload1.2"


def variants(n: int) -> list[dict]:
    """The first n of the grid over GRID's two BeltWeights fields about their defaults."""
    from beltarmd.planning.belt_lqr import BeltWeights
    default = {f.name: f.default for f in fields(BeltWeights)}
    side = max(1, math.ceil(math.sqrt(n)))
    factors = [1.0] if side == 1 else [float(2.0 ** k) for k in np.linspace(-1.0, 1.0, side)]
    grid = [{GRID[0]: default[GRID[0]] * a, GRID[1]: default[GRID[1]] * b} for a, b in itertools.product(factors, factors)]
    return grid[:n]


def run_sweep(args, variants_path: Path, workers: int) -> dict:
    cmd = [sys.executable, "-m", "beltarmd.cli.beltarm", "sweep", "--trajectory", args.trajectory, "--plants",
           args.plants, "--variants", str(variants_path), "--workers", str(workers), "--json", "--quiet"]
    if args.config:
        cmd += ["--config", args.config]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    process_s = time.perf_counter() - t0
    if proc.returncode != 0:
        return {"error": f"--workers {workers}: exit {proc.returncode}: {proc.stderr.strip()[-500:]}"}
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["process_s"] = process_s
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variants", type=int, default=25, metavar="N", help="weight variants (default 25)")
    p.add_argument("--trajectory", default=TRAJECTORIES, metavar="NAME[,NAME]")
    p.add_argument("--plants", default=PLANTS, metavar="PLANT[,PLANT]")
    p.add_argument("--config", help="arm description YAML (default: config/beltarm.yaml)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.variants < 1:
        p.error("--variants must be at least 1")

    from beltarmd.daemon.realtime import loop_core
    from beltarmd.description.config import load_config
    config = load_config(args.config)
    core, priority = loop_core(config.control.cpu), config.control.realtime_priority
    n_runs = args.variants * len(args.trajectory.split(",")) * len(args.plants.split(","))

    floor_before = cyclictest(FLOOR_S, priority, core)
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        path = Path(tmp) / "variants.json"
        path.write_text(json.dumps(variants(args.variants)))
        one = run_sweep(args, path, 1)
        two = run_sweep(args, path, 2)
    floor = merged_floor([floor_before, cyclictest(FLOOR_S, priority, core)])

    ok = "error" not in one and "error" not in two
    identical = ok and one["rows"] == two["rows"]
    summary = {k: v for k, v in one.items() if k != "rows"}, {k: v for k, v in two.items() if k != "rows"}
    out = {"runs": n_runs, "variants": args.variants, "trajectories": args.trajectory, "plants": args.plants,
           "workers_1": summary[0], "workers_2": summary[1],
           "ratio": two["wall_s"] / one["wall_s"] if ok else None, "rows_identical": identical,
           "s_per_run": one["wall_s"] / n_runs if "error" not in one else None,
           "floor": {k: v for k, v in floor.items() if k != "runs"} | {"seconds_before_and_after": FLOOR_S}}
    if args.json:
        print(json.dumps(out), flush=True)
    else:
        for label, s in (("--workers 1", summary[0]), ("--workers 2", summary[1])):
            print(f"{label}: " + (s["error"] if "error" in s else
                                  f"wall {s['wall_s']:.1f} s (process {s['process_s']:.1f} s) on {s['workers']} worker(s)"))
        if ok:
            print(f"{n_runs} runs; ratio {out['ratio']:.3f} (target <= 0.6); rows identical: {identical}; "
                  f"{out['s_per_run']:.2f} s per run on one worker")
        print(f"floor (cyclictest FIFO {priority}, cpu {core}, {FLOOR_S} s before and after): p50 {floor.get('p50_us')} "
              f"p99 {floor.get('p99_us')} max {floor.get('max_us')} us" + (f"; {floor['error']}" if "error" in floor else ""))
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
