"""The compiled simulated arm (beltarmd/sim/simhost.c) against an analytic plant and the firmware's reference.

The host's plant hooks (``sh_set_plant``: fmi2SetReal, fmi2GetReal, fmi2SetBoolean, fmi2DoStep) take a plant
of the test's own here: per motor a rigid inertia J under its motor law zeta = kp (p_des - mu) +
kd (v_des - mu_dot) + t_ff, integrated exactly over each step (the matrix exponential). Commands go out on
unixcan nodes at irregular lock-step times; the wire's times follow from the frames' lengths
(``busload.stuffed_frame_bits``), the bitrate and the arbitration (a reply, id 0, beats the next command),
and each command acts from its frame's end, in the firmware's control cycle the frame ended in. Checked: each reply's stamp, position, velocity and torque,
every truth record (all four motors), a late frame, and the replies' bytes against
``beltarmd.sim.firmware`` for every firmware variant, with wrap-round, the CAN timeout, encoder offsets
and a flipped motor."""
from __future__ import annotations

import ctypes
import shutil
import tempfile

import can
import numpy as np
import pytest
from scipy.linalg import expm

from beltarmd.description.config import BUILTIN_MOTOR_TYPES, load_config
from beltarmd.description.firmware import FIRMWARE_LOOP_HZ, FIRMWARE_VARIANTS
from beltarmd.io.can.busload import stuffed_frame_bits
from beltarmd.io.can.mit import SPECIAL_FRAMES, MitCodec
from beltarmd.io.can.unixcan import UnixCanBus
from beltarmd.sim.firmware import MotorFirmware, encoder_offsets, pack_reply
from beltarmd.sim.host import SimHost

SET_REAL = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.POINTER(ctypes.c_uint), ctypes.c_size_t,
                            ctypes.POINTER(ctypes.c_double))
GET_REAL = SET_REAL
SET_BOOLEAN = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.POINTER(ctypes.c_uint), ctypes.c_size_t,
                               ctypes.POINTER(ctypes.c_int))
DO_STEP = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int)
OUT_VR0 = 100                     # the outputs' value references: 100 + (row * 4 + motor), substeps 124
START_S = 1000.0                  # the lock-step clock's start (s)
LEAD_S = 0.9e-3                   # the host's clock this long after a round's first stamp


def propagate(x, law, J, dt):
    """(mu, mu_dot) after ``dt`` under law (t_ff, p_des, v_des, kp, kd) on inertia J: exact."""
    t_ff, p, v, kp, kd = law
    M = np.array([[0.0, 1.0, 0.0], [-kp / J, -kd / J, (kp * p + kd * v + t_ff) / J], [0.0, 0.0, 0.0]])
    return (expm(M * dt) @ np.array([x[0], x[1], 1.0]))[:2]


class RigidPlant:
    """The plant behind the host's FMI hooks: four independent rigid inertias (joint = motor angle)."""

    def __init__(self, J, mu0, dmu0):
        self.J = np.asarray(J, float)
        self.x = np.array([mu0, dmu0], float)        # (2, 4)
        self.law = np.zeros(20)                      # rows t_ff, p_des, v_des, kp, kd (5 x 4)
        self.errors = []
        self._hooks = (SET_REAL(self._set_real), GET_REAL(self._get_real), SET_BOOLEAN(lambda *a: 0),
                       DO_STEP(self._do_step))

    def _guard(self, f):
        try:
            f()
        except Exception as exc:  # noqa: BLE001 - reported by the test, not lost in the C thread
            self.errors.append(repr(exc))
        return 0

    def _set_real(self, _c, vr, n, values):
        return self._guard(lambda: [self.law.__setitem__(vr[k], values[k]) for k in range(n)])

    def _outputs(self):
        law = self.law.reshape(5, 4)
        torque = law[3] * (law[1] - self.x[0]) + law[4] * (law[2] - self.x[1]) + law[0]
        return np.concatenate([self.x[0], self.x[1], self.x[0], self.x[1], np.zeros(4), torque, [1.0]])

    def _get_real(self, _c, vr, n, values):
        def get():
            out = self._outputs()
            for k in range(n):
                values[k] = out[vr[k] - OUT_VR0]
        return self._guard(get)

    def _do_step(self, _c, _t, dt, _flag):
        def step():
            law = self.law.reshape(5, 4)
            for i in range(4):
                self.x[:, i] = propagate(self.x[:, i], law[:, i], self.J[i], dt)
        return self._guard(step)

    def install(self, host: SimHost) -> None:
        address = lambda f: ctypes.cast(f, ctypes.c_void_p).value  # noqa: E731
        in_vr = (ctypes.c_uint * 20)(*range(20))
        out_vr = (ctypes.c_uint * 25)(*range(OUT_VR0, OUT_VR0 + 25))
        blocked = (ctypes.c_uint * 4)(200, 201, 202, 203)
        self._vrs = (in_vr, out_vr, blocked)
        host._lib.sh_set_plant(host._h, None, *(address(f) for f in self._hooks), in_vr, out_vr, blocked)


