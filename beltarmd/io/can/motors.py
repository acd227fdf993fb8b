"""The daemon's side of the motor buses: commands out, replies in, on several CAN buses at once.

:class:`MotorBus` is the arm's :class:`~beltarmd.io.hardware.Hardware` on CAN. One tick is ``write(command)``
and ``flush()`` (or ``send_commands(...)``, both at once) then ``read(deadline)``:

* ``write`` first drains what arrived since the last deadline (late replies are counted, never used), then
  encodes every motor's command into its preallocated ``can.Message``; ``flush`` writes every command on
  every bus. A full transmit queue (ENOBUFS) or a bus that is down skips that frame and counts it.
* ``read`` gathers the replies on all buses until each motor has answered (each one in ``expect``, when
  given) or ``deadline`` (``time.monotonic()``) has passed. Every bus is drained before the deadline is judged, so a bus that stays
  silent never hides replies already waiting on another. Replies are matched by the motor id in byte 0
  (arbitration id ``can.reply_can_id``), timestamped, and checked: the length its type's firmware sends (6,
  7 or 8 bytes; another length is counted and named once in the log with the remedy), a known id, no field
  at its range rim, a position within what the joint limits let the motor reach (plus a margin: the
  firmware does not saturate, a motor beyond its P_MAX reads wrapped round to the other end of the range),
  and a plausible position (no jump faster than the type's velocity range allows). What fails is counted
  in ``stats`` and not used.
* The MIT protocol carries no sequence number: a reply belongs to the tick in whose collection window it
  arrives. One that arrives between a deadline and the next ``write`` is late (counted, not used);
  one delayed by more than a whole period cannot be told from a prompt reply of a later tick.
* Error frames are counted; one with the bus-off class (socketcan ``CAN_ERR_BUSOFF``), or a send failing
  with ENETDOWN, marks that bus "bus-off" until a valid reply or a "restarted" error frame arrives. A bus
  with no frame at all for ``can.bus_silent_after_s`` reads "silent" (``health().buses``).

Positions, velocities and torques are in MOTOR space (rad, rad/s, Nm): ``mu = direction (reading - offset)``
with each motor's ``motors[].direction`` and the encoder offset of the calibration file
(``beltarmd.description.calibration``; commands the other way round). Without a calibration the offsets
are zeros; a configuration that needs one (real buses, simulated encoders with unknown offsets) and has
none that matches makes every motor untrusted, with what to run as the reason: ``enable`` is refused.
``encoder_frame=True`` (the bring-up commands) uses no offsets and needs no calibration.
The motors are numbered in config order (``cfg.motors``).
"""
from __future__ import annotations

import errno
import logging
import select
import time
from dataclasses import dataclass, field

import can
import numpy as np

from ...description.calibration import read_calibration
from ...description.firmware import FIRMWARE_VARIANTS, VARIANT_BY_REPLY_BYTES, motor_reach
from ..hardware import Health, Measurement, MotorHealth
from .busload import check_bus_load
from .stamps import wall_minus_monotonic
from .mit import (ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, SET_ZERO, MitCodec, reply_at_rim,
                  reply_ints, TEMPERATURE_OFFSET_C, VOLTAGE_SCALE_V)

log = logging.getLogger(__name__)

# socketcan error-frame classes (linux/can/error.h), in the arbitration id of an error frame
CAN_ERR_BUSOFF = 0x00000040
CAN_ERR_RESTARTED = 0x00000100
JUMP_MARGIN_QUANTA = 4   # position jumps are judged with this many encoder quanta of slack
SILENT_TICKS = 10        # this many ticks in a row without a valid reply: the motor's trust starts over
REACH_MARGIN_RAD = 0.5   # a reply's position beyond the motor's reach (joint limits through S) by more: wrapped


