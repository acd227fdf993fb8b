"""The ``unixcan`` python-can interface: a CAN wire shared by processes, emulated at the bitrate.

Timing is judged in emulated wire time (the frames' stamps), never against the machine's speed."""
import os
import random
import select
import subprocess
import sys
import time

import can
import numpy as np
import pytest

from beltarmd.io.can.busload import CRC15_POLYNOMIAL, _crc15, frame_bits, stuff_bits, stuffed_frame_bits
from beltarmd.io.can.motors import CAN_ERR_BUSOFF, MotorBus
from beltarmd.io.can.unixcan import CAN_ERR_ACK, ENV_DIR
from beltarmd.sim.host import Wire


@pytest.fixture
def can_dir(tmp_path, monkeypatch):
    d = tmp_path / "can"
    monkeypatch.setenv(ENV_DIR, str(d))
    return d


def frame(can_id, data=b"\x00" * 8):
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def recv_all(bus, n, timeout_s=5.0):
    out, end = [], time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < end:
        m = bus.recv(0.05)
        if m is not None:
            out.append(m)
    return out


def test_stuff_bits_as_a_transmitter_inserts_them():
    def brute(bits):
        out, run, last = 0, 0, None
        for b in bits:
            run = run + 1 if b == last else 1
            last = b
            if run == 5:                          # a stuff bit of the other level, which starts the next run
                out += 1
                last, run = ("1" if b == "0" else "0"), 1
        return out
    rng = random.Random(1)
    for _ in range(3000):
        bits = "".join(rng.choice("0001111") for _ in range(rng.randint(1, 120)))
        assert stuff_bits(bits) == brute(bits), bits
    for _ in range(300):
        data = bytes(rng.randrange(256) for _ in range(rng.randint(0, 8)))
        n = stuffed_frame_bits(rng.randrange(0x800), data)
        assert frame_bits(len(data), False) <= n <= frame_bits(len(data), True)
    # all-zero payload: long runs, many stuff bits; the same content, the same length
    assert stuffed_frame_bits(0, bytes(8)) > stuffed_frame_bits(0x555, bytes([0x55] * 8))


def _crc15_bitwise(value: int, n_bits: int) -> int:
    """CAN's CRC-15 as the specification gives it: one bit at a time, most significant first."""
    crc = 0
    for i in range(n_bits - 1, -1, -1):
        top = ((value >> i) ^ (crc >> 14)) & 1
        crc = (crc << 1) & 0x7FFF
        if top:
            crc ^= CRC15_POLYNOMIAL
    return crc


def test_the_crc_a_byte_at_a_time_is_the_bit_by_bit_one():
    rng = random.Random(2)
    for _ in range(3000):
        n = rng.randint(1, 100)                   # a frame's SOF..data: 19 + 8 * dlc bits, never whole bytes
        value = rng.getrandbits(n)
        assert _crc15(value, n) == _crc15_bitwise(value, n), (value, n)


def test_a_python_can_bus_by_its_interface_name(can_dir):
    with Wire("can0", 1_000_000):
        a = can.Bus(interface="unixcan", channel="can0", bitrate=1_000_000)
        b = can.Bus(interface="unixcan", channel="can0", bitrate=1_000_000)
        try:
            a.send(frame(0x12, b"\x01\x02\x03"))
            got = recv_all(b, 1)
            assert len(got) == 1 and got[0].arbitration_id == 0x12 and bytes(got[0].data) == b"\x01\x02\x03"
            assert got[0].dlc == 3 and not got[0].is_extended_id and got[0].channel == "can0"
            assert a.recv(0.05) is None                        # a node does not hear its own frames
            b.send(can.Message(arbitration_id=0x1ABCDE, data=b"\xff", is_extended_id=True))
            back = recv_all(a, 1)[0]
            assert back.is_extended_id and back.arbitration_id == 0x1ABCDE
            assert abs(back.timestamp - time.time()) < 5.0     # python-can's convention: time.time()
        finally:
            a.shutdown()
            b.shutdown()


def test_two_channels_are_two_buses(can_dir):
    with Wire("can0", 1_000_000), Wire("can1", 500_000):
        a0, b0 = (can.Bus(interface="unixcan", channel="can0") for _ in range(2))
        a1, b1 = (can.Bus(interface="unixcan", channel="can1") for _ in range(2))
        try:
            a0.send(frame(1))
            a1.send(frame(2))
            assert [m.arbitration_id for m in recv_all(b0, 1)] == [1]
            assert [m.arbitration_id for m in recv_all(b1, 1)] == [2]
            assert b0.recv(0.05) is None and b1.recv(0.05) is None
        finally:
            for bus in (a0, b0, a1, b1):
                bus.shutdown()