class Session:
    """The host with a RigidPlant, one raw unixcan node per bus stamping with ``self.t`` (lock-step)."""

    def __init__(self, config, plant: RigidPlant):
        self.config, self.plant = config, plant
        self.runtime_dir = tempfile.mkdtemp(prefix="beltarm-host-")
        self.t = START_S
        self.host = SimHost(config, interface="unixcan", runtime_dir=self.runtime_dir)
        plant.install(self.host)
        self.host.start()
        self.nodes = {name: UnixCanBus(bus.channel, bus.bitrate, runtime_dir=self.runtime_dir,
                                       clock=lambda: self.t) for name, bus in config.buses.items()}
        self.host.set_clock(self.t)
        self.sent = []            # (bus, stamp, can id, data, motor)
        self.replies = []         # (bus, end stamp, data)
        self._last = {name: 0.0 for name in self.nodes}
        self.motor_bus = [m.bus for m in config.motors]

    def send(self, motor: int, data: bytes, stamp: float) -> None:
        bus = self.motor_bus[motor]
        self.t = stamp
        stamp = max(stamp, self._last[bus] + 1e-9)   # as the node stamps: strictly increasing
        self._last[bus] = stamp
        can_id = self.config.motors[motor].can_id
        self.nodes[bus].send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
        self.sent.append((bus, stamp, can_id, bytes(data), motor))

    def round(self, t: float, frames) -> None:
        """``frames``: (motor, data, lateness s) sent in order at lock-step time t + lateness."""
        for motor, data, late in frames:
            self.send(motor, data, t + late)
        self.host.set_clock(t + LEAD_S)
        for name, node in self.nodes.items():
            msg = node.recv(0.0)
            while msg is not None:
                self.replies.append((name, msg.timestamp, bytes(msg.data)))
                msg = node.recv(0.0)

    def close(self):
        for node in self.nodes.values():
            node.shutdown()
        self.host.stop()
        shutil.rmtree(self.runtime_dir, ignore_errors=True)
        assert not self.plant.errors, self.plant.errors


def wire_times(config, sent, replies):
    """Per bus, the frames' (start, end) as the wire decides them: when it goes idle, of the frames arrived
    the lowest id first (ties: the earlier); a motor's reply arrives at its command's end. Returns
    [(motor, command end, reply end)] in command order per motor, from the sent frames and the replies' bytes."""
    out = []
    reply_id = config.can.reply_can_id
    for bus, spec in config.buses.items():
        bitrate = spec.bitrate
        reply_data = {}
        for name, _, data in replies:
            if name == bus:
                reply_data.setdefault(data[0], []).append(data)
        pending = [(stamp, can_id, data, motor, seq, "command")
                   for seq, (b, stamp, can_id, data, motor) in enumerate(sent) if b == bus]
        free_at, seq = 0.0, len(sent)
        while pending:
            start = max(free_at, min(p[0] for p in pending))
            ready = [p for p in pending if p[0] <= start]
            best = min(ready, key=lambda p: (p[1], p[0], p[4]))
            pending.remove(best)
            arrival, can_id, data, motor, _, kind = best
            end = start + stuffed_frame_bits(can_id, data) / bitrate
            free_at = end
            if kind == "command":
                answer = reply_data[can_id].pop(0)
                seq += 1
                pending.append((end, reply_id, answer, motor, seq, "reply"))
                out.append([motor, end, None])
            else:
                row = next(r for r in out if r[0] == motor and r[2] is None)
                row[2] = end
    return out


