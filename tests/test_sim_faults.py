"""The compiled simulated arm in lock-step: firmware behaviour, plant time, truth on zenoh, and every fault hook."""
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


def _plant_went_on(rig) -> bool:
    """Every frame sent reached its motor at its end on the wire, none behind the plant."""
    c = rig.counters
    return c["commands"] + c["special"] + c["bus_off_discarded"] == 4 * rig.ticks and c["late_commands"] == 0


def test_firmware_enable_disable_and_zero(config):
    rig = Rig(config)
    try:
        quantum = rig.mb.codecs[0].t.quantum
        t_ff = np.array([0.5, -0.5, 0.25, -0.25])
        state = rig.tick(t=t_ff)                       # not enabled: no torque, whatever the command
        assert state.fresh.all() and np.abs(state.torque).max() < quantum
        rig.enable()
        state = rig.tick(t=t_ff)                       # enabled: the motors apply and report t_ff
        np.testing.assert_allclose(state.torque, t_ff, atol=quantum)
        rig.tick(t=t_ff)
        np.testing.assert_allclose(rig.truth()["motor_torque"], t_ff, atol=quantum)   # the plant got it
        rig.exchange(rig.mb.disable)
        assert np.abs(rig.tick(t=t_ff).torque).max() < quantum
        for _ in range(20):
            rig.tick()
        rig.read_truth()
        state = rig.exchange(rig.mb.set_zero)          # the firmware packs its reply first: the old reading
        assert state.fresh.all()
        records = rig.read_truth()                     # the plant at each motor's sample: the encoder's angle
        sampled = np.array([records[records[:, 26] == i][-1, 13 + i] for i in range(4)])
        assert np.abs(state.position - sampled).max() < rig.mb.codecs[0].p.quantum
        state = rig.tick()
        assert np.abs(state.position).max() <= rig.mb.codecs[0].p.quantum + 2e-3 * np.abs(state.velocity).max()
    finally:
        rig.close()


def test_plant_time_waits_for_the_first_command_then_follows_the_idle_bus(config):
    from beltarmd.sim.host import IDLE_HORIZON_S
    rig = Rig(config)
    try:
        rig.idle(0.05)
        assert not rig.host.plant_clock()["started"] and rig.counters["segments"] == 0   # no command: no plant time
        rig.exchange(rig.mb.enable)                    # special frames do not start it either
        assert not rig.host.plant_clock()["started"]
        rig.tick()
        clock = rig.host.plant_clock()
        assert clock["started"] and rig.counters["idle_steps"] == 0
        rig.idle(0.1)                                  # the controller went quiet: the plant follows the clock
        grid = 1.0 / config.control.rate_hz
        behind = rig.host.plant_clock()["time"]
        expected = np.floor((rig.now_s - IDLE_HORIZON_S - clock["start_monotonic_s"]) / grid + 1e-9) * grid
        assert behind == pytest.approx(expected, abs=1e-9) and behind > 0.09
        idle = rig.counters["idle_steps"]
        assert idle >= 1 and rig.records[-1, 26] == -1   # its truth: no motor sampled
        for _ in range(50):                            # lock-step ticks: the commands lead, nothing idles
            rig.tick()
        assert rig.counters["idle_steps"] == idle and _plant_went_on(rig)
    finally:
        rig.close()


def test_drop_fraction(held):
    rig, hold = held
    rig.set_faults({"drop_fraction": 0.2})
    for _ in range(100):
        rig.tick(*hold, deadline_s=0.01)
    dropped, stats = rig.counters["dropped"], rig.mb.stats
    assert 40 <= dropped <= 130                        # 20 % of 400 replies (+-4.5 sigma)
    assert stats.missing.sum() == dropped and stats.late.sum() == 0   # lock-step: every dropped reply is missing
    assert _plant_went_on(rig)                         # a dropped reply does not stop the plant


def test_delayed_replies_arrive_late(held):
    rig, hold = held
    rig.period_s = 0.030                               # ticks of 30 ms, the replies' deadline 2 ms on the wire
    rig.set_faults({"delay_s": 0.010})                 # after the deadline, within the period
    fresh = []
    for _ in range(10):
        fresh.append(rig.exchange(lambda: rig.mb.send_commands(*hold), deadline_s=0.002,
                                  lead=0.002 / rig.period_s).fresh.any())
        rig.host.set_clock(rig.now_s - 1e-6)          # the rest of the period: the delayed replies come
    assert sum(fresh) == 0
    rig.set_faults({"delay_s": 0.0})
    assert rig.tick(*hold).fresh.all()
    assert rig.mb.stats.late.sum() == 40 and rig.counters["delayed"] == 40   # after their deadline: not used


def test_silent_motor(held):
    rig, hold = held
    rig.set_faults({"silent_motors": [2]})
    missing = rig.mb.stats.missing.copy()
    assert rig.mb._selectable                          # unixcan nodes: MotorBus waits on their descriptors
    for _ in range(10):
        start = time.monotonic()
        state = rig.tick(*hold, deadline_s=0.02)
        assert state.fresh.tolist() == [True, True, False, True] and time.monotonic() - start >= 0.02
    missing = rig.mb.stats.missing - missing
    assert missing[2] == 10 and rig.counters["silenced"] == 10
    assert missing[[0, 1, 3]].max() == 0               # the others answer
    assert _plant_went_on(rig)                         # it still obeys its commands: the plant goes on


