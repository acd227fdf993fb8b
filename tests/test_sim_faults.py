"""The simulated motors: firmware behaviour, plant time, truth on zenoh, and every fault hook."""
from __future__ import annotations

import json
import socket
import time

import numpy as np
import pytest

from beltarmd.cli import beltarm
from sim_support import KD, KP, ZEROS, Rig, gravity_hold

POSE = np.array([0.5, 0.6, 0.3, 0.2])


@pytest.fixture
def held(config, arm):
    """A rig holding POSE with motor PD, and the hold commands."""
    rig = Rig(config, POSE)
    mu_des, zeta_ff = gravity_hold(arm, POSE)
    hold = (mu_des, ZEROS, KP, KD, zeta_ff)
    assert rig.enable().fresh.all()
    for _ in range(5):
        assert rig.tick(*hold).fresh.all()
    yield rig, hold
    rig.close()


def test_firmware_enable_disable_and_zero(config):
    rig = Rig(config)
    try:
        t_ff = np.array([0.5, -0.5, 0.25, -0.25])
        state = rig.tick(t=t_ff)                       # not enabled: no torque, whatever the command
        assert state.fresh.all() and np.abs(state.torque).max() < rig.mb.codecs[0].t.quantum
        rig.enable()
        state = rig.tick(t=t_ff)                       # enabled: the motors apply and report t_ff
        np.testing.assert_allclose(state.torque, t_ff, atol=rig.mb.codecs[0].t.quantum)
        assert rig.wait_steps(2) == 2
        np.testing.assert_allclose(rig.sim.truth()["motor_torque"], t_ff, atol=rig.mb.codecs[0].t.quantum)
        rig.mb.disable()
        rig.mb.collect(time.monotonic() + 0.5)
        assert np.abs(rig.tick(t=t_ff).torque).max() < rig.mb.codecs[0].t.quantum
        for _ in range(20):
            rig.tick()
        assert rig.wait_steps() == rig.ticks
        before = rig.sim.truth()["motor_angle"]
        rig.mb.set_zero()
        state = rig.mb.collect(time.monotonic() + 0.5)   # the firmware packs its reply first: the old reading
        assert state.fresh.all()
        np.testing.assert_allclose(rig.sim.truth()["motor_angle"], before)   # zero moves the encoder only
        state = rig.tick()
        assert np.abs(state.position).max() <= rig.mb.codecs[0].p.quantum + 2e-3 * np.abs(state.velocity).max()
    finally:
        rig.close()


def test_plant_time_waits_for_the_controller_then_free_runs(config):
    rig = Rig(config)
    try:
        time.sleep(0.05)
        assert rig.sim.steps == 0                      # no command yet: plant time stands still
        rig.sim.free_run_after_s = 0.02
        rig.tick()
        end = time.monotonic() + 10.0                  # the controller went quiet: real time (waited for, a
        while rig.sim.free_run_steps <= 100 and time.monotonic() < end:   # busy machine steps it later)
            time.sleep(0.02)
        assert rig.sim.free_run_steps > 100 and rig.sim.steps == rig.sim.free_run_steps + 1
        rig.sim.free_run_after_s = 0                   # pure lock-step: nothing moves without commands
        rig.tick()
        time.sleep(0.05)
        steps = rig.sim.steps
        time.sleep(0.1)
        assert rig.sim.steps == steps
    finally:
        rig.close()


def test_drop_fraction(held):
    rig, hold = held
    rig.sim.faults.drop_fraction = 0.2
    for _ in range(100):
        rig.tick(*hold, deadline_s=0.01)
    dropped, stats = rig.sim.counters["dropped"], rig.mb.stats
    assert 40 <= dropped <= 130                        # 20 % of 400 replies (+-4.5 sigma)
    # every dropped reply is a missing one (give or take replies a loaded machine delayed past a deadline)
    slack = stats.late.sum() + stats.duplicate.sum() + 4
    assert abs(stats.missing.sum() - dropped) <= slack
    assert rig.wait_steps() == rig.ticks               # a dropped reply does not stop the plant


def test_delayed_replies_arrive_late(held):
    rig, hold = held
    rig.sim.faults.delay_s = 0.010       # after the 2 ms deadline, within the 30 ms period of this loop
    fresh = []
    for _ in range(10):
        start = time.monotonic()
        fresh.append(rig.tick(*hold, deadline_s=0.002).fresh.any())
        time.sleep(max(0.0, start + 0.030 - time.monotonic()))
    assert sum(fresh) <= 1                             # (one tick of slack for a machine under load)
    assert rig.mb.stats.late.sum() >= 32               # they came after their deadline and were not used
    rig.sim.faults.delay_s = 0.0
    time.sleep(0.01)
    assert rig.tick(*hold).fresh.all()


def test_silent_motor(held):
    rig, hold = held
    rig.sim.faults.silent_motors = {2}
    missing = rig.mb.stats.missing.copy()
    for _ in range(10):
        rig.tick(*hold, deadline_s=0.02)
    missing = rig.mb.stats.missing - missing
    assert missing[2] == 10 and rig.sim.counters["silenced"] == 10
    assert missing[[0, 1, 3]].max() <= 1               # the others answer (one miss of slack under load)
    assert rig.wait_steps() == rig.ticks               # it still obeys its commands: the plant goes on


