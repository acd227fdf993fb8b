"""The simulator's ground truth on zenoh: ``beltarm/<arm_id>/sim/truth``.

Payload: 25 little-endian float64 (200 bytes), encoding ``application/octet-stream;beltarm.sim.truth.v1``:
``time`` (s, plant time), ``joint_angle[4]`` (rad), ``joint_velocity[4]`` (rad/s), ``belt_torque[4]`` (Nm),
``motor_angle[4]`` (rad), ``motor_velocity[4]`` (rad/s), ``motor_torque[4]`` (Nm, applied). Published once
every ``sim.truth_decimation`` plant steps. :func:`decode_truth` turns a payload back into a dict.
"""
from __future__ import annotations

import numpy as np

FIELDS = (("time", 1), ("joint_angle", 4), ("joint_velocity", 4), ("belt_torque", 4), ("motor_angle", 4),
          ("motor_velocity", 4), ("motor_torque", 4))
N_VALUES = sum(n for _, n in FIELDS)
SCHEMA = "beltarm.sim.truth.v1"


def truth_key(arm_id: str) -> str:
    return f"beltarm/{arm_id}/sim/truth"


def decode_truth(payload) -> dict:
    """dict of floats / arrays from a truth payload (bytes or a zenoh ZBytes)."""
    raw = payload.to_bytes() if hasattr(payload, "to_bytes") else bytes(payload)
    values = np.frombuffer(raw, dtype="<f8")
    if values.size != N_VALUES:
        raise ValueError(f"truth payload: expected {N_VALUES} float64, got {len(raw)} bytes")
    out, k = {}, 0
    for name, n in FIELDS:
        out[name] = float(values[k]) if n == 1 else values[k:k + n].copy()
        k += n
    return out
