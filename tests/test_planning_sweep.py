"""`beltarm sweep`: the Dask sweep's rows are the serial sweep's, exactly, on a LocalCluster of 2 workers and
on a dask.distributed scheduler started here; an address with no scheduler, and bad plants and variants,
are user errors."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("dask")

from beltarmd.cli import dask_tasks  # noqa: E402
from beltarmd.cli.cmd_sweep import parse_plants, parse_variants, sweep  # noqa: E402
from beltarmd.errors import BeltarmError  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
FAST = "fast_actuation_0p5s"
VARIANTS = [{}, {"theta_dot": 60.0}]
KEYS = {"trajectory", "plant", "variant", "rms_mrad", "final_mrad", "residual_mrad", "max_motor_torque_Nm"}


def beltarm(*args, env=None):
    return subprocess.run([sys.executable, "-m", "beltarmd.cli.beltarm", *map(str, args)], capture_output=True,
                          text=True, cwd=REPO, env=None if env is None else {**os.environ, **env})


@pytest.fixture(scope="module")
def cluster():
    """A dask.distributed scheduler with 2 worker processes on 127.0.0.1, for the tests' --scheduler."""
    pytest.importorskip("distributed")
    with dask_tasks.local_cluster(2) as c:
        yield c


@pytest.fixture(scope="module")
def serial_rows():
    """The tiny sweep's co-simulations in this process (--workers 1)."""
    return json.loads(json.dumps(sweep(None, [FAST], parse_plants("nominal,kmu1.2"), VARIANTS, workers=1)["rows"]))


def cli_sweep(*where):
    def run(variants):
        proc = beltarm("sweep", "--trajectory", FAST, "--plants", "nominal,kmu1.2", "--variants", variants,
                       *where, "--json", "--quiet")
        assert proc.returncode == 0, proc.stderr
        return json.loads(proc.stdout.strip().splitlines()[-1])
    return run


def plan_row(config_path, trajectory, name, plant, variant, fmu) -> dict:
    """A row from the graph's deterministic parts (the plant FMU built, the belt gains rebuilt): the belt
    plan's figures, the FMU's size."""
    belt = trajectory.meta["belt"]
    return {"trajectory": name, "plant": plant, "variant": variant, "cost": belt["cost"],
            "nominal_rms_error_rad": belt["nominal_rms_error_rad"], "gain_sum": float(abs(trajectory.belt["belt_gain"]).sum()),
            "fmu_bytes": None if fmu is None else Path(fmu).stat().st_size}


def test_the_dask_graph_gives_the_serial_rows():
    """A LocalCluster of two worker processes against the synchronous scheduler: the same rows, in the same
    order."""
    plants = parse_plants("nominal,kmu1.2")
    parallel = sweep(None, [FAST], plants, VARIANTS, workers=2, row=plan_row)
    serial = sweep(None, [FAST], plants, VARIANTS, workers=1, row=plan_row)
    assert parallel["workers"] == 2 and serial["workers"] == 1
    assert [(r["plant"], r["variant"]) for r in parallel["rows"]] == [
        ("nominal", 0), ("nominal", 1), ("kmu1.2", 0), ("kmu1.2", 1)]
    assert parallel["rows"] == serial["rows"]
    assert parallel["rows"][0]["cost"] != parallel["rows"][1]["cost"]     # the variants do differ
    assert parallel["rows"][2]["fmu_bytes"] > 0


def test_beltarm_sweep_rows_are_the_serial_rows(tmp_path, serial_rows):
    """`beltarm sweep --workers 2 --json`: its rows' keys, and the lock-step co-simulations' figures exactly
    those of the sweep in one process."""
    variants = tmp_path / "variants.json"
    variants.write_text(json.dumps(VARIANTS))
    parallel = cli_sweep("--workers", 2)(variants)
    assert parallel["workers"] == 2 and parallel["wall_s"] > 0
    assert [(r["plant"], r["variant"]) for r in parallel["rows"]] == [
        ("nominal", 0), ("nominal", 1), ("kmu1.2", 0), ("kmu1.2", 1)]
    for row in parallel["rows"]:
        assert KEYS <= row.keys() and row["feedback"] == "belt_lqr", row
        assert row["goal_state"] != "done" or row["rms_mrad"] > 0
    assert parallel["rows"] == serial_rows


def test_beltarm_sweep_on_a_scheduler_gives_the_serial_rows(tmp_path, cluster, serial_rows):
    variants = tmp_path / "variants.json"
    variants.write_text(json.dumps(VARIANTS))
    out = cli_sweep("--scheduler", cluster.scheduler_address)(variants)
    assert out["workers"] == 2
    assert out["rows"] == serial_rows


def test_an_address_with_no_scheduler_is_a_user_error():
    with socket.socket() as s:                    # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{s.getsockname()[1]}"
    proc = beltarm("sweep", "--trajectory", FAST, "--scheduler", address, "--json",
                   env={"DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "2s"})
    assert proc.returncode == 2 and proc.stdout == ""
    assert f"--scheduler {address}: no dask scheduler there" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_independent_calls_run_here_or_on_workers(cluster):
    import operator
    calls = [(1, 2), (3, 4), (5, 6)]
    assert dask_tasks.runs_here(None, None, 1) and dask_tasks.runs_here(4, None, 1)
    assert not dask_tasks.runs_here(2, None, 3) and not dask_tasks.runs_here(1, cluster.scheduler_address, 3)
    for where in ({"workers": 1}, {"workers": 2}, {"scheduler": cluster.scheduler_address}):
        assert dask_tasks.map_calls(operator.add, calls, progress=False, **where) == [3, 7, 11]
    with pytest.raises(BeltarmError, match="--workers must be at least 1"):
        dask_tasks.map_calls(operator.add, calls, workers=0)


def test_plants_and_variants_are_checked(tmp_path):
    assert parse_plants("nominal,kmu0.8,payload1.2") == [("nominal", None, None), ("kmu0.8", "K_mu", 0.8),
                                                        ("payload1.2", "payload", 1.2)]
    for bad in ("kmu", "nominal1", "stiff0.8", "kmu0.8,kmu0.8", "payload0"):
        with pytest.raises(BeltarmError):
            parse_plants(bad)
    for text in ("{}", "[]", "[1]", '[{"no_such_weight": 1}]', "not json"):
        path = tmp_path / "v.json"
        path.write_text(text)
        with pytest.raises(BeltarmError):
            parse_variants(path)
    assert parse_variants(None) == [{}]
