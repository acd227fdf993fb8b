"""Loading the arm description: the default loads; every class of bad input is one clear error."""
from __future__ import annotations

import subprocess
import sys

import pytest

from beltarmd.description.config import load_config
from beltarmd.errors import ConfigError
from conftest import DEFAULT_CONFIG, REPO


def test_default_config_loads(config):
    assert config.arm_id == "arm1"
    assert [m.can_id for m in config.motors] == [1, 2, 3, 4]
    assert config.torque_limits_Nm == [6.0] * 4
    assert config.urdf_path.name == "beltarm.urdf"
    assert len(config.description_hash) == 64


def test_description_hash_ignores_daemon_settings(write_config):
    base = load_config(write_config()).description_hash
    changed_rate = load_config(write_config(lambda d: d["control"].update(rate_hz=500))).description_hash
    changed_payload = load_config(write_config(lambda d: d["robot"].update(payload_kg=0.5))).description_hash
    assert base == changed_rate
    assert base != changed_payload


def _error(path) -> str:
    with pytest.raises(ConfigError) as info:
        load_config(path)
    return str(info.value)


def test_wrong_type_names_key_path_and_line(write_config):
    msg = _error(write_config(lambda d: d["motors"][2].update(can_id="three")))
    assert "motors[2].can_id" in msg and "expected an integer" in msg and "'three'" in msg
    assert ".yaml:" in msg  # file and line


def test_missing_key(write_config):
    msg = _error(write_config(lambda d: d["robot"].pop("urdf")))
    assert "robot.urdf" in msg and "missing key" in msg


def test_unknown_key(write_config):
    msg = _error(write_config(lambda d: d["control"].update(rate_hzz=1000)))
    assert "control.rate_hzz" in msg and "unknown key" in msg


def test_out_of_range_and_cross_checks(write_config):
    assert "torque_limit_Nm" in _error(write_config(lambda d: d["motors"][0].update(torque_limit_Nm=-1)))
    assert "unknown bus" in _error(write_config(lambda d: d["motors"][0].update(bus="can7")))
    assert "already used" in _error(write_config(lambda d: d["motors"][1].update(can_id=1)))
    assert "unknown motor type" in _error(write_config(lambda d: d["motors"][1].update(type="nema17")))
    assert "multicast" in _error(write_config(lambda d: d["zenoh"].update(multicast_scouting=True)))
    assert "joint_upper_rad[1]" in _error(write_config(
        lambda d: d["control"].update(joint_upper_rad=[1, -3, 1, 1])))


def test_invalid_yaml_reports_line(write_config):
    msg = _error(write_config(raw_text="arm_id: arm1\nrobot: [unclosed\n"))
    assert "not valid YAML" in msg and ".yaml:" in msg


def test_urdf_without_four_revolute_joints(write_config):
    text = (REPO / "config" / "beltarm.urdf").read_text()
    three = text.replace('<joint name="joint_4" type="revolute">', '<joint name="joint_4" type="fixed">')
    msg = _error(write_config(urdf_text=three))
    assert "expected 4 revolute joints" in msg and "beltarm.urdf" in msg
    prismatic = text.replace('<joint name="joint_2" type="revolute">', '<joint name="joint_2" type="prismatic">')
    msg = _error(write_config(urdf_text=prismatic))
    assert "joint_2" in msg and "prismatic" in msg and "beltarm.urdf:" in msg


def test_broken_urdf_xml(write_config):
    msg = _error(write_config(urdf_text="<robot><link name='a'></robot>"))
    assert "not valid XML" in msg


def test_singular_structure_matrix(write_config):
    # motors 3 and 4 both drive bevel input 11: joint 4 can no longer be moved independently
    def edit(d):
        for belt in d["transmission"]["belts"]:
            if belt["wheels"] == [10, 12]:
                belt["wheels"] = [10, 11]
    msg = _error(write_config(edit))
    assert "transmission" in msg and ("singular" in msg or "undetermined" in msg)


def test_unknown_body_in_routing(write_config):
    def edit(d):
        d["transmission"]["belts"][0]["carrier"] = 99
    msg = _error(write_config(edit))
    assert "transmission.belts[0]" in msg and "unknown body 99" in msg


def test_cli_reports_user_error_without_traceback(write_config):
    path = write_config(lambda d: d["buses"]["can0"].update(bitrate="fast"))
    proc = subprocess.run([sys.executable, "-m", "beltarmd.cli.beltarm", "transmission", "--config", str(path)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.startswith("error: ") and "buses.can0.bitrate" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_missing_file():
    msg = _error(REPO / "config" / "does-not-exist.yaml")
    assert "cannot read" in msg


def test_extends_overrides_a_base_config(tmp_path):
    child = tmp_path / "vcan.yaml"
    child.write_text(f"extends: {DEFAULT_CONFIG}\n"
                     "buses:\n  can0: {interface: socketcan, channel: vcan0, bitrate: 1000000}\n"
                     "  can1: {interface: socketcan, channel: vcan1, bitrate: 1000000}\n"
                     "control: {rate_hz: 250}\n")
    base, cfg = load_config(DEFAULT_CONFIG), load_config(child)
    assert cfg.buses["can0"].channel == "vcan0" and cfg.control.rate_hz == 250
    assert cfg.control.hold_kp_Nm_rad == base.control.hold_kp_Nm_rad  # mappings merge
    assert cfg.urdf_path == base.urdf_path  # paths stay relative to the file that names them
    assert cfg.description_hash == base.description_hash
    child.write_text(f"extends: {DEFAULT_CONFIG}\ncontrol: {{rate_hz: fast}}\n")
    msg = _error(child)
    assert "vcan.yaml:2" in msg and "control.rate_hz" in msg


def test_extends_cycle_is_an_error(tmp_path):
    (tmp_path / "a.yaml").write_text("extends: b.yaml\n")
    (tmp_path / "b.yaml").write_text("extends: a.yaml\n")
    assert "cycle" in _error(tmp_path / "a.yaml")
