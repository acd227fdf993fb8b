"""The tick's records, one writer each, and the state message assembled from them.

Per tick the data flows through preallocated records, each written by one part alone and read by the
others (as ruckig's InputParameter/OutputParameter: a part's inputs are other parts' outputs):

==================  =====================================================  ==========================================
record              written by                                             read by
==================  =====================================================  ==========================================
``Measurement``     the hardware's ``read`` (``beltarmd.io.hardware``)       the loop's state-in, the fault monitor
:class:`MotorState` the loop's state-in: the replies corrected (a missing    the estimator, the fault monitor, the
                    one extrapolated, each motor's sampling skew taken out), state message
                    its own flags (motors on, a reply missing)
:class:`Estimate`   the estimator, in ``Controller.estimate``               the law, the state message
:class:`Command`    the law, in ``Controller.control``: reference, desired  the motor bus (the MIT block), the loop
                    joint torques, the MIT command, mode, the law's flags  (enable wish, FAULT), the fault monitor
                                                                           (the mode last commanded), the message
:class:`Timing`     the loop: the tick's stamp, number, time and timings    the estimator (time), the state message
==================  =====================================================  ==========================================

The goal id is the goal supervisor's (``GoalSupervisor.goal_id``); the simulator's truth for lock-step run
reports is an input of the law of its own (``Controller.estimate(..., truth=)``), in no record.

The state message published over zenoh (:data:`STATE_DTYPE`, :class:`StateMessage`) is an interface of its
own, versioned (:data:`STATE_VERSION`, its first field) and documented in docs/interface.md: the publisher
assembles it from the four records with one block copy each (their wire fields are consecutive in both, in
the same order) plus its header (version, mode, the combined flags, seq) and the goal id. ``status``, the
recorder, the viewer, ``beltarm plot``, the HIL checks and the campaign read it by field name.

Why numpy structured buffers and not separate arrays or Python objects: each record is one small buffer of
fixed little-endian layout, so the state message is a few block copies (no per-field encoding), and every
field is a numpy view made once, so the loop and the law compute *into* the records with ``out=``
arguments and nothing is allocated per tick. Floats are float64 where the law computes on them (no
conversion, no loss), float32 for the timings and the motors' temperature and voltage.
"""
from __future__ import annotations

import numpy as np

from ..joints import N_JOINTS

N_MOTORS = N_JOINTS     # four motors drive the four joints through the belts (S is square)

# flags: each writer's bits in its own record's ``flags``; the state message's ``flags`` is their union
FLAG_LIMIT_ACTIVE = 1      # the torque filter had a bound active (Command, the law)
FLAG_FAULT = 2             # a fault is latched (Command, the law)
FLAG_MOTORS_ON = 4         # the motors are enabled on the bus (MotorState, the loop)
FLAG_REPLY_MISSING = 8     # a motor's reply was missing this tick (MotorState, the loop)
FLAG_ENABLE = 32           # the law wants the motors enabled (FAULT: while it damps) (Command, the law)
COMMAND_FLAGS = FLAG_LIMIT_ACTIVE | FLAG_FAULT | FLAG_ENABLE
MOTOR_STATE_FLAGS = FLAG_MOTORS_ON | FLAG_REPLY_MISSING

_V = (N_MOTORS,)
_F8 = lambda name: (name, "<f8", _V)   # noqa: E731

TIMING_DTYPE = np.dtype(
    [("stamp_ns", "<u8"), ("tick", "<u4"), ("overruns", "<u4"), ("time_s", "<f8"),
     ("jitter_us", "<f4"), ("compute_us", "<f4"), ("jitter_p99_us", "<f4"), ("compute_p99_us", "<f4"),
     ("tick_rate_hz", "<f4"), ("overrun_streak", "<u4")])
ESTIMATE_ROWS = ("joint_angle", "joint_velocity", "joint_angle_pred")
ESTIMATE_DTYPE = np.dtype([_F8(name) for name in ESTIMATE_ROWS] + [("time_s", "<f8")])   # (time_s: not on the wire)
# the law's output rows, in this order, one (4,) float64 row each (the law copies them as one block)
COMMAND_ROWS = ("reference_joint_angle", "reference_joint_velocity", "reference_joint_acceleration",
                "joint_torque_cmd",
                "motor_angle_cmd", "motor_velocity_cmd", "motor_kp", "motor_kd", "motor_torque_cmd")
# the MIT command (p_des, v_des, kp, kd, t_ff per motor): the last five rows
MIT_ROWS = COMMAND_ROWS[-5:]
COMMAND_DTYPE = np.dtype([_F8(name) for name in COMMAND_ROWS] + [("mode", "u1"), ("flags", "u1"), ("events", "u1")])
MOTOR_STATE_DTYPE = np.dtype(
    [_F8("motor_angle"), _F8("motor_velocity"), _F8("motor_torque"),
     ("motor_temperature", "<f4", _V), ("motor_voltage", "<f4", _V),
     ("motor_fresh", "u1", _V), ("motor_error", "i1", _V), ("flags", "u1")])