def test_frames_are_serialised_at_the_bitrate_and_arbitrated_by_id(can_dir):
    """At 20 kbit/s a frame takes ~6 ms: the first one sent occupies the wire while the others (from two
    nodes) wait; they then follow lowest id first, back to back, each for its stuffed length / bitrate."""
    bitrate = 20_000
    with Wire("can0", bitrate) as wire:
        a, b, rx = (can.Bus(interface="unixcan", channel="can0", bitrate=bitrate) for _ in range(3))
        try:
            payloads = {0x300: bytes(8), 0x200: bytes([0x55] * 8), 0x100: bytes(range(8)), 0x050: b"\xaa\x0f"}
            t_sent = time.monotonic()
            a.send(frame(0x300, payloads[0x300]))
            a.send(frame(0x200, payloads[0x200]))
            a.send(frame(0x100, payloads[0x100]))
            b.send(frame(0x050, payloads[0x050]))
            got = recv_all(rx, 4)
            assert [m.arbitration_id for m in got] == [0x300, 0x050, 0x100, 0x200]
            ends = np.array([m.timestamp for m in got])
            durations = np.array([stuffed_frame_bits(m.arbitration_id, payloads[m.arbitration_id]) / bitrate
                                  for m in got])
            np.testing.assert_allclose(np.diff(ends), durations[1:], atol=1e-6)   # no gap, no overlap
            offset = time.time() - time.monotonic()
            assert ends[0] - offset >= t_sent + durations[0] - 1e-6               # not before its bits passed
            assert wire.stats["frames"] == 4 and wire.stats["busy_s"] == pytest.approx(durations.sum())
        finally:
            for bus in (a, b, rx):
                bus.shutdown()


def _remote_receiver(can_dir, n):
    """A node in another process (not on the wire: it gets frames at their end): prints, per frame, its
    stamp and when it arrived (both CLOCK_MONOTONIC)."""
    code = (
        "import time, can\n"
        "bus = can.Bus(interface='unixcan', channel='can0', on_wire=False)\n"
        "print('up', flush=True)\n"
        f"for _ in range({n}):\n"
        "    m = bus.recv(10.0)\n"
        "    arrived = time.monotonic()\n"
        "    print(m.arbitration_id, m.timestamp - (time.time() - time.monotonic()), arrived, flush=True)\n"
        "bus.shutdown()\n")
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                            env={**os.environ, ENV_DIR: str(can_dir)})


def test_another_process_gets_each_frame_at_its_end_plus_the_adapter_latency(can_dir):
    latency = 0.003
    with Wire("can0", 100_000, adapter_latency_s=latency):
        proc = _remote_receiver(can_dir, 3)
        try:
            assert proc.stdout.readline().strip() == "up"
            local = can.Bus(interface="unixcan", channel="can0")      # on the wire (this process hosts it)
            time.sleep(0.1)
            sent = []
            for can_id in (7, 8, 9):
                sent.append(time.monotonic())
                local.send(frame(can_id))
            rows = [proc.stdout.readline().split() for _ in range(3)]
            assert [int(r[0]) for r in rows] == [7, 8, 9]
            for (_, stamp, arrived), t in zip(rows, sent):
                stamp, arrived = float(stamp), float(arrived)
                assert stamp >= t + latency + frame_bits(8, False) / 100_000 - 1e-6
                assert arrived >= stamp - 1e-6                       # never before the frame's end
            local.shutdown()
        finally:
            proc.wait(10)


def test_error_frames_reach_the_other_nodes_and_bus_off_is_seen_by_motorbus(can_dir, config):
    with Wire("can0", 1_000_000), Wire("can1", 1_000_000):
        daemon_side = {name: can.Bus(interface="unixcan", channel=name, on_wire=False) for name in ("can0", "can1")}
        motor_side = can.Bus(interface="unixcan", channel="can1")
        mb = MotorBus(config, daemon_side)
        try:
            motor_side.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, dlc=8, data=bytes(8),
                                        is_extended_id=False))
            end = time.monotonic() + 5.0
            while mb.health(1).buses["can1"] != "bus-off" and time.monotonic() < end:
                mb.read(time.monotonic() + 0.01)
            assert mb.health(1).buses["can1"] == "bus-off" and mb.stats.error_frames["can1"] == 1
            assert mb.health(1).buses["can0"] != "bus-off"
        finally:
            motor_side.shutdown()
            for bus in daemon_side.values():
                bus.shutdown()


def test_a_wire_whose_host_ended_is_a_bus_where_nothing_answers(can_dir):
    wire = Wire("can0", 1_000_000).start()
    node = can.Bus(interface="unixcan", channel="can0", on_wire=False)
    try:
        wire.stop()
        node.send(frame(1))                                   # into the void: no exception
        error = node.recv(1.0)
        assert error is not None and error.is_error_frame and error.arbitration_id & CAN_ERR_ACK
        assert node.recv(0.05) is None
        node.send(frame(2))
        ready, _, _ = select.select([node.fileno()], [], [], 0.05)
        assert ready == []                                    # the fd stays valid and quiet: no busy loop
        assert node.frames_dropped >= 1
    finally:
        node.shutdown()


def test_a_channel_without_a_wire_and_a_wrong_bitrate_are_refused_by_name(can_dir):
    with pytest.raises(can.CanInitializationError, match="no unixcan wire on channel 'can7'"):
        can.Bus(interface="unixcan", channel="can7")
    with Wire("can0", 1_000_000) as wire:
        with pytest.raises(can.CanInitializationError, match="bitrate 500000 differs from the wire's 1000000"):
            can.Bus(interface="unixcan", channel="can0", bitrate=500_000)
        assert wire.stats["nodes_refused"] == 1
    with pytest.raises(OSError, match="has a wire already"):
        with Wire("can0", 1_000_000):
            Wire("can0", 1_000_000).start()