@dataclass
class MotorBusStats:
    """Counters since the MotorBus was opened. Arrays are per motor (config order), dicts per bus name."""

    ticks: int = 0                                   # read() calls
    missing: np.ndarray = None                       # ticks without a valid reply by the deadline
    late: np.ndarray = None                          # replies that came after their tick's deadline
    duplicate: np.ndarray = None                     # a second reply in one tick (the later one is kept)
    saturated: np.ndarray = None                     # commands with a field clipped to its range
    rejected_range: np.ndarray = None                # replies with a field at its rim or a position beyond reach
    rejected_implausible: np.ndarray = None          # replies whose position jumped faster than possible
    rejected_length: dict = field(default_factory=dict)   # replies of another length than the firmware's
    unknown_id: dict = field(default_factory=dict)   # frames with an id no motor on that bus has
    error_frames: dict = field(default_factory=dict)
    bus_off: dict = field(default_factory=dict)      # transitions into bus-off
    enobufs: dict = field(default_factory=dict)      # frames not sent: transmit buffer full
    send_errors: dict = field(default_factory=dict)  # frames not sent for another reason (bus down, ...)

    @classmethod
    def for_layout(cls, n_motors: int, bus_names) -> "MotorBusStats":
        z = lambda: np.zeros(n_motors, dtype=np.int64)  # noqa: E731
        d = lambda: {b: 0 for b in bus_names}  # noqa: E731
        return cls(missing=z(), late=z(), duplicate=z(), saturated=z(), rejected_range=z(),
                   rejected_implausible=z(), rejected_length=d(), unknown_id=d(), error_frames=d(),
                   bus_off=d(), enobufs=d(), send_errors=d())

    @property
    def rejected(self) -> int:
        """All replies rejected (bad length, out of range, implausible)."""
        return int(self.rejected_range.sum() + self.rejected_implausible.sum() + sum(self.rejected_length.values()))

    def as_dict(self) -> dict:
        out = {}
        for k, v in self.__dict__.items():
            out[k] = v.tolist() if isinstance(v, np.ndarray) else (dict(v) if isinstance(v, dict) else v)
        out["rejected"] = self.rejected
        return out


def _floats(values):
    return values.tolist() if isinstance(values, np.ndarray) else values


class _Wire:
    """One bus: its python-can Bus, its motors (index by CAN id) and its health."""

    __slots__ = ("name", "bus", "motor_index", "indices", "fd", "off", "last_rx", "pending")

    def __init__(self, name: str, bus: can.BusABC, motor_index: dict[int, int]):
        self.name = name
        self.bus = bus
        self.motor_index = motor_index          # motor id (byte 0 of a reply) -> motor index
        self.indices = tuple(motor_index.values())
        try:
            self.fd = bus.fileno()
        except (NotImplementedError, AttributeError, OSError):
            self.fd = -1
        self.off = False
        self.last_rx = time.monotonic()
        self.pending = 0                        # replies still awaited this tick


def open_buses(config, channels: dict[str, str] | None = None, interface: str | None = None) -> dict[str, can.BusABC]:
    """One python-can Bus per ``cfg.buses`` entry (interface/channel/bitrate), optionally overridden.

    On socketcan the bitrate is the interface's (``ip wire set can0 type can bitrate 1000000``); the
    configured one is what the bus-load check counts with."""
    out = {}
    try:
        for name, b in config.buses.items():
            out[name] = can.Bus(interface=interface or b.interface,
                                channel=(channels or {}).get(name, b.channel), bitrate=b.bitrate)
    except (can.CanError, OSError, ValueError) as exc:
        for bus in out.values():
            bus.shutdown()
        from ...errors import BeltarmError
        raise BeltarmError(f"cannot open CAN bus {name!r} ({interface or b.interface} "
                           f"{(channels or {}).get(name, b.channel)}): {exc}") from None
    return out