# the state message, version STATE_VERSION: header, then each record's wire fields as one block, then the goal id
STATE_VERSION = 3
_HEADER = [("version", "<u2"), ("mode", "u1"), ("flags", "u1"), ("seq", "<u4")]
_WIRE_BLOCKS = (TIMING_DTYPE.names, ESTIMATE_ROWS, COMMAND_ROWS, MOTOR_STATE_DTYPE.names[:-1])   # (flags: header)
STATE_DTYPE = np.dtype(
    _HEADER
    + [(name, TIMING_DTYPE.fields[name][0].str) for name in TIMING_DTYPE.names]
    + [_F8(name) for name in ESTIMATE_ROWS + COMMAND_ROWS]
    + [(name,) + ((MOTOR_STATE_DTYPE[name].base.str, _V)) for name in MOTOR_STATE_DTYPE.names[:-1]]
    + [("goal_id", "<u2")])
assert STATE_DTYPE.itemsize == 578
MODE_OFFSET = STATE_DTYPE.fields["mode"][1]

# what each field of the state message means (units): the one place, for docs/interface.md's table, the
# recorder's JSON schema and the viewer
FIELD_DOC = {
    "version": f"the state message's layout version ({STATE_VERSION}; a reader refuses another)",
    "mode": "0 DISABLED, 1 HOLD, 2 MOVING, 3 TRACKING, 4 FAULT (the law's)",
    "flags": "bit 0 torque limit active, 1 fault latched, 5 the controller wants the motors on (the law's); "
             "bit 2 motors on, 3 a motor reply missing (the loop's)",
    "seq": "publication counter (a jump: a lost message)",
    "stamp_ns": "CLOCK_MONOTONIC of the tick's deadline (ns)", "tick": "loop tick number",
    "overruns": "deadlines missed so far",
    "time_s": "controller time (s): periods since the first deadline, missed ones too",
    "jitter_us": "wake-up after the deadline (us)", "compute_us": "state in -> commands ready, this tick (us)",
    "jitter_p99_us": "running p99 (us)", "compute_p99_us": "running p99 (us)",
    "tick_rate_hz": "ticks executed per second, over the last second", "overrun_streak": "deadlines missed in a row",
    "joint_angle": "theta (rad)", "joint_velocity": "theta_dot (rad/s)",
    "joint_angle_pred": "theta predicted where the command acts (rad)",
    "reference_joint_angle": "theta_ref (rad), the reference at time_s + the lookahead",
    "reference_joint_velocity": "theta_dot_ref (rad/s)", "reference_joint_acceleration": "theta_ddot_ref (rad/s^2)",
    "joint_torque_cmd": "tau desired before the torque filter (Nm)",
    "motor_angle_cmd": "MIT p_des (rad)", "motor_velocity_cmd": "MIT v_des (rad/s)", "motor_kp": "MIT kp (Nm/rad)",
    "motor_kd": "MIT kd (Nms/rad)", "motor_torque_cmd": "MIT t_ff: zeta commanded (Nm)",
    "motor_angle": "mu (rad), a missing reply extrapolated", "motor_velocity": "mu_dot (rad/s)",
    "motor_torque": "zeta measured (Nm)",
    "motor_temperature": "C (nan: not reported)", "motor_voltage": "V (nan: not reported)",
    "motor_fresh": "1 where the motor replied this tick",
    "motor_error": "error code of the motor's last reply (-1: unknown)",
    "goal_id": "latest accepted goto/run (0: none; the goal supervisor's)",
}
assert set(FIELD_DOC) == set(STATE_DTYPE.names)


class _Record:
    """One structured element of ``DTYPE`` and a numpy view per field (made once; writing a view writes the
    record). Vector fields are (4,) views (``rec.motor_angle``), scalar fields (1,) views (``rec.flags[0]``)."""

    DTYPE: np.dtype

    def __init__(self):
        self.buffer = np.zeros(1, self.DTYPE)
        for name in self.DTYPE.names:
            view = self.buffer[name]
            setattr(self, name, view[0] if self.DTYPE[name].shape else view)
        self.bytes = self.buffer.view(np.uint8)     # (itemsize,): the record's bytes, for block copies

    def rows(self, names) -> np.ndarray:
        """Consecutive (4,) float64 fields ``names`` as one (len, 4) view."""
        first = self.DTYPE.fields[names[0]][1]
        for k, name in enumerate(names):
            assert self.DTYPE.fields[name][1] == first + 8 * N_MOTORS * k, name
        return np.ndarray((len(names), N_MOTORS), "<f8", self.buffer.data, first)

    def snapshot(self) -> np.void:
        """A copy of the record now."""
        return self.buffer.copy()[0]


class Timing(_Record):
    """The tick's stamp, number, controller time and the loop's timings (the loop alone writes it)."""

    DTYPE = TIMING_DTYPE


