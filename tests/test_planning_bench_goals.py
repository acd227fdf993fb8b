"""tools/bench_goals.py's summaries: no NaN in the JSON, moves without a plan counted and named, each
figure over the moves that produced it with their count."""
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

import bench_goals  # noqa: E402

NAN = float("nan")


def _row(pair, profile, state="reached", fallback=False, duration=1.0, loss=10.0, plan_ms=40.0, reason=None):
    return {"pair": pair, "profile": profile, "fallback": fallback, "duration_s": duration, "plan_ms": plan_ms,
            "rms_mrad": 1.0, "loss_J": loss, "peak_W": 50.0, "residual_mrad": 0.1, "max_motor_torque_Nm": 4.0,
            "state": state, "reason": reason, "loss_in_cost": True, "planner_ms": plan_ms, "used": profile,
            "loss_floor_J": 1.0}


def _rows():
    smooth = [_row(i, "smooth", duration=1.0, loss=10.0) for i in range(4)]
    energy = [_row(0, "energy", loss=6.0), _row(1, "energy", loss=5.0),
              _row(2, "energy", fallback=True, reason="budget"), _row(3, "energy", loss=7.0)]
    time_ = [_row(0, "time", duration=0.4), _row(1, "time", duration=0.5),
             _row(2, "time", state="refused", duration=NAN, loss=NAN, plan_ms=NAN, reason="no plan"),
             _row(3, "time", duration=0.6)]
    return {"smooth": smooth, "energy": energy, "time": time_}


def test_summary_counts_and_names_the_moves_without_a_plan():
    s = bench_goals.summarise(_rows(), 4)["profiles"]
    t = s["time"]
    assert t["duration_ratio_median"] == 0.5 and t["duration_ratio_median_n"] == 3
    assert t["failed"] == 1 and t["not_planned"] == [{"pair": 2, "state": "refused", "used": "time", "reason": "no plan"}]
    assert t["plan_ms_p50_n"] == 3
    e = s["energy"]
    assert e["fallbacks"] == 1 and e["fallback_fraction"] == 0.25
    assert e["loss_ratio_median"] == 0.6 and e["loss_ratio_median_n"] == 3
    assert [x["pair"] for x in e["not_planned"]] == [2]


def test_json_is_strict_even_when_no_move_produced_a_figure():
    rows = _rows()
    for r in rows["time"]:
        r.update(state="refused", duration_s=NAN, plan_ms=NAN)
    summary = bench_goals.summarise(rows, 4)
    summary["plan_only"] = bench_goals.summarise_plans(rows)
    text = bench_goals.dumps({"summary": summary, "rows": rows})
    assert "NaN" not in text and "Infinity" not in text
    back = json.loads(text)
    assert back["summary"]["profiles"]["time"]["duration_ratio_median"] is None
    assert back["summary"]["profiles"]["time"]["duration_ratio_median_n"] == 0
    assert back["rows"]["time"][0]["duration_s"] is None


def test_stat():
    assert bench_goals.stat([1.0, NAN, 3.0]) == {"value": 2.0, "n": 2}
    assert bench_goals.stat([NAN, None]) == {"value": None, "n": 0}
    assert math.isclose(bench_goals.stat(list(range(101)), "p")["value"], 95.0)


def test_cycles_summary():
    rows = _rows()
    cycles = [_row(0, "energy", loss=5.0), _row(0, "energy", state="refused", plan_ms=NAN, loss=NAN)]
    c = bench_goals.summarise_cycles(cycles, rows, 1)
    assert c["loss_ratio_median"] == 0.5 and c["loss_ratio_median_n"] == 1 and c["failed"] == 1
    assert "NaN" not in bench_goals.dumps(c)