class MotorBus:
    """The four motors on their buses (see the module docstring for one tick).

    ``MotorBus(config, buses=None)``: opens one python-can Bus per ``cfg.buses`` entry unless ``buses``
    (name -> Bus) is given; buses it opened it also closes. Refuses a layout whose worst-case bus load is
    too high (:class:`~beltarmd.io.can.busload.BusLoadError`) unless ``check_load=False``; the warnings are
    in ``.load_warnings``. ``encoder_frame``: no calibration offsets (the readings as the encoders give them,
    times ``direction``), none needed; else ``calibration_refusal`` says why the motors may not be enabled
    (no calibration matching the configuration, with what to run), or is None.
    """

    def __init__(self, config, buses: dict[str, can.BusABC] | None = None, *, check_load: bool = True,
                 encoder_frame: bool = False, stamp_offset_s: float | None = None):
        self.config = config
        self._stamp_offset_s = stamp_offset_s     # the buses' stamps minus CLOCK_MONOTONIC; None: the wall clock's
        self.load_warnings = check_bus_load(config) if check_load else []
        motors = config.motors
        self.n = len(motors)
        self.names = [m.name for m in motors]
        self._expect = None                       # read's motors to wait for (None: all)
        types = config.motor_types
        self.codecs = [MitCodec.from_config(types[m.type]) for m in motors]
        self.reply_bytes = [types[m.type].reply_bytes for m in motors]
        self.last_reply_bytes: list[int | None] = [None] * self.n   # the length each motor last sent
        # mu = direction (reading - offset): plain floats, used per frame
        self.direction = [float(m.direction) for m in motors]
        calibration = None if encoder_frame else read_calibration(config)
        self.calibration_refusal = None if calibration is None else calibration.refusal
        self._uncalibrated = None if calibration is None or calibration.problem is None else \
            f"{calibration.problem.split(':')[0]} (run `beltarmd calibrate`; status: calibration.refusal says why)"
        self.offset = [0.0] * self.n if calibration is None or calibration.offset_rad is None \
            else calibration.offset_rad.tolist()
        self._length_named: set = set()           # (bus, id, length) already named in the log
        self.reach_rad = np.full(self.n, np.inf)  # |position| a reply may carry (set_reach)
        self.set_reach(motor_reach(config, stops=True)[0])
        # trust: how many valid replies each motor gave since it was last silent (SILENT_TICKS in a row
        # without one) or one of its replies was rejected, and why its last reply was rejected
        self.valid_ticks = np.zeros(self.n, dtype=np.int64)
        self._missing_run = np.zeros(self.n, dtype=np.int64)    # ticks in a row without a valid reply
        self._rejected_now = np.zeros(self.n, dtype=bool)
        self._answered = np.zeros(self.n, dtype=bool)    # answered this tick, valid or not (read stops waiting)
        self._rejected_at = np.full(self.n, np.nan)
        self._rejected_why = [""] * self.n
        self.reply_can_id = config.can.reply_can_id
        self.silent_after_s = config.can.bus_silent_after_s
        self._owns_buses = buses is None
        if buses is None:
            buses = open_buses(config)
        missing = [m.bus for m in motors if m.bus not in buses]
        if missing:
            raise ValueError(f"no Bus given for {sorted(set(missing))}")
        self._wires: list[_Wire] = []
        for name in config.buses:
            if name not in buses:
                continue
            index = {m.can_id: i for i, m in enumerate(motors) if m.bus == name}
            wire = _Wire(name, buses[name], index)
            self._wires.append(wire)
        self._selectable = all(wire.fd >= 0 for wire in self._wires)
        # preallocated frames: one command message per motor, and the special frames
        self._commands = [can.Message(arbitration_id=m.can_id, is_extended_id=False, dlc=8,
                                      data=bytearray(8)) for m in motors]
        self._specials = {kind: [can.Message(arbitration_id=m.can_id, is_extended_id=False, dlc=8,
                                             data=bytearray(frame)) for m in motors]
                          for kind, frame in (("enter", ENTER_MOTOR_MODE), ("exit", EXIT_MOTOR_MODE),
                                              ("zero", SET_ZERO))}
        self.state = Measurement.empty(self.n)
        self.stats = MotorBusStats.for_layout(self.n, [wire.name for wire in self._wires])
        self._last_valid_p = np.full(self.n, np.nan)   # plausibility check of position jumps
        self._last_valid_t = np.full(self.n, np.nan)
        self._p_slack = [JUMP_MARGIN_QUANTA * c.p.quantum for c in self.codecs]
        # the motors' firmware truncates (reads up to one quantum low): half a quantum centres the reading
        half = 0.5 if config.can.replies_truncated else 0.0
        self._reply_offset = [(half * c.p.quantum, half * c.v.quantum, half * c.t.quantum) for c in self.codecs]
        self._quiet_drain = False                      # replies to special frames are not "late"
        self._wall_minus_mono = wall_minus_monotonic() if stamp_offset_s is None else stamp_offset_s

    # ------------------------------------------------------------------ special frames
    def enable(self) -> None:
        """Enter motor mode (FF..FC) on every motor. The motors answer; ``read`` reads those replies."""
        self._send_all(self._specials["enter"])

    def disable(self) -> None:
        """Exit motor mode (FF..FD): the motors apply no torque."""
        self._send_all(self._specials["exit"])

    def set_zero(self) -> None:
        """Set zero (FF..FE): each encoder reads 0 at its present position."""
        self._send_all(self._specials["zero"])
        self._last_valid_p[:] = np.nan   # the positions jump by design

    def _send_all(self, messages) -> None:
        self._drain_all(count_late=not self._quiet_drain)
        for wire in self._wires:
            for i in wire.indices:
                self._send(wire, messages[i])
        self._quiet_drain = True

    # ------------------------------------------------------------------ one tick
    def send_commands(self, p_des, v_des, kp, kd, t_ff) -> None:
        """Write every motor's command (arrays (4,), motor space: rad, rad/s, Nm/rad, Nms/rad, Nm).

        Fields beyond a motor type's range are saturated and counted in ``stats.saturated``; a non-finite
        value raises ValueError naming the motor (nothing is sent then).
        """
        self._encode_and_send(tuple(_floats(a) for a in (p_des, v_des, kp, kd, t_ff)))

    def write(self, command) -> None:
        """The law's MIT command block (``Command.mit``, (5, n): p_des, v_des, kp, kd, t_ff
        rows) encoded, every motor in one pass over one ``tolist``, for :meth:`flush` to send (the loop
        writes, then flushes at its send phase). Saturation and non-finite values as :meth:`send_commands`."""
        self._encode(command.tolist())

    def flush(self) -> None:
        """The frames :meth:`write` encoded, onto their buses."""
        commands = self._commands
        for wire in self._wires:
            for i in wire.indices:
                self._send(wire, commands[i])

    def _encode_and_send(self, rows) -> None:
        self._encode(rows)
        self.flush()

    def _encode(self, rows) -> None:
        self._drain_all(count_late=not self._quiet_drain)
        self._quiet_drain = False
        codecs, commands, saturated = self.codecs, self._commands, self.stats.saturated
        direction, offset = self.direction, self.offset
        p_des, v_des, kp, kd, t_ff = rows   # plain floats: fewer objects than indexing numpy arrays
        for i in range(self.n):
            d = direction[i]
            try:
                if codecs[i].encode_command(commands[i].data, d * p_des[i] + offset[i], d * v_des[i], kp[i], kd[i],
                                            d * t_ff[i]):
                    saturated[i] += 1
            except ValueError as exc:
                raise ValueError(f"motor {self.names[i]}: {exc}") from None

    def read(self, deadline: float, expect=None) -> Measurement:
        """Gather the replies of this tick until all motors answered or ``deadline`` (time.monotonic()).

        ``expect`` (bool per motor, optional): wait only for these; a reply of another motor that is there
        is still taken (the daemon stops waiting for motors gone silent once their fault latched)."""
        state, wires = self.state, self._wires
        state.fresh[:] = False
        self._answered[:] = False
        if self._stamp_offset_s is None:                   # python-can stamps in wall time (.stamps)
            self._wall_minus_mono = wall_minus_monotonic()
        self._expect = expect
        for wire in wires:
            wire.pending = len(wire.indices) if expect is None else sum(bool(expect[i]) for i in wire.indices)
        first = True
        while True:
            waiting = 0
            for wire in wires:
                if wire.pending or first:   # what is there is taken, awaited or not
                    self._drain(wire, False)
                    waiting += wire.pending
            first = False
            if not waiting:
                break
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            self._wait(remaining)
        self._end_tick()
        return state

    def _end_tick(self) -> None:
        state, stats = self.state, self.stats
        stats.ticks += 1
        for i in range(self.n):
            if not state.fresh[i]:
                stats.missing[i] += 1
                self._missing_run[i] += 1
                if self._missing_run[i] >= SILENT_TICKS:   # silent, not a reply lost now and then
                    self.valid_ticks[i] = 0
            elif not self._rejected_now[i]:
                self.valid_ticks[i] += 1
                self._missing_run[i] = 0
            self._rejected_now[i] = False

    def _wait(self, timeout: float) -> None:
        """Block until a frame may be waiting on a bus with replies pending, or ``timeout`` (s)."""
        pending = [wire for wire in self._wires if wire.pending]
        if self._selectable:
            select.select([wire.fd for wire in pending], [], [], timeout)
            return
        # Buses without a file descriptor (python-can 'virtual'): block on one of them. Nothing is lost:
        # the others are drained right after, and replies carry their own receive timestamps.
        wire = pending[0]
        msg = wire.bus.recv(timeout)
        if msg is not None:
            self._handle(wire, msg, False)

    # ------------------------------------------------------------------ frames in
    def _drain_all(self, count_late: bool) -> None:
        for wire in self._wires:
            self._drain(wire, count_late)

    def _drain(self, wire: _Wire, late: bool) -> None:
        """Handle every frame waiting on ``wire``."""
        recv = wire.bus.recv
        msg = recv(0.0)
        while msg is not None:
            self._handle(wire, msg, late)
            msg = recv(0.0)

    def _handle(self, wire: _Wire, msg: can.Message, late: bool) -> None:
        """Check one received frame; store it when it is a valid reply of this tick."""
        wire.last_rx = now = msg.timestamp - self._wall_minus_mono if msg.timestamp else time.monotonic()
        if msg.is_error_frame:
            self.stats.error_frames[wire.name] += 1
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                self._mark_off(wire)
            elif msg.arbitration_id & CAN_ERR_RESTARTED:
                self._set_off(wire, False)
            return
        data = msg.data
        if msg.arbitration_id != self.reply_can_id or msg.is_extended_id or msg.is_remote_frame:
            self.stats.unknown_id[wire.name] += 1
            return
        if not len(data):
            self.stats.rejected_length[wire.name] += 1
            return
        i = wire.motor_index.get(data[0])
        if i is None:
            self.stats.unknown_id[wire.name] += 1
            return
        self.last_reply_bytes[i] = msg.dlc
        if msg.dlc != self.reply_bytes[i] or len(data) < msg.dlc:
            self.stats.rejected_length[wire.name] += 1
            self._name_length(wire, i, msg.dlc)
            self._distrust(i, now, f"of {msg.dlc} bytes, not the {self.reply_bytes[i]} of its firmware")
            if not late:
                self._count_answer(wire, i)
            return
        p_i, v_i, t_i = reply_ints(data)
        if reply_at_rim(p_i, v_i, t_i):
            self.stats.rejected_range[i] += 1
            self._distrust(i, now, "at a rim of their range (a value the motor could not encode)")
            if not late:
                self._count_answer(wire, i)
            return
        codec = self.codecs[i]
        dp, dv, dt = self._reply_offset[i]
        d = self.direction[i]
        p = d * (codec.p.decode(p_i) + dp - self.offset[i])
        last_p = self._last_valid_p[i]
        if last_p == last_p and abs(p - last_p) > codec.max_speed * (now - self._last_valid_t[i]) + self._p_slack[i]:
            self.stats.rejected_implausible[i] += 1
            self._distrust(i, now, f"implausible (a jump of {p - last_p:+.2f} rad in "
                                   f"{(now - self._last_valid_t[i]) * 1e3:.1f} ms, faster than +-{codec.max_speed:g} rad/s)")
            if not late:
                self._count_answer(wire, i)
            return
        if abs(p) > self.reach_rad[i]:     # beyond the joint stops: a reading wrapped round the range
            self.stats.rejected_range[i] += 1
            self._distrust(i, now, f"out of range (|mu| = {abs(p):.1f} rad > {self.reach_rad[i]:.1f} rad, beyond the "
                                   f"joint stops: wrapped round +-{codec.ranges.p_range[1]:g} rad?)")
            if not late:
                self._count_answer(wire, i)
            return
        if late:                        # valid, but after its tick's deadline
            self.stats.late[i] += 1
            return
        state = self.state
        first = not state.fresh[i]
        if not first:
            self.stats.duplicate[i] += 1
        state.position[i] = p
        state.velocity[i] = d * (codec.v.decode(v_i) + dv)
        state.torque[i] = d * (codec.t.decode(t_i) + dt)
        state.stamp[i] = now
        if msg.dlc == 8:
            state.temperature[i] = data[6] - TEMPERATURE_OFFSET_C
            state.error_code[i] = data[7]
        elif msg.dlc == 7:
            state.voltage[i] = data[6] * VOLTAGE_SCALE_V
        state.fresh[i] = True
        self._last_valid_p[i] = p
        self._last_valid_t[i] = now
        if wire.off:
            self._set_off(wire, False)
        self._count_answer(wire, i)

    def _count_answer(self, wire: _Wire, i: int) -> None:
        """Motor ``i`` answered this tick (a valid reply or a rejected one: nothing better is coming)."""
        if not self._answered[i] and wire.pending and (self._expect is None or self._expect[i]):
            self._answered[i] = True
            wire.pending -= 1

    def _distrust(self, i: int, now: float, why: str) -> None:
        self.valid_ticks[i] = 0
        self._rejected_now[i] = True
        self._rejected_at[i] = now
        self._rejected_why[i] = why

    def _silence_reason(self, i: int) -> str:
        """Why motor ``i`` has no valid reply: "replies <why>" when a reply of it was rejected since its last
        valid one (or within 0.1 s before), else "no reply"."""
        rejected, valid = self._rejected_at[i], self._last_valid_t[i]
        if rejected == rejected and not (valid == valid and rejected < valid - 0.1):
            return f"replies {self._rejected_why[i]}"
        return "no reply"

    def _untrusted(self, hold_ticks: int, now: float | None = None) -> list[tuple[int, str, bool]]:
        """(motor, reason, warming) for each motor with fewer than ``hold_ticks`` valid replies since it was
        last silent or rejected (a reply lost now and then does not start it over); ``warming``: it answers validly, just not long enough yet (a reply or two
        missing, nothing rejected since its last valid one, counts as warming too). Without the calibration the
        configuration needs, every motor ("not calibrated (run `beltarmd calibrate` ...)"; the whole reason is
        ``calibration_refusal``)."""
        if self._uncalibrated is not None:
            return [(i, self._uncalibrated, False) for i in range(self.n)]
        now = time.monotonic() if now is None else now
        out = []
        for i in range(self.n):
            ticks = int(self.valid_ticks[i])
            if ticks >= hold_ticks:
                continue
            rejected, valid = self._rejected_at[i], self._last_valid_t[i]
            if ticks > 0 or (valid == valid and self._missing_run[i] < SILENT_TICKS and not rejected >= valid):
                out.append((i, f"valid replies for {ticks} ticks only (needs {hold_ticks})", True))
            else:
                last = self._last_valid_t[i]
                ago = f" (the last valid one {now - last:.1f} s ago)" if last == last else " (none valid yet)"
                out.append((i, self._silence_reason(i) + ago, False))
        return out

    def health(self, hold_ticks: int) -> Health:
        """Per motor its trust against ``hold_ticks`` valid replies (``reason`` where it is not trusted), its
        present silence ("no reply" or "replies <why rejected>"), its last voltage and temperature; the
        buses' states; the counters (``stats``)."""
        untrusted = {i: (why, warming) for i, why, warming in self._untrusted(hold_ticks)}
        st, motors = self.state, []
        for i in range(self.n):
            reason, warming = untrusted.get(i, (None, False))
            voltage, temperature = float(st.voltage[i]), float(st.temperature[i])
            motors.append(MotorHealth(name=self.names[i], valid_ticks=int(self.valid_ticks[i]), reason=reason,
                                      warming=warming, silence=self._silence_reason(i),
                                      voltage_V=None if voltage != voltage else round(voltage, 2),
                                      temperature_C=None if temperature != temperature else temperature))
        return Health(motors=tuple(motors), buses=self._bus_states(), counters=self.stats.as_dict())

    def _name_length(self, wire: _Wire, i: int, dlc: int) -> None:
        """Name a reply length that does not match the motor's firmware, once per motor and length."""
        key = (wire.name, i, dlc)
        if key in self._length_named:
            return
        self._length_named.add(key)
        m = self.config.motors[i]
        variant = FIRMWARE_VARIANTS[self.config.motor_types[m.type].firmware]
        fits = VARIANT_BY_REPLY_BYTES.get(dlc)
        remedy = (f"set motor_types.{m.type}.firmware: {fits.name} ({fits.source}), or flash the motor "
                  f"with {variant.source}" if fits is not None else
                  f"no supported firmware sends {dlc} bytes; known: "
                  + ", ".join(v.describe() for v in FIRMWARE_VARIANTS.values()))
        log.warning("motor %s (bus %s, id %d) sends %d-byte replies, but its type %s names firmware %s: every "
                  "reply of it is rejected (stats.rejected_length). Remedy: %s", m.name, wire.name,
                  m.can_id, dlc, m.type, variant.describe(), remedy)

    def set_reach(self, reach_rad) -> None:
        """Reject replies whose |position| exceeds ``reach_rad`` (per motor, rad: what the joint stops allow,
        plus ``REACH_MARGIN_RAD``): the firmware wraps a position beyond P_MAX round to the other end."""
        self.reach_rad[:] = np.minimum(np.asarray(reach_rad, dtype=float) + REACH_MARGIN_RAD,
                                       [c.ranges.p_range[1] for c in self.codecs])

    def _set_off(self, wire: _Wire, off: bool) -> None:
        """The bus's state, and its motors' ``bus_off`` in the measurement (changed here only, at the change)."""
        wire.off = off
        for i in wire.indices:
            self.state.bus_off[i] = off

    def _mark_off(self, wire: _Wire) -> None:
        if not wire.off:
            self._set_off(wire, True)
            self.stats.bus_off[wire.name] += 1

    # ------------------------------------------------------------------ frames out
    def _send(self, wire: _Wire, msg: can.Message) -> None:
        try:
            wire.bus.send(msg, timeout=0.0)
        except can.CanOperationError as exc:
            code = getattr(exc, "error_code", None)
            if code == errno.ENOBUFS or "buffer full" in str(exc).lower():
                self.stats.enobufs[wire.name] += 1
            else:
                self.stats.send_errors[wire.name] += 1
                if code in (errno.ENETDOWN, errno.ENETUNREACH):
                    self._mark_off(wire)

    # ------------------------------------------------------------------ health and shutdown
    def _bus_states(self) -> dict[str, str]:
        """Per bus: "ok", "bus-off" (error frame or wire down), or "silent" (no frame for a while)."""
        now = time.monotonic()
        return {wire.name: "bus-off" if wire.off else
                ("silent" if now - wire.last_rx > self.silent_after_s else "ok") for wire in self._wires}

    @property
    def buses(self) -> dict[str, can.BusABC]:
        return {wire.name: wire.bus for wire in self._wires}

    def close(self) -> None:
        if self._owns_buses:
            for wire in self._wires:
                wire.bus.shutdown()
        self._wires = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