class MotorState(_Record):
    """The motors' state as the loop corrected it from the hardware's Measurement (a missing reply
    extrapolated, the sampling skew taken out), the motors' freshness, errors, temperature, voltage, and the
    loop's flags (FLAG_MOTORS_ON, FLAG_REPLY_MISSING). The loop's state-in alone writes it."""

    DTYPE = MOTOR_STATE_DTYPE

    def __init__(self):
        super().__init__()
        self.motor_temperature[:] = np.nan
        self.motor_voltage[:] = np.nan


class Estimate(_Record):
    """The joint state: theta, theta_dot, and theta predicted where the command acts, at the tick's
    controller time ``time_s`` (the estimator alone writes it, in ``Controller.estimate``); ``all_rows``:
    the three rows as one (3, 4) view."""

    DTYPE = ESTIMATE_DTYPE

    def __init__(self):
        super().__init__()
        self.all_rows = self.rows(ESTIMATE_ROWS)


class Command(_Record):
    """What the law decided this tick (the mode's law and the controller, in ``Controller.control``): the
    reference, the desired joint torques, the MIT command of every motor, the mode, the law's flags
    (FLAG_LIMIT_ACTIVE, FLAG_FAULT, FLAG_ENABLE) and its events for the goal supervisor (``EVENT_*`` of
    :mod:`beltarmd.control.laws`; not on the wire). ``all_rows``: the nine rows as one (9, 4) view; ``mit``: the MIT command as
    (5, 4) (p_des, v_des, kp, kd, t_ff rows), what the motor bus encodes."""

    DTYPE = COMMAND_DTYPE

    def __init__(self):
        super().__init__()
        self.all_rows = self.rows(COMMAND_ROWS)
        self.mit = self.rows(MIT_ROWS)


class StateMessage(_Record):
    """The state message (:data:`STATE_DTYPE`, version :data:`STATE_VERSION`), one preallocated buffer the
    publisher assembles from the records it is bound to (:meth:`assemble`: one block copy per record, the
    header's fields, the goal id; nothing allocated). Made without records, it is a message whose fields
    are written directly (a test's or a tool's made-up states)."""

    DTYPE = STATE_DTYPE

    def __init__(self, timing: Timing | None = None, motors: MotorState | None = None,
                 estimate: Estimate | None = None, command: Command | None = None):
        super().__init__()
        self.version[0] = STATE_VERSION
        self._motors, self._command = motors, command
        self._blocks = []                       # (destination, source) byte views, made once
        records = (timing, estimate, command, motors)
        for record, names in zip(records if None not in records else (), _WIRE_BLOCKS):
            dtype = record.DTYPE
            start, stop = dtype.fields[names[0]][1], dtype.fields[names[-1]][1] + dtype[names[-1]].itemsize
            at = STATE_DTYPE.fields[names[0]][1]
            for name in names:                  # the same fields, in the same order, the same types
                assert STATE_DTYPE[name] == dtype[name], name
                assert STATE_DTYPE.fields[name][1] - at == dtype.fields[name][1] - start, name
            self._blocks.append((self.bytes[at:at + stop - start], record.bytes[start:stop]))

    def assemble(self, goal_id: int) -> "StateMessage":
        """The message of this tick: the records' blocks, the law's mode, both writers' flags, the next
        ``seq``, the supervisor's ``goal_id``."""
        for destination, source in self._blocks:
            np.copyto(destination, source)
        self.mode[0] = self._command.mode[0]
        self.flags[0] = self._command.flags[0] | self._motors.flags[0]
        self.seq[0] += 1
        self.goal_id[0] = goal_id
        return self

    def tobytes(self) -> bytes:
        return self.buffer.tobytes()


def decode(payload) -> np.void:
    """A state message from its bytes (``numpy.frombuffer``); ValueError naming both when its size or its
    version is not this layout's."""
    size = len(payload)
    version = int.from_bytes(bytes(payload[:2]), "little") if size >= 2 else None
    if size != STATE_DTYPE.itemsize or version != STATE_VERSION:
        raise ValueError(f"state message of version {version} and {size} bytes: this reader decodes version "
                         f"{STATE_VERSION} of {STATE_DTYPE.itemsize} bytes")
    return np.frombuffer(payload, STATE_DTYPE)[0]


def field_table() -> str:
    """The state message's fields as docs/interface.md's Markdown table (offset, bytes, type, field, meaning)."""
    kinds = {"u": "uint", "i": "int", "f": "float"}
    lines = ["| offset | bytes | type | field | meaning |", "| --- | --- | --- | --- | --- |"]
    for name in STATE_DTYPE.names:
        dtype, offset = STATE_DTYPE.fields[name]
        base = f"{kinds[dtype.base.kind]}{8 * dtype.base.itemsize}"
        kind = f"{dtype.shape[0]} x {base}" if dtype.shape else base
        lines.append(f"| {offset} | {dtype.itemsize} | {kind} | `{name}` | {FIELD_DOC[name]} |")
    return "\n".join(lines) + "\n"