class Analytic:
    """Each motor's state from the plant's start, its law switching at its commands' ends."""

    def __init__(self, plant_J, mu0, dmu0, switches, plant_start):
        self.J, self.x0 = plant_J, np.array([mu0, dmu0], float)
        self.switches, self.start = switches, plant_start     # per motor [(wire time, law)]

    def state(self, i: int, s: float, before: bool = True) -> np.ndarray:
        """Motor i at wire time s (``before``: a law switching at s not yet applied)."""
        x, t, law = self.x0[:, i].copy(), self.start, np.zeros(5)
        for when, new in self.switches[i]:
            if when > s or (before and when == s):
                break
            if when > t:
                x = propagate(x, law, self.J[i], when - t)
                t = when
            law = new
        return propagate(x, law, self.J[i], s - t) if s > t else x

    def law_before(self, i: int, s: float) -> np.ndarray:
        law = np.zeros(5)
        for when, new in self.switches[i]:
            if when >= s:
                break
            law = new
        return law


def acts(end: float, start: float) -> float:
    """The wire time a frame ending at ``end`` acts at: the start of the firmware's control cycle
    (1 / FIRMWARE_LOOP_HZ) it ended in, cycles counted from the plant's start."""
    cycle = 1.0 / FIRMWARE_LOOP_HZ
    return start + np.floor((end - start) / cycle + 1e-9) * cycle


def command(codec: MitCodec, p, v, kp, kd, t) -> bytes:
    out = bytearray(8)
    codec.encode_command(out, p, v, kp, kd, t)
    return bytes(out)


def law_of(codec: MitCodec, data: bytes) -> np.ndarray:
    p, v, kp, kd, t = codec.decode_command(data)
    return np.array([t, p, v, kp, kd])


J = np.array([2e-3, 3e-3, 1.5e-3, 4e-3])
MU0 = np.array([0.1, -0.2, 0.3, 0.0])


def run_schedule(config, rounds, rng_seed=0):
    """Enable, then ``rounds`` [(t, [(motor, lateness)])] of random commands; returns the session's record."""
    codec = MitCodec.from_config(config.motor_types[config.motors[0].type])
    rng = np.random.default_rng(rng_seed)
    plant = RigidPlant(J, MU0, np.zeros(4))
    session = Session(config, plant)
    try:
        session.round(START_S + 1e-3, [(i, SPECIAL_FRAMES["enter"], 0.0) for i in range(4)])
        for t, frames in rounds:
            session.round(t, [(i, command(codec, rng.uniform(-0.5, 0.5), rng.uniform(-2, 2), rng.uniform(1, 4),
                                          rng.uniform(0.01, 0.1), rng.uniform(-0.5, 0.5)), late)
                              for i, late in frames])
        records = session.host.read_truth()
        counters = session.host.counters
    finally:
        session.close()
    return session, records, counters, codec


def check_against_analytic(config, session, records, codec):
    commands = [s for s in session.sent if s[3][:7] != b"\xff" * 7]
    times = wire_times(config, session.sent, session.replies)
    by_motor = {i: [r for r in times if r[0] == i] for i in range(4)}
    # the replies' stamps are the ends the wire model gives
    ends = sorted(r[2] for r in times)
    np.testing.assert_allclose(sorted(r[1] for r in session.replies), ends, rtol=0, atol=1e-9)
    # each command's law from its frame's end (specials excluded: the enable came first), in the firmware's
    # control cycle the frame ended in (cycles counted from the plant's start: the first command's end)
    raw = {i: [] for i in range(4)}
    for motor in range(4):
        frames = [s for s in session.sent if s[4] == motor]
        for row, frame in zip(by_motor[motor], frames):
            if frame[3][:7] != b"\xff" * 7:
                raw[motor].append((row[1], law_of(codec, frame[3])))
    start = min(w[0][0] for w in raw.values() if w)
    switches = {i: [(acts(end, start), law) for end, law in raw[i]] for i in range(4)}
    model = Analytic(J, MU0, np.zeros(4), switches, start)
    # every reply: the plant at its command's end, before that command applies
    replies = {i: [r for r in session.replies if r[2][0] == config.motors[i].can_id] for i in range(4)}
    q_p, q_v, q_t = codec.p.quantum, codec.v.quantum, codec.t.quantum
    checked = 0
    for motor in range(4):
        for row, (_, stamp, data) in zip(by_motor[motor], replies[motor]):
            s = acts(row[1], start) if row[1] >= start else row[1]
            mu, dmu = model.state(motor, s) if s >= start else model.x0[:, motor]
            law = model.law_before(motor, s)
            zeta = law[3] * (law[1] - mu) + law[4] * (law[2] - dmu) + law[0]
            _, p, v, t = codec.decode_reply(data)
            assert -1e-9 <= mu - p < q_p + 1e-9 and -1e-9 <= dmu - v < q_v + 1e-9, (motor, s, mu, p, dmu, v)
            assert -1e-9 <= zeta - t < q_t + 1e-9, (motor, s, zeta, t)
            checked += 1
    assert checked == len(session.replies) and len(commands) > 0
    # every truth record: all four motors at its sample instant, plant time from the first command's end
    assert len(records) == sum(1 for r in times if r[1] >= start)
    for record in records:
        s, motor = record[25], int(record[26])
        assert motor >= 0
        assert record[0] == pytest.approx(s - start, abs=1e-9)
        for i in range(4):
            mu, dmu = model.state(i, s)
            assert record[13 + i] == pytest.approx(mu, abs=1e-9) and record[1 + i] == pytest.approx(mu, abs=1e-9)
            assert record[17 + i] == pytest.approx(dmu, abs=1e-8)
    return model, times


