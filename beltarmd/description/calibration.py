"""The motors' calibration file: written by ``beltarmd calibrate``, named by ``calibration.file``, applied by MotorBus.

A motor's encoder reads its single-turn angle plus an unknown zero (the flash's M_ZERO, or the seeded
offsets of the simulated firmware), made multi-turn from power-up. The file states per motor the offset
that makes the readings the motor angles of the description::

    mu = direction * (reading - offset_rad)

``offset_rad`` is the reading a power-up at the reference pose (``calibration.reference_joint_angles_rad``,
the arm hanging at theta = 0) gives, less ``direction * (S theta_ref)``: it holds for every power-up in that
pose (the firmware starts its turn count there the same way each time). ``single_turn_offset_rad`` is the
encoder's zero as a rotor angle in [0, 2 pi) (what the firmware's single-turn angle reads at mu = 0).

Format (YAML)::

    beltarmd_calibration: 1
    arm_id: arm1
    config_hash: <sha256 of what the offsets depend on: calibration_hash>
    date: 2026-12-21T13:00:00Z
    reference_joint_angles_rad: [0.0, 0.0, 0.0, 0.0]
    motors:
      m1: {offset_rad: -1.234, single_turn_offset_rad: 5.049, direction: 1}

The daemon refuses to enable motors that need a calibration (:func:`calibration_needed`) without a file
that matches the configuration (:func:`read_calibration`), naming what to run.
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from .sections import plain

FORMAT_VERSION = 1
SIMULATED_INTERFACES = ("unixcan", "virtual")


def calibration_needed(config) -> str | None:
    """Why this arm's motors need a calibration before they may be enabled, or None (a simulated arm whose
    encoders read the plant's motor angles and whose motors are wired as configured). Real buses: any but
    ``unixcan``, ``virtual`` and socketcan on a ``vcan`` channel (Linux's virtual CAN: the HIL VM's)."""
    real = [name for name, b in config.buses.items() if b.interface not in SIMULATED_INTERFACES
            and not (b.interface == "socketcan" and b.channel.startswith("vcan"))]   # vcan: Linux's virtual CAN
    if real:
        return f"bus(es) {', '.join(real)} are real CAN ({config.buses[real[0]].interface})"
    sim = config.sim
    if sim.encoder_offset_seed is not None:
        return "the simulated encoders have unknown offsets (sim.encoder_offset_seed)"
    if sim.flipped_motors:
        names = [config.motors[i].name for i in sim.flipped_motors]
        return f"the simulated motor(s) {', '.join(names)} are wired the other way round (sim.flipped_motors)"
    return None


def calibration_hash(config) -> str:
    """sha256 over what the offsets depend on: the motors (name, bus, id, type, direction), their types'
    encoder scale (P_MAX, GR), the transmission (S), the reference pose and, on a simulated arm, its
    encoders and wiring (the simulated hardware)."""
    types = config.motor_types
    relevant = {
        "motors": [{k: getattr(m, k) for k in ("name", "bus", "can_id", "type", "direction")} for m in config.motors],
        "encoders": [[types[m.type].P_MAX, types[m.type].encoder_gear_ratio] for m in config.motors],
        "transmission": plain(config.transmission),
        "reference_joint_angles_rad": list(config.calibration.reference_joint_angles_rad),
        "sim": {k: plain(getattr(config.sim, k)) for k in ("encoder_offset_seed", "flipped_motors")},
    }
    return hashlib.sha256(json.dumps(relevant, sort_keys=True, default=str).encode()).hexdigest()


@dataclass(frozen=True)
class Calibration:
    """What :func:`read_calibration` found: the offsets (rad, config order; None: zeros), or the ``problem``
    (short, per motor) that keeps the motors from being enabled, and ``remedy`` (what to run)."""

    offset_rad: np.ndarray | None
    problem: str | None = None
    remedy: str = ""
    file: Path | None = None

    @property
    def refusal(self) -> str | None:
        """The problem with its remedy, or None."""
        return None if self.problem is None else f"{self.problem}; {self.remedy}"


def read_calibration(config) -> Calibration:
    """The calibration of ``config``'s motors. A ``calibration.file`` that is set must exist and match the
    configuration (its ``config_hash``); without one the offsets are zeros, which only an arm that needs no
    calibration (:func:`calibration_needed`) may use."""
    path = config.calibration_file
    needed = calibration_needed(config)
    remedy = (f"run `beltarmd calibrate --config {config.path}` with the arm hanging at the reference pose "
              f"(calibration.reference_joint_angles_rad), then set calibration.file to the file it writes")
    if path is None:
        if needed is None:
            return Calibration(None)
        return Calibration(None, f"not calibrated: {needed}, and calibration.file is not set", remedy)
    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as exc:
        return Calibration(None, f"not calibrated: calibration file {path} cannot be read ({exc})", remedy, path)
    if not isinstance(data, dict) or data.get("beltarmd_calibration") != FORMAT_VERSION \
            or not isinstance(data.get("motors"), dict):
        return Calibration(None, f"not calibrated: {path} is not a beltarmd calibration file "
                                 f"(version {FORMAT_VERSION})", remedy, path)
    if data.get("config_hash") != calibration_hash(config):
        return Calibration(None, f"not calibrated: calibration file {path} (of {data.get('date')}) was made for "
                                 f"another configuration (motors, directions, transmission, reference pose or the "
                                 f"simulated encoders changed since)", remedy, path)
    offsets = []
    for m in config.motors:
        entry = data["motors"].get(m.name)
        value = entry.get("offset_rad") if isinstance(entry, dict) else None
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            return Calibration(None, f"not calibrated: calibration file {path}: motors.{m.name}.offset_rad is "
                                     f"missing or not a number", remedy, path)
        offsets.append(float(value))
    return Calibration(np.array(offsets), file=path)


def write_calibration(path, config, offset_rad, single_turn_offset_rad, date: str) -> Path:
    """Write the calibration file (module docstring) for ``config``; returns its path."""
    path = Path(path)
    data = {"beltarmd_calibration": FORMAT_VERSION, "arm_id": config.arm_id,
            "config_hash": calibration_hash(config), "date": date,
            "reference_joint_angles_rad": [float(x) for x in config.calibration.reference_joint_angles_rad],
            "motors": {m.name: {"offset_rad": float(offset_rad[i]),
                                   "single_turn_offset_rad": float(single_turn_offset_rad[i]),
                                   "direction": m.direction}
                       for i, m in enumerate(config.motors)}}
    header = (f"# beltarmd calibration of arm {config.arm_id} (beltarmd calibrate, {date}); mu = direction * "
              f"(reading - offset_rad).\n# Valid for this configuration only (config_hash) and for motors powered "
              f"up at the reference pose.\n")
    path.write_text(header + yaml.safe_dump(data, sort_keys=False, default_flow_style=None))
    return path