def test_corrupted_replies_are_rejected(held):
    rig, hold = held
    rig.set_faults({"corrupt_fraction": 1.0})
    # the plausibility bound is v_max times the time since the last good reply (200 rad/s x 10 ms = 2 rad <
    # the half-range jump)
    for _ in range(10):
        rig.tick(*hold, deadline_s=0.002)
    s = rig.mb.stats
    assert rig.counters["corrupted"] == 40
    assert sum(s.rejected_length.values()) == 20      # truncated ...
    assert s.rejected_implausible.sum() == 20          # ... or a position jump no motor can make
    rig.set_faults({"corrupt_fraction": 0.0})
    assert rig.tick(*hold).fresh.all()


def test_out_of_range_replies_are_rejected(held):
    rig, hold = held
    rig.set_faults({"out_of_range_fraction": 1.0})
    for _ in range(5):
        rig.tick(*hold, deadline_s=0.02)
    assert rig.mb.stats.rejected_range.tolist() == [5, 5, 5, 5]
    assert rig.mb.stats.missing.sum() == 20 and rig.counters["out_of_range"] == 20


def test_unknown_ids_are_ignored(held):
    rig, hold = held
    rig.set_faults({"unknown_id_fraction": 1.0})
    for _ in range(5):
        rig.tick(*hold, deadline_s=0.02)
    assert rig.mb.stats.unknown_id == {"can0": 10, "can1": 10}
    assert rig.mb.stats.missing.sum() == 20


def test_bus_off(held):
    rig, hold = held
    rig.set_faults({"bus_off": ["can1"]})
    missing = rig.mb.stats.missing.copy()
    for _ in range(5):
        rig.tick(*hold, deadline_s=0.002)
    missing = rig.mb.stats.missing - missing
    assert missing[2] == missing[3] == 5 and missing[:2].max() == 0
    assert rig.bus_state() == {"can0": "ok", "can1": "bus-off"}
    assert rig.mb.stats.bus_off == {"can0": 0, "can1": 1} and rig.mb.stats.error_frames["can1"] == 1
    assert rig.counters["bus_off_discarded"] == 10
    assert _plant_went_on(rig)                         # lock-step goes on with the bus that is up
    rig.set_faults({"bus_off": []})
    assert rig.tick(*hold).fresh.all() and rig.bus_state() == {"can0": "ok", "can1": "ok"}


def test_blocked_joint(config):
    rig = Rig(config, POSE)                            # motors off: the arm falls ...
    try:
        rig.set_faults({"blocked_joint": 1})           # ... except joint 2, held by the plant
        for _ in range(200):
            rig.tick()
        truth = rig.truth()
        assert truth["time"] > 0.19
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

    from beltarmd.io.zenoh_interface import session_config
    from beltarmd.sim import decode_truth, truth_key
    from beltarmd.sim.truth import decode_truths

    rig, hold = held
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    publisher = zenoh.open(session_config(config.zenoh, mode="peer", listen=[endpoint], connect=[]))
    client = zenoh.open(session_config(config.zenoh, mode="peer", listen=[], connect=[endpoint]))
    try:
        key = rig.host.publish_truth(publisher)
        assert key == truth_key(config.arm_id) == f"beltarm/{config.arm_id}/sim/truth"
        faults_key = rig.host.serve_faults(publisher)
        received = []
        sub = client.declare_subscriber(key, lambda sample: received.append(sample.payload.to_bytes()))
        time.sleep(0.3)
        for _ in range(50):
            rig.tick(*hold)
        time.sleep(0.3)
        truth = decode_truths(received)                # batches of records, every encoder sample once
        assert len(truth["time"]) == 200 and (truth["motor"] >= 0).all()
        assert np.all(np.diff(truth["time"]) >= 0) and np.all(np.diff(truth["monotonic_s"]) >= 0)
        assert decode_truth(received[-1])["time"] == truth["time"][-1]
        np.testing.assert_allclose(truth["joint_angle"][-1], POSE, atol=2e-3)
        replies = list(client.get(faults_key, payload=json.dumps({"silent_motors": [3]})))
        assert json.loads(replies[0].ok.payload.to_string())["silent_motors"] == [3]
        assert rig.faults.silent_motors == {3}
        replies = list(client.get(faults_key, payload=json.dumps({"drop_fraction": 7})))
        assert "fraction" in replies[0].err.payload.to_string()
        sub.undeclare()
    finally:
        rig.host.stop()
        client.close()
        publisher.close()


def test_cli_runs_and_reports(config, capsys):
    code = beltarm.main(["sim", "--seconds", "0.2", "--json", "--channels", "cli-a", "cli-b", "--drop", "0.1"])
    assert code == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # nothing sent: the plant never started, no frame reached a motor
    assert out["time"] == 0.0 and out["counters"]["frames"] == 0 and out["counters"]["segments"] == 0
    assert out["faults"]["drop_fraction"] == 0.1 and out["wall_s"] >= 0.2 and out["busy_s"] >= 0.0
    assert beltarm.main(["sim", "--seconds", "0.1", "--silent", "7"]) == 2
    assert "silent_motors" in capsys.readouterr().err
    assert beltarm.main(["sim", "--channels", "only-one"]) == 2