def irregular_rounds(n, seed, gaps=(1.0e-3, 3.0e-3)):
    rng = np.random.default_rng(seed)
    t, out = START_S + 3e-3, []
    for _ in range(n):
        t += rng.uniform(*gaps)
        motors = [i for i in range(4) if rng.uniform() < 0.8] or [0]
        out.append((t, [(i, 0.0) for i in motors]))
    return out


def test_the_plant_acts_on_each_command_from_its_end_on_the_wire(config):
    session, records, counters, codec = run_schedule(config, irregular_rounds(40, 1))
    check_against_analytic(config, session, records, codec)
    assert counters["late_commands"] == 0 and counters["idle_steps"] == 0 and counters["timeouts"] == 0
    assert counters["segments"] >= len(records) - 1


def test_a_late_frame_delays_its_command_by_its_lateness(config):
    rounds = irregular_rounds(30, 2)
    t15 = rounds[15][0]
    on_time = list(rounds)
    on_time[15] = (t15, [(0, 0.0)])                  # one command for m1 alone in this round
    late = list(on_time)
    late[15] = (t15, [(0, 300e-6)])                  # the same frame stamped 300 us later
    a = run_schedule(config, on_time, rng_seed=5)
    b = run_schedule(config, late, rng_seed=5)
    model_a, times_a = check_against_analytic(config, *a[:2], a[3])
    model_b, times_b = check_against_analytic(config, *b[:2], b[3])
    ends_a = [r[1] for r in times_a if r[0] == 0]
    ends_b = [r[1] for r in times_b if r[0] == 0]
    assert FIRMWARE_LOOP_HZ * 300e-6 == pytest.approx(12.0)   # 300 us: whole control cycles
    k = sum(1 for _, frames in on_time[:15] for i, _ in frames if i == 0) + 1   # its index (the enable first)
    assert ends_b[k] - ends_a[k] == pytest.approx(300e-6, abs=1e-12)
    # its law acts exactly that much later; m1 moves otherwise; the others do not notice
    assert model_b.switches[0][k - 1][0] - model_a.switches[0][k - 1][0] == pytest.approx(300e-6, abs=1e-12)
    np.testing.assert_array_equal(model_b.switches[0][k - 1][1], model_a.switches[0][k - 1][1])
    s = ends_a[k + 2]
    assert np.abs(model_b.state(0, s) - model_a.state(0, s)).max() > 1e-7
    for i in (1, 2, 3):
        np.testing.assert_allclose(model_b.state(i, s), model_a.state(i, s), atol=1e-12)


# ---------------------------------------------------------------------------------------------- firmware
SIX = {"firmware": "bgkatz-6", "P_MAX": 25.0, "V_MAX": 200.0, "KP_MAX": 500.0, "KD_MAX": 5.0, "I_MAX": 40.0,
       "KT": 0.2, "GR": 1.0, "can_timeout_s": 0.025}
TYPES = {"bgkatz-6": SIX, "bgkatz-7": dict(BUILTIN_MOTOR_TYPES["beltarm-6nm"]),
         "cubemars-8": dict(BUILTIN_MOTOR_TYPES["ak80-6-v2"])}


def variant_config(write_config, variant, seed, flipped):
    def edit(data):
        keys = ("firmware", "P_MAX", "V_MAX", "KP_MAX", "KD_MAX", "I_MAX", "KT", "GR", "T_MAX", "can_timeout_s")
        t = {k: v for k, v in TYPES[variant].items() if v is not None and k in keys}
        data["motor_types"] = {"tested": t}
        for m in data["motors"]:
            m["type"] = "tested"
        data["sim"]["encoder_offset_seed"] = seed
        data["sim"]["flipped_motors"] = flipped
    return load_config(write_config(edit))


