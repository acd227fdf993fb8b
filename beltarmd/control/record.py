"""The tick record: one preallocated record per tick, the loop's input and the controller's output.

Ruckig's InputParameter/OutputParameter discipline applied to our own core: the loop writes what it
measured into the record (motor state, freshness, the simulator's truth when it has it, the tick's time),
:meth:`beltarmd.control.controller.Controller.step` reads those fields and writes its outputs into the
record (joint state, reference, desired joint torques, the full MIT command of every motor, mode, flags),
the goal supervisor the goal's id, the motor bus encodes the command fields of all motors in one pass, the loop adds its timings, and
the state message published over zenoh is the record's bytes. ``status``, the recorder, the cosim log and
the HIL checks read the same fields (:data:`TICK_DTYPE` by name, or :class:`TickRecord`'s views).

Why a numpy structured array (one buffer, fixed little-endian layout, :data:`TICK_DTYPE`) and not a set
of separate arrays or a Python object: the bytes on the wire are the record itself (no encoding step, no
per-field copy), a reader in any language decodes it from the offsets in the table of
``beltarmd.io.zenoh_interface``; every field is a numpy view made once (:class:`TickRecord`), so the loop and
the controller compute *into* the record with ``out=`` arguments and nothing is allocated per tick.
Floats are float64 where the controller computes on them (no conversion, no loss), float32 for the
timings and the motors' temperature and voltage. The controller's outputs are consecutive rows
(:data:`OUTPUT_ROWS`), so the controller hands them over with one block copy.
"""
from __future__ import annotations

import numpy as np

from ..joints import N_JOINTS

N_MOTORS = N_JOINTS     # four motors drive the four joints through the belts (S is square)

# flags (bits of the ``flags`` field)
FLAG_LIMIT_ACTIVE = 1      # the torque filter had a bound active (controller)
FLAG_FAULT = 2             # a fault is latched (controller)
FLAG_MOTORS_ON = 4         # the motors are enabled on the bus (loop)
FLAG_REPLY_MISSING = 8     # a motor's reply was missing this tick (loop)
FLAG_TRUTH = 16            # joint_angle_true holds the simulator's truth of this tick (loop)
FLAG_ENABLE = 32           # the controller wants the motors enabled (FAULT: while it damps)
CONTROLLER_FLAGS = FLAG_LIMIT_ACTIVE | FLAG_FAULT | FLAG_ENABLE

# the controller's outputs, in this order, one (4,) float64 row each: Controller.step copies them as a block
OUTPUT_ROWS = ("joint_angle", "joint_velocity", "joint_angle_pred",
               "reference_joint_angle", "reference_joint_velocity", "reference_joint_acceleration",
               "joint_torque_cmd",
               "motor_angle_cmd", "motor_velocity_cmd", "motor_kp", "motor_kd", "motor_torque_cmd")
# the MIT command (p_des, v_des, kp, kd, t_ff per motor): the last five output rows
COMMAND_ROWS = OUTPUT_ROWS[-5:]

_V = (N_MOTORS,)
TICK_DTYPE = np.dtype(
    [("stamp_ns", "<u8"), ("seq", "<u4"), ("tick", "<u4"), ("mode", "u1"), ("flags", "u1"), ("goal_id", "<u2"),
     ("motor_fresh", "u1", _V), ("motor_error", "i1", _V), ("overruns", "<u4"), ("time_s", "<f8"),
     # measured (the loop)
     ("motor_angle", "<f8", _V), ("motor_velocity", "<f8", _V), ("motor_torque", "<f8", _V),
     ("joint_angle_true", "<f8", _V)]
    + [(name, "<f8", _V) for name in OUTPUT_ROWS]
    + [("motor_temperature", "<f4", _V), ("motor_voltage", "<f4", _V),
       # timings (the loop)
       ("jitter_us", "<f4"), ("compute_us", "<f4"), ("jitter_p99_us", "<f4"), ("compute_p99_us", "<f4"),
       ("tick_rate_hz", "<f4"), ("overrun_streak", "<u4")])
assert TICK_DTYPE.itemsize == 608

