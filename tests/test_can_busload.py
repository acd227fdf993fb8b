"""Bus-load arithmetic, the start check, and `beltarmd check`."""
from __future__ import annotations

import json

import pytest
import yaml

from beltarmd.daemon import check
from beltarmd.description.config import load_config
from beltarmd.io.can.busload import BusLoadError, bus_loads, check_bus_load, frame_bits
from beltarmd.io.can.motors import MotorBus


def test_frame_bits_by_the_frame_layout():
    # SOF 1, id 11, RTR/IDE/r0 3, DLC 4, data 64, CRC 15 + 1, ACK 2, EOF 7, IFS 3 = 111
    assert frame_bits(8, worst_case=False) == 111
    assert frame_bits(8, worst_case=True) == 111 + (34 + 64 - 1) // 4 == 135
    assert frame_bits(0, worst_case=False) == 47 and frame_bits(0) == 55
    with pytest.raises(ValueError):
        frame_bits(9)


def test_default_layout_loads(config):
    loads = {b.name: b for b in bus_loads(config)}
    assert set(loads) == {"can0", "can1"}
    for b in loads.values():
        assert b.frames_per_tick == 4           # two motors, command + reply each
        assert b.load_nominal == pytest.approx(4 * 111 * 1000 / 1e6)   # 44.4 %
        assert b.load == pytest.approx(4 * 135 * 1000 / 1e6)           # 54.0 %
    assert check_bus_load(config) == []


def _one_bus(data):
    for m in data["motors"]:
        m["bus"] = "can0"


def test_one_bus_layout_is_refused(write_config):
    cfg = load_config(write_config(_one_bus))
    b = {b.name: b for b in bus_loads(cfg)}["can0"]
    assert b.frames_per_tick == 8
    assert b.load_nominal == pytest.approx(0.888) and b.load == pytest.approx(1.08)
    with pytest.raises(BusLoadError) as err:
        check_bus_load(cfg)
    text = str(err.value)
    assert "can0" in text and "89-108 %" in text and "another bus" in text and "CAN FD" in text
    with pytest.raises(BusLoadError):
        MotorBus(cfg, buses={})      # refused before any bus is touched
    assert check_bus_load(cfg, rate_hz=500) == []   # 54 % at 500 Hz: the lower-rate remedy works


def test_three_motors_on_one_bus_warn(write_config):
    def edit(data):
        data["motors"][2]["bus"] = "can0"
    cfg = load_config(write_config(edit))
    warnings = check_bus_load(cfg)
    assert len(warnings) == 1 and "can0" in warnings[0] and "81 %" in warnings[0]


def test_check_json_default(capsys):
    assert check.main(["--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["ok"] is True and report["errors"] == []
    assert [(b["name"], b["bitrate"], b["frames_per_tick"]) for b in report["buses"]] == \
        [("can0", 1_000_000, 4), ("can1", 1_000_000, 4)]
    assert [b["load"] for b in report["buses"]] == pytest.approx([0.54, 0.54])


def test_check_refuses_one_bus(write_config, capsys):
    path = write_config(_one_bus)
    assert check.main(["--config", str(path), "--json"]) == 1
    captured = capsys.readouterr()
    report = json.loads(captured.out.strip().splitlines()[-1])
    assert report["ok"] is False and "can0" in report["errors"][0]
    assert report["buses"][0]["load"] == pytest.approx(1.08)
    assert check.main(["--config", str(path)]) == 1
    captured = capsys.readouterr()
    assert "refused" in captured.out and "error: bus 'can0'" in captured.err


def test_check_refuses_a_position_range_the_motors_leave(write_config, capsys):
    def edit(data):
        for m in data["motors"]:
            m["type"] = "ak80-6-v2"       # +-12.5 rad; motor 1 turns 6 theta_1, up to 19.8 rad
    assert check.main(["--config", str(write_config(edit)), "--json"]) == 1
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert any("motor m1" in e and "19.8" in e for e in report["errors"])


def test_check_bad_config_exit_2(write_config, capsys):
    def edit(data):
        data["can"] = {"load_max_fraction": "lots"}
    assert check.main(["--config", str(write_config(edit))]) == 2
    assert "can.load_max_fraction" in capsys.readouterr().err


def test_print_config_is_the_effective_config(config, capsys):
    assert check.main(["--print-config"]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    assert printed == yaml.safe_load(check.effective_config_yaml(config))   # tests/test_cli_unix.py reloads it
    assert printed["sim"]["faults"]["drop_fraction"] == 0.0 and printed["can"]["reply_can_id"] == 0


def test_check_refuses_sim_faults_on_an_unknown_bus(write_config, capsys):
    def edit(data):
        data["sim"]["faults"]["bus_off"] = ["can9"]
    assert check.main(["--config", str(write_config(edit)), "--json"]) == 1
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert any("can9" in e for e in report["errors"])
