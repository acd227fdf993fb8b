"""Bring-up: ``beltarmd probe`` and ``beltarmd calibrate`` against the compiled simulated arm with unknown encoder
offsets and a motor mounted the other way round; the calibration file the daemon needs to enable them."""
from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import yaml

from beltarmd.control.operating_modes import Mode
from beltarmd.daemon import bringup
from beltarmd.daemon.check import check_config
from beltarmd.description.calibration import calibration_needed, read_calibration
from beltarmd.description.config import load_config
from beltarmd.io.can.motors import MotorBus
from beltarmd.io.can.unixcan import UnixCanBus
from beltarmd.model.arm import load_arm
from beltarmd.sim.firmware import encoder_offsets
from beltarmd.sim.host import SimHost
from sim_support import LockStep

REPO = Path(__file__).resolve().parents[1]
SEED = 7
FLIPPED = 2                       # m3 mounted the other way round


@pytest.fixture
def make_config(tmp_path):
    """make_config(name, edit) -> a loaded copy of the default config with unknown encoder offsets (SEED),
    motor FLIPPED reversed in the simulator and calibration.file = cal.yaml beside it, after edit(data)."""
    (tmp_path / "beltarm.urdf").write_text((REPO / "config" / "beltarm.urdf").read_text())

    def make(name="beltarm.yaml", edit=None):
        data = yaml.safe_load((REPO / "config" / "beltarm.yaml").read_text())
        data["control"]["trajectory_dir"] = str(REPO / "config" / "trajectories")
        data["sim"]["encoder_offset_seed"] = SEED
        data["sim"]["flipped_motors"] = [FLIPPED]
        data["calibration"] = {"file": "cal.yaml"}
        if edit:
            edit(data)
        path = tmp_path / name
        path.write_text(yaml.safe_dump(data, sort_keys=False))
        return load_config(path)
    return make


def direction_fixed(data):
    data["motors"][FLIPPED]["direction"] = -1


class InProcess:
    """The simulated arm in real time on its unixcan wires in a private runtime dir, and a bring-up session
    on nodes of them (as the commands use)."""

    def __init__(self, config, bus_config=None):
        self.runtime_dir = tempfile.mkdtemp(prefix="beltarm-bringup-")
        self.sim = SimHost(config, interface="unixcan", runtime_dir=self.runtime_dir).start()
        self.buses = {name: UnixCanBus(bus.channel, bus.bitrate, runtime_dir=self.runtime_dir)
                      for name, bus in config.buses.items()}
        bus_config = bus_config or config              # what the commands believe the motors are
        self.session = bringup.Session(bus_config, bus=MotorBus(bus_config, self.buses, check_load=False,
                                                                encoder_frame=True))

    def close(self):
        self.session.bus.close()
        for b in self.buses.values():
            b.shutdown()
        self.sim.stop()
        shutil.rmtree(self.runtime_dir, ignore_errors=True)


def circular_error(a, b):
    d = (a - b) % (2 * math.pi)
    return min(d, 2 * math.pi - d)


def test_which_arms_need_a_calibration(config, make_config):
    assert calibration_needed(config) is None                      # the default simulated arm: none
    assert read_calibration(config).refusal is None
    assert "sim.encoder_offset_seed" in calibration_needed(make_config())
    socketcan = load_config(REPO / "config" / "beltarm-socketcan.yaml")
    assert "real CAN (socketcan)" in calibration_needed(socketcan)
    assert calibration_needed(load_config(REPO / "config" / "beltarm-vcan.yaml")) is None   # vcan: simulated
    refusal = read_calibration(socketcan).refusal
    assert "calibration.file is not set" in refusal and "beltarmd calibrate" in refusal
    report = check_config(socketcan)                                # beltarmd check says so, still ok
    assert report["ok"] and report["calibration"]["refusal"] == refusal
    assert f"enable will be refused: {refusal}" in report["warnings"]


def test_probe_names_every_motor_with_its_variant_and_a_silent_one(make_config):
    rig = InProcess(make_config())
    try:
        report = bringup.probe(rig.session)
        assert report["ok"], report
        assert [m["name"] for m in report["motors"]] == ["m1", "m2", "m3", "m4"]
        for m, offset in zip(report["motors"], encoder_offsets(SEED, 4)):
            assert m["answers"] and m["reply_bytes"] == 7 and m["variant"] == "bgkatz-7", m
            assert m["voltage_V"] == pytest.approx(24.0, abs=0.2)
            # at theta = 0 the encoder reads its offset, in the power-up turn (-3 pi/2, pi/2]
            assert circular_error(m["position_rad"], offset) < 2e-3, (m, offset)
        assert set(report["buses"]) == {"can0", "can1"}
        assert all(b["state"] == "ok" and b["error_frames"] == 0 for b in report["buses"].values())
        rig.sim.set_faults({"silent_motors": [1]})
        report = bringup.probe(rig.session)
        assert not report["ok"]
        silent = [m for m in report["motors"] if m["reason"] is not None]
        assert [m["name"] for m in silent] == ["m2"] and silent[0]["reason"] == "no reply" and not silent[0]["answers"]
    finally:
        rig.close()


def test_probe_names_the_variant_a_motor_really_sends(make_config):
    six = {"firmware": "bgkatz-6", "P_MAX": 25.0, "V_MAX": 200.0, "KP_MAX": 500.0, "KD_MAX": 5.0,
           "I_MAX": 40.0, "KT": 0.2, "GR": 1.0}
    rig = InProcess(make_config(), bus_config=make_config("six.yaml", lambda d: d.update(motor_types={"beltarm-6nm": six})))
    try:
        report = bringup.probe(rig.session)
    finally:
        rig.close()
    assert not report["ok"]
    for m in report["motors"]:                      # the motors send 7 bytes; the configuration says bgkatz-6
        assert m["answers"] and m["reply_bytes"] == 7 and m["variant"] == "bgkatz-7", m
        assert m["configured_variant"] == "bgkatz-6" and "set motor_types.beltarm-6nm.firmware: bgkatz-7" in m["reason"]
    assert report["buses"]["can0"]["rejected_length"] > 0