def test_corrupted_replies_are_rejected(held):
    rig, hold = held
    rig.sim.faults.corrupt_fraction = 1.0
    # ticks of about the loop's period: the plausibility bound is v_max times the time since the last good
    # reply (200 rad/s x 20 ms = 4 rad < the half-range jump); the daemon faults long before it grows further
    for _ in range(10):
        rig.tick(*hold, deadline_s=0.002)
    s = rig.mb.stats
    assert rig.sim.counters["corrupted"] == 40
    assert sum(s.rejected_length.values()) == 20      # truncated ...
    assert s.rejected_implausible.sum() == 20          # ... or a position jump no motor can make
    rig.sim.faults.corrupt_fraction = 0.0
    assert rig.tick(*hold).fresh.all()


def test_out_of_range_replies_are_rejected(held):
    rig, hold = held
    rig.sim.faults.out_of_range_fraction = 1.0
    for _ in range(5):
        rig.tick(*hold, deadline_s=0.02)
    assert rig.mb.stats.rejected_range.tolist() == [5, 5, 5, 5]
    assert rig.mb.stats.missing.sum() >= 20


def test_unknown_ids_are_ignored(held):
    rig, hold = held
    rig.sim.faults.unknown_id_fraction = 1.0
    for _ in range(5):
        rig.tick(*hold, deadline_s=0.02)
    assert rig.mb.stats.unknown_id == {"can0": 10, "can1": 10}
    assert rig.mb.stats.missing.sum() >= 20


def test_bus_off(held):
    rig, hold = held
    rig.sim.faults.bus_off = {"can1"}
    missing = rig.mb.stats.missing.copy()
    for _ in range(5):
        rig.tick(*hold, deadline_s=0.02)
    missing = rig.mb.stats.missing - missing
    assert missing[2] == missing[3] == 5 and missing[:2].max() <= 1
    assert rig.mb.bus_state()["can1"] == "bus-off" and rig.mb.bus_state()["can0"] == "ok"
    assert rig.mb.stats.bus_off == {"can0": 0, "can1": 1} and rig.mb.stats.error_frames["can1"] == 1
    assert rig.wait_steps() == rig.ticks               # lock-step goes on with the buses that are up
    rig.sim.faults.bus_off = set()
    time.sleep(0.06)
    assert rig.tick(*hold).fresh.all() and rig.mb.bus_state() == {"can0": "ok", "can1": "ok"}


def test_blocked_joint(config):
    rig = Rig(config, POSE)                            # motors off: the arm falls ...
    try:
        rig.sim.faults.blocked_joint = 1               # ... except joint 2, held by the plant
        for _ in range(200):
            rig.tick()
        assert rig.wait_steps() == 200
        truth = rig.sim.truth()
        assert abs(truth["joint_angle"][1] - POSE[1]) < 1e-9 and truth["joint_velocity"][1] == 0.0
        assert abs(truth["joint_angle"][0] - POSE[0]) > 0.01
    finally:
        rig.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_truth_and_faults_on_zenoh(config, held):
    import zenoh

    from beltarmd.io.zenoh_link import session_config
    from beltarmd.sim import decode_truth, truth_key

    rig, hold = held
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    publisher = zenoh.open(session_config(config["zenoh"], mode="peer", listen=[endpoint], connect=[]))
    client = zenoh.open(session_config(config["zenoh"], mode="peer", listen=[], connect=[endpoint]))
    try:
        key = rig.sim.publish_truth(publisher)
        assert key == truth_key(config.arm_id) == f"beltarm/{config.arm_id}/sim/truth"
        faults_key = rig.sim.serve_faults(publisher)
        received = []
        sub = client.declare_subscriber(key, lambda sample: received.append(decode_truth(sample.payload)))
        time.sleep(0.3)
        for _ in range(50):
            rig.tick(*hold)
        time.sleep(0.2)
        assert len(received) >= 40
        times = [r["time"] for r in received]
        assert np.all(np.diff(times) > 0)
        np.testing.assert_allclose(received[-1]["joint_angle"], POSE, atol=2e-3)
        replies = list(client.get(faults_key, payload=json.dumps({"silent_motors": [3]})))
        assert json.loads(replies[0].ok.payload.to_string())["silent_motors"] == [3]
        assert rig.sim.faults.silent_motors == {3}
        replies = list(client.get(faults_key, payload=json.dumps({"drop_fraction": 7})))
        assert "fraction" in replies[0].err.payload.to_string()
        sub.undeclare()
    finally:
        rig.sim.stop()
        client.close()
        publisher.close()


def test_cli_runs_and_reports(config, capsys):
    code = beltarm.main(["sim", "--seconds", "0.2", "--json", "--channels", "cli-a", "cli-b", "--drop", "0.1"])
    assert code == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["steps"] == 0 and out["faults"]["drop_fraction"] == 0.1
    assert beltarm.main(["sim", "--seconds", "0.1", "--silent", "7"]) == 2
    assert "silent_motors" in capsys.readouterr().err
    assert beltarm.main(["sim", "--channels", "only-one"]) == 2