@pytest.mark.parametrize("variant", ["bgkatz-6", "bgkatz-7", "cubemars-8"])
@pytest.mark.parametrize("seed,flipped", [(None, []), (7, [2])])
def test_reply_bytes_are_the_firmware_reference_of_the_sampled_plant(write_config, variant, seed, flipped):
    config = variant_config(write_config, variant, seed, flipped)
    mtype = config.motor_types["tested"]
    codec = MitCodec.from_config(mtype)
    p_max, v_max = mtype.p_range[1], mtype.v_range[1]
    timeout = mtype.can_timeout_s
    assert FIRMWARE_VARIANTS[variant].reply_bytes == {"bgkatz-6": 6, "bgkatz-7": 7, "cubemars-8": 8}[variant]
    # m1 beyond +P_MAX (its position wraps), m2 coasting beyond -V_MAX (its velocity wraps)
    mu0 = np.array([p_max + 5.0, 0.2, -0.4, 1.0])
    dmu0 = np.array([0.0, -(v_max + 10.0), 0.0, 0.0])
    plant = RigidPlant(J, mu0, dmu0)
    session = Session(config, plant)
    rng = np.random.default_rng(3)
    frames = {i: [] for i in range(4)}             # per motor the frames it got, in order
    try:
        t = START_S + 1e-3
        session.round(t, [(i, SPECIAL_FRAMES["enter"], 0.0) for i in range(4)])
        for i in range(4):
            frames[i].append(SPECIAL_FRAMES["enter"])
        k = 0
        while t < START_S + 0.08:
            t += rng.uniform(1.0e-3, 2.0e-3)
            k += 1
            # m4 quiet from 20 ms to past its CAN timeout, then commanded again
            quiet = 0.02 < t - START_S < 0.02 + timeout + 0.01
            out = []
            for i in range(4):
                if i == 3 and quiet:
                    continue
                kp, kd = (0.0, 0.0) if i == 1 else (rng.uniform(0.5, 3.0), rng.uniform(0.01, 0.05))
                p = rng.uniform(-1.0, 1.0) + (p_max - 0.5 if i == 0 else 0.0)
                data = command(codec, p, 0.0, kp, kd, 0.5 if i == 3 else rng.uniform(-0.3, 0.3))
                out.append((i, data, 0.0))
                frames[i].append(data)
            session.round(t, out)
        records = session.host.read_truth()
        counters = session.host.counters
    finally:
        session.close()
    assert counters["timeouts"] >= 1
    offsets = encoder_offsets(seed, 4) if seed is not None else [None] * 4
    voltage, temperature = config.sim.supply_voltage_V, config.sim.temperature_C
    n_bytes = FIRMWARE_VARIANTS[variant].reply_bytes
    wrapped = {"p": False, "v": False}
    for i, m in enumerate(config.motors):
        fw = MotorFirmware(mtype, codec, offsets[i], -1 if i in flipped else 1)
        replies = [r[2] for r in session.replies if r[2][0] == m.can_id]
        samples = records[records[:, 26] == i]
        assert len(replies) == len(frames[i])
        pre = len(frames[i]) - len(samples)          # answered before the plant started: its initial state
        last_t = 0.0
        for k, (data, reply) in enumerate(zip(frames[i], replies)):
            if k < pre:
                plant_t, mu, dmu = 0.0, mu0[i], dmu0[i]
            else:
                row = samples[k - pre]
                plant_t, mu, dmu = row[0], row[13 + i], row[17 + i]
            fw.advance(plant_t - last_t)
            last_t = plant_t
            torque = fw.torque(mu, dmu, m.torque_limit_Nm)
            expected = bytearray(8)
            pack_reply(expected, m.can_id, fw.reading(mu), fw.velocity(dmu), torque, codec, n_bytes,
                       voltage_V=voltage, temperature_C=temperature)
            assert reply == bytes(expected[:n_bytes]), (variant, i, k, reply.hex(), expected[:n_bytes].hex())
            wrapped["p"] |= abs(fw.reading(mu)) > p_max
            wrapped["v"] |= abs(fw.velocity(dmu)) > v_max
            if data[:7] == b"\xff" * 7:
                fw.special({0xFC: "enter", 0xFD: "exit", 0xFE: "zero"}[data[7]], mu)
            else:
                fw.command(data, torque)
        if i == 3:
            assert fw.timeouts >= 1                  # the reference saw the timeout where the host did
    assert wrapped["v"] and (seed is not None or wrapped["p"])   # offsets fold the power-up reading