def test_calibrate_names_the_flipped_motor_and_writes_nothing(make_config):
    config = make_config()
    rig = InProcess(config)
    try:
        report = bringup.calibrate(rig.session, load_arm(config))
    finally:
        rig.close()
    assert not report["ok"] and report["file"] is None
    assert [m["direction_ok"] for m in report["motors"]] == [True, True, False, True], report
    assert any("motor m3 turns the other way: set motors[2].direction: -1" in e for e in report["errors"]), report
    assert report["consistency"] > 0.9
    assert not config.calibration_file.exists()


def test_calibrate_finds_the_offsets_then_the_daemon_enables_holds_and_reaches_a_goto(make_config):
    config = make_config(edit=direction_fixed)
    rig = InProcess(config)
    try:
        report = bringup.calibrate(rig.session, load_arm(config))
    finally:
        rig.close()
    assert report["ok"] and report["file"] == str(config.calibration_file), report
    assert all(m["direction_ok"] for m in report["motors"])
    quantum = 50.0 / 65535                                     # P_MAX 25: the position's 16-bit quantum
    for m, true in zip(report["motors"], encoder_offsets(SEED, 4)):
        assert circular_error(m["single_turn_offset_rad"], true) < 2 * quantum, (m, true)
    calibration = read_calibration(config)
    assert calibration.refusal is None
    np.testing.assert_allclose(calibration.offset_rad, [m["offset_rad"] for m in report["motors"]])

    rig = LockStep(config)                                     # a fresh power-up at the reference pose
    try:
        assert rig.bus.calibration_refusal is None
        rig.ticks(20)
        np.testing.assert_allclose(rig.loop.estimate.joint_angle, 0.0, atol=5e-3)   # the offsets applied
        reply = rig.ask("enable")
        assert reply["ok"] and reply["mode"] == "HOLD", reply
        rig.ticks(300)
        assert rig.controller.mode is Mode.HOLD, rig.controller.mode_machine.faults
        np.testing.assert_allclose(rig.sim.truth()["joint_angle"], 0.0, atol=0.02)
        goal = [0.3, -0.2, 0.3, 0.4]
        reply = rig.ask("goto", {"joint_angle": goal, "received_s": 0.0})
        assert reply["ok"], reply
        for _ in range(40):                                      # the move (~1 s) and its settling
            rig.ticks(100)
            if rig.controller.mode is Mode.HOLD:
                break
        assert rig.controller.mode is Mode.HOLD, (rig.controller.mode, rig.controller.mode_machine.faults)
        np.testing.assert_allclose(rig.sim.truth()["joint_angle"], goal, atol=0.02)
    finally:
        rig.close()


def test_enable_refused_without_a_matching_calibration(make_config, tmp_path):
    def calibration(file):                          # (refused after 100 ticks of waiting, not enable_wait_s's 2 s)
        return lambda d: (d.update(calibration={"file": file}), d["safety"].update(enable_wait_s=0.1))
    for config, why in ((make_config("nofile.yaml", calibration(None)), "calibration.file is not set"),
                        (make_config("missing.yaml", calibration("none.yaml")), "cannot be read")):
        rig = LockStep(config)
        try:
            assert why in rig.bus.calibration_refusal and "beltarmd calibrate" in rig.bus.calibration_refusal
            rig.ticks(60)
            reply = rig.ask("enable")
            assert not reply["ok"] and "motor m1: not calibrated" in reply["reason"], reply
            assert "beltarmd calibrate" in reply["reason"]
            assert rig.controller.mode is Mode.DISABLED
            assert not any(h["trusted"] for h in [m.as_dict() for m in rig.bus.health(10).motors])
        finally:
            rig.close()
    # a file of another configuration (here: another encoder seed, another arm) is refused too
    (tmp_path / "cal.yaml").write_text(yaml.safe_dump({"beltarmd_calibration": 1, "config_hash": "0" * 64,
                                                       "motors": {f"m{i}": {"offset_rad": 0.0} for i in range(1, 5)}}))
    refusal = read_calibration(make_config("other.yaml")).refusal
    assert "made for another configuration" in refusal and "beltarmd calibrate" in refusal


def test_the_commands_start_the_simulated_arm_and_end_with_one_json_line(make_config):
    config = make_config(edit=direction_fixed)
    run = lambda *args: subprocess.run([sys.executable, "-m", "beltarmd.daemon.main", *args, "--config",  # noqa: E731
                                        str(config.path), "--json"], capture_output=True, text=True, timeout=120)
    probe = run("probe")
    assert probe.returncode == 0, probe.stderr
    report = json.loads(probe.stdout.strip().splitlines()[-1])
    assert [(m["name"], m["bus"], m["can_id"], m["variant"]) for m in report["motors"]] == [
        ("m1", "can0", 1, "bgkatz-7"), ("m2", "can0", 2, "bgkatz-7"), ("m3", "can1", 3, "bgkatz-7"),
        ("m4", "can1", 4, "bgkatz-7")]
    calibrate = run("calibrate")
    assert calibrate.returncode == 0, calibrate.stderr
    report = json.loads(calibrate.stdout.strip().splitlines()[-1])
    assert report["file"] == str(config.calibration_file) and Path(report["file"]).exists()
    assert [m["name"] for m in report["motors"]] == ["m1", "m2", "m3", "m4"]
    assert all(m["direction_ok"] for m in report["motors"])