# what each field means (units), for the recorder's JSON schema and the documentation
FIELD_DOC = {
    "stamp_ns": "CLOCK_MONOTONIC of the tick's deadline (ns)", "seq": "publication counter (a jump: a lost message)",
    "tick": "loop tick number", "mode": "0 DISABLED, 1 HOLD, 2 MOVING, 3 TRACKING, 4 FAULT",
    "flags": "bit 0 torque limit active, 1 fault latched, 2 motors on, 3 a motor reply missing, "
             "4 truth valid, 5 the controller wants the motors on",
    "goal_id": "latest accepted goto/run (0: none)", "motor_fresh": "1 where the motor replied this tick",
    "motor_error": "error code of the motor's last reply (-1: unknown)", "overruns": "deadlines missed so far",
    "time_s": "controller time (s): periods since the first deadline, missed ones too",
    "motor_angle": "mu (rad), a missing reply extrapolated", "motor_velocity": "mu_dot (rad/s)",
    "motor_torque": "zeta measured (Nm)", "joint_angle_true": "the simulator's theta (rad) when flag 4",
    "joint_angle": "theta (rad)", "joint_velocity": "theta_dot (rad/s)",
    "joint_angle_pred": "theta predicted where the command acts (rad)",
    "reference_joint_angle": "theta_ref (rad), the reference at time_s + the lookahead",
    "reference_joint_velocity": "theta_dot_ref (rad/s)", "reference_joint_acceleration": "theta_ddot_ref (rad/s^2)",
    "joint_torque_cmd": "tau desired before the torque filter (Nm)",
    "motor_angle_cmd": "MIT p_des (rad)", "motor_velocity_cmd": "MIT v_des (rad/s)", "motor_kp": "MIT kp (Nm/rad)",
    "motor_kd": "MIT kd (Nms/rad)", "motor_torque_cmd": "MIT t_ff: zeta commanded (Nm)",
    "motor_temperature": "C (nan: not reported)", "motor_voltage": "V (nan: not reported)",
    "jitter_us": "wake-up after the deadline (us)", "compute_us": "state in -> commands ready, this tick (us)",
    "jitter_p99_us": "running p99 (us)", "compute_p99_us": "running p99 (us)",
    "tick_rate_hz": "ticks executed per second, over the last second", "overrun_streak": "deadlines missed in a row",
}
assert set(FIELD_DOC) == set(TICK_DTYPE.names)


class TickRecord:
    """One :data:`TICK_DTYPE` record and a numpy view per field (made once; writing a view writes the record).

    Vector fields are (4,) views (``rec.motor_angle``); scalar fields are (1,) views (``rec.flags[0]``).
    ``outputs``: the controller's rows as one (12, 4) view; ``command``: the MIT command as (5, 4)
    (p_des, v_des, kp, kd, t_ff rows).
    """

    def __init__(self):
        self.buffer = np.zeros(1, TICK_DTYPE)
        for name in TICK_DTYPE.names:
            view = self.buffer[name]
            setattr(self, name, view[0] if TICK_DTYPE[name].shape else view)
        self.motor_temperature[:] = np.nan
        self.motor_voltage[:] = np.nan
        self.outputs = self._rows(OUTPUT_ROWS)
        self.command = self._rows(COMMAND_ROWS)

    def _rows(self, names):
        first = TICK_DTYPE.fields[names[0]][1]
        for k, name in enumerate(names):   # consecutive rows: one block
            assert TICK_DTYPE.fields[name][1] == first + 8 * N_MOTORS * k
        return np.ndarray((len(names), N_MOTORS), "<f8", self.buffer.data, first)

    def tobytes(self) -> bytes:
        return self.buffer.tobytes()

    def snapshot(self) -> np.void:
        """A copy of the record now (for readers in other threads)."""
        return self.buffer.copy()[0]


def decode(payload) -> np.void:
    """A record from its bytes (``numpy.frombuffer``), ValueError when the length is not the record's."""
    if len(payload) != TICK_DTYPE.itemsize:
        raise ValueError(f"tick record has {len(payload)} bytes, expected {TICK_DTYPE.itemsize}")
    return np.frombuffer(payload, TICK_DTYPE)[0]
