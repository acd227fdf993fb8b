"""`beltarm sweep`: the Dask sweep's rows are the serial sweep's, whatever the worker count; a cluster
address without dask.distributed is refused with the reason; bad plants and variants are user errors."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("dask")

from beltarmd.cli.cmd_sweep import parse_plants, parse_variants, sweep  # noqa: E402
from beltarmd.errors import BeltarmError  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
KEYS = {"trajectory", "plant", "variant", "rms_mrad", "final_mrad", "residual_mrad", "max_motor_torque_Nm"}


def beltarm(*args):
    return subprocess.run([sys.executable, "-m", "beltarmd.cli.beltarm", *map(str, args)], capture_output=True,
                          text=True, cwd=REPO)


def plan_row(config_path, trajectory, name, plant, variant, fmu) -> dict:
    """A row from the graph's deterministic parts (the plant FMU built, the belt gains rebuilt): the belt
    plan's figures, the FMU's size."""
    belt = trajectory.meta["belt"]
    return {"trajectory": name, "plant": plant, "variant": variant, "cost": belt["cost"],
            "nominal_rms_error_rad": belt["nominal_rms_error_rad"], "gain_sum": float(abs(trajectory.belt["belt_gain"]).sum()),
            "fmu_bytes": None if fmu is None else Path(fmu).stat().st_size}


def test_the_dask_graph_gives_the_serial_rows():
    """Two worker processes against the synchronous scheduler: the same rows, in the same order."""
    plants, variants = parse_plants("nominal,kmu1.2"), [{}, {"theta_dot": 60.0}]
    parallel = sweep(None, ["fast_actuation_0p5s"], plants, variants, workers=2, row=plan_row)
    serial = sweep(None, ["fast_actuation_0p5s"], plants, variants, workers=1, row=plan_row)
    assert parallel["workers"] == 2 and serial["workers"] == 1
    assert [(r["plant"], r["variant"]) for r in parallel["rows"]] == [
        ("nominal", 0), ("nominal", 1), ("kmu1.2", 0), ("kmu1.2", 1)]
    assert parallel["rows"] == serial["rows"]
    assert parallel["rows"][0]["cost"] != parallel["rows"][1]["cost"]     # the variants do differ
    assert parallel["rows"][2]["fmu_bytes"] > 0


def test_beltarm_sweep_rows_are_the_serial_rows(tmp_path):
    """`beltarm sweep --workers 2 --json`: its rows' keys and figures, equal to the serial sweep's where the
    lock-step co-simulation itself repeats its figures."""
    variants = tmp_path / "variants.json"
    variants.write_text(json.dumps([{}, {"theta_dot": 60.0}]))
    proc = beltarm("sweep", "--trajectory", "fast_actuation_0p5s", "--plants", "nominal,kmu1.2",
                   "--variants", variants, "--workers", 2, "--json", "--quiet")
    assert proc.returncode == 0, proc.stderr
    parallel = json.loads(proc.stdout.strip().splitlines()[-1])
    assert parallel["workers"] == 2 and parallel["wall_s"] > 0
    assert [(r["plant"], r["variant"]) for r in parallel["rows"]] == [
        ("nominal", 0), ("nominal", 1), ("kmu1.2", 0), ("kmu1.2", 1)]
    for row in parallel["rows"]:
        assert KEYS <= row.keys() and row["feedback"] == "belt_lqr", row
        assert row["goal_state"] != "done" or row["rms_mrad"] > 0
    serial = sweep(None, ["fast_actuation_0p5s"], parse_plants("nominal"), [{}], workers=1)["rows"][0]
    again = sweep(None, ["fast_actuation_0p5s"], parse_plants("nominal"), [{}], workers=1)["rows"][0]
    if serial != again:
        pytest.xfail(f"the lock-step co-simulation does not repeat its figures (rms {serial['rms_mrad']} then "
                     f"{again['rms_mrad']} mrad, beltarmd/plant/cosim.py): rows cannot be identical")
    assert parallel["rows"][0] == json.loads(json.dumps(serial))


def test_a_scheduler_address_needs_dask_distributed():
    try:
        import distributed  # noqa: F401
        pytest.skip("dask.distributed is installed here")
    except ImportError:
        pass
    proc = beltarm("sweep", "--scheduler", "tcp://127.0.0.1:8786", "--json")
    assert proc.returncode != 0
    assert "dask.distributed is not installed" in proc.stderr and "--workers" in proc.stderr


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
