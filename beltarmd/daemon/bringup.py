"""``beltarmd probe`` and ``beltarmd calibrate``: bringing the motors up, safe by construction.

``beltarmd probe [--config FILE] [--json] [--sim auto|on|off]``: who answers on which bus. Each motor gets
exit-motor-mode frames (FF..FD: the firmware answers every frame, and applies no torque after it) a few
times; per motor the reply length and the firmware variant that sends it (``description.firmware``), the
encoder reading (as the encoder gives it, times ``motors[].direction``; no calibration applied), velocity,
voltage (7-byte replies) or temperature (8-byte), and per bus its state and error counters. ``--json`` ends
with one line ``{"motors": [{"name", "bus", "can_id", "answers", "reply_bytes", "variant",
"configured_variant", "position_rad", "velocity_rad_s", "voltage_V", "temperature_C", "reason"}], "buses":
{name: {"state", "error_frames", "bus_off", "unknown_id", "rejected_length", "enobufs", "send_errors"}}, "ok"}``.
Exit status 0: every motor answered validly; 1: some did not (named, with the reason); 2: the
configuration does not load or a bus cannot be opened.

``beltarmd calibrate [--config FILE] [--json] [--output PATH] [--sim auto|on|off]``, with the arm hanging
still at the reference pose (``calibration.reference_joint_angles_rad``, theta = 0: the links vertical;
the simulated arm starts at ``sim.initial_joint_angles_rad``, zeros by default):

1. **Still**: zero commands with the motors off for ``STILL_TICKS``; the readings must not move by more
   than ``STILL_RAD`` (else: the arm is not at rest, nothing is written).
2. **Direction check**, one motor at a time, in motor mode with kp = 0: a torque pulse of
   ``PULSE_TORQUE_FRACTION`` of its torque limit, light damping ``KD_PULSE`` on every motor, until that
   motor has turned ``PULSE_MOTION_RAD`` or ``PULSE_MAX_TICKS`` passed; then each motor back to its reading
   at the pose with a soft spring about its own encoder (``KP_RETURN``, which is stable whichever way a motor
   is mounted: its encoder and its torque turn together) and damping ``KD_BRAKE``, until the arm is still. Any motor more than ``ABORT_RAD`` from where it started ends the check at once (motors
   off; nothing is written). A motor's own encoder and torque turn together, so a motor mounted or wired
   the other way round shows only in how the OTHER motors move with it: each pulse's motion of all four
   motors is compared with the model's, S M(theta_ref)^-1 S^T (joint inertia plus the rotors reflected
   through S), for each assignment of signs, the fewest flips winning where the signs fit alike (flipping
   every motor cannot be told apart at the hanging pose). A flipped motor is named with the fix
   ("motor m3 turns the other way: set motors[2].direction: -1"); nothing is written then.
3. **Offsets**: offset_i = reading_i - direction_i (S theta_ref)_i, with the reading's turn count the one a
   power-up at the reference pose gives (bgkatz ``position_sensor.c``: the first single-turn angle lies in
   (-3 pi/2, pi/2]): the file holds for every power-up in that pose, whenever the motors were powered
   (``beltarmd.description.calibration``). A motor whose single-turn angle at the pose lies within
   ``WRAP_MARGIN_RAD`` of the power-up wrap is warned about (a power-up slightly off the pose reads a turn off).
4. The calibration file (``--output``, default ``calibration.file`` or ``<config>.calibration.yaml``
   beside the config). ``--json`` ends with ``{"motors": [{"name", "offset_rad", "single_turn_offset_rad",
   "direction", "direction_ok", "reading_rad", "pulse_motion_rad"}], "file": PATH or null, "consistency",
   "warnings", "errors", "ok"}``. Exit status 0 written, 1 refused, 2 does not load.

On a configuration whose buses are all ``unixcan`` (the default) both start the simulated arm first, as
the daemon does (:class:`~beltarmd.sim.process.SimProcess`, without a zenoh session), its encoders with
their unknown offsets (``sim.encoder_offset_seed``) and its wiring (``sim.flipped_motors``).
"""
from __future__ import annotations

import argparse
import itertools
import json
import logging
import math
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from ..cli.common import closed_pipe_quiet
from ..description.firmware import FIRMWARE_VARIANTS, VARIANT_BY_REPLY_BYTES
from ..errors import BeltarmError

log = logging.getLogger(__name__)

PROBE_ROUNDS = 3             # exit-motor-mode frames per motor
PROBE_WAIT_S = 0.05          # how long each round waits for the replies
STILL_TICKS = 200            # calibrate: ticks of zero commands, motors off, before reading the pose
STILL_RAD = 0.01             # ... within which every reading must stay (motor side)
PULSE_TORQUE_FRACTION = 0.05  # of motors[].torque_limit_Nm: 0.3 Nm on the 6 Nm motors
PULSE_MOTION_RAD = 0.05      # a pulse ends once its motor turned this far ...
PULSE_MAX_TICKS = 300        # ... or after this many ticks
KD_PULSE = 0.005             # Nm s/rad on every motor during a pulse
KD_BRAKE = 0.05              # Nm s/rad on every motor after it, until still ...
KP_RETURN = 0.5              # ... and Nm/rad about its reading at the pose
BRAKE_STILL_RAD_S = 0.05     # still: every motor slower than this ...
BRAKE_STILL_TICKS = 20       # ... for this many ticks in a row
BRAKE_MAX_TICKS = 1500
ABORT_RAD = 0.5              # any motor this far from where the check started: abort, motors off
SILENT_TICKS = 50            # a motor without a valid reply this many ticks in a row: abort
MIN_CONSISTENCY = 0.5        # the direction check's fit (1: as the model predicts) below which it is inconclusive
WRAP_MARGIN_RAD = 0.2        # rotor angle: warn when the pose's single-turn angle lies this near the power-up wrap
TWO_PI = 2.0 * math.pi


class BringUpError(BeltarmError):
    """The bring-up stopped (motors off): what happened."""


class Session:
    """The motors for the bring-up commands: a MotorBus in the encoder frame (no calibration offsets), and
    the simulated arm started first when ``sim`` (as the daemon starts it). ``tick`` paces commands at the
    loop's rate; ``close`` turns the motors off."""

    def __init__(self, config, sim: bool = False, fmu=None, bus=None):
        from ..io.can.motors import MotorBus
        self.config = config
        self.sim = None
        self.period_s = config.control.period_s
        self.reply_wait_s = config.control.read_wait_s
        self._next = time.monotonic()
        self.bus = bus
        self._owns_bus = bus is None
        try:
            if bus is None:
                if sim:
                    from ..sim.process import SimProcess
                    self.sim = SimProcess(config, fmu=fmu, zenoh=False, stdout=2)   # stdout: our JSON
                    self.sim.wait_ready()
                self.bus = MotorBus(config, check_load=False, encoder_frame=True)
        except BaseException:
            self.close()
            raise
        self.n = self.bus.n

    def tick(self, kp=None, kd=None, t_ff=None, p_des=None):
        """One command to every motor (v_des 0), the replies collected; paced at ``control.rate_hz``."""
        z = np.zeros(self.n)
        self.bus.send_commands(z if p_des is None else p_des, z, z if kp is None else kp, z if kd is None else kd,
                               z if t_ff is None else t_ff)
        state = self.bus.read(time.monotonic() + self.reply_wait_s)
        self._next = max(self._next + self.period_s, time.monotonic())
        delay = self._next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        return state

    def special(self, kind: str, wait_s: float = PROBE_WAIT_S):
        (self.bus.enable if kind == "enter" else self.bus.disable)()
        return self.bus.read(time.monotonic() + wait_s)

    def close(self) -> None:
        if self.bus is not None and self._owns_bus:
            try:
                self.bus.disable()
                self.bus.read(time.monotonic() + 0.01)
            finally:
                self.bus.close()
        self.bus = None
        if self.sim is not None:
            self.sim.close()
            self.sim = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _finite(x):
    return None if x != x else round(float(x), 6)


# ---------------------------------------------------------------------- probe
def probe(session: Session) -> dict:
    """The report of ``beltarmd probe`` (module docstring)."""
    config, bus = session.config, session.bus
    n = session.n
    bus.last_reply_bytes[:] = [None] * n          # what answers now
    valid = np.zeros(n, dtype=bool)
    last = {k: np.full(n, np.nan) for k in ("position", "velocity", "voltage", "temperature")}
    for _ in range(PROBE_ROUNDS):
        state = session.special("exit")
        for i in np.flatnonzero(state.fresh):
            valid[i] = True
            for k in last:
                last[k][i] = getattr(state, k)[i]
    motors = []
    health = bus.health(1)
    for i, m in enumerate(config.motors):
        configured = config.motor_types[m.type].firmware
        got = bus.last_reply_bytes[i]
        variant = VARIANT_BY_REPLY_BYTES.get(got) if got is not None else None
        reason = None
        if got is None:
            reason = "no reply"
        elif got != FIRMWARE_VARIANTS[configured].reply_bytes:
            fits = f"the {variant.name} firmware's length ({variant.source}): set motor_types.{m.type}.firmware: " \
                   f"{variant.name}" if variant is not None else "no supported firmware sends that"
            reason = f"replies of {got} bytes, not the {FIRMWARE_VARIANTS[configured].reply_bytes} of firmware " \
                     f"{configured}; {fits}"
        elif not valid[i]:
            reason = health.motors[i].silence
        motors.append({"name": m.name, "bus": m.bus, "can_id": m.can_id, "answers": got is not None,
                       "valid": bool(valid[i]), "reply_bytes": got, "variant": None if variant is None else variant.name,
                       "configured_variant": configured, "position_rad": _finite(last["position"][i]),
                       "velocity_rad_s": _finite(last["velocity"][i]), "voltage_V": _finite(last["voltage"][i]),
                       "temperature_C": _finite(last["temperature"][i]), "reason": reason})
    buses = {name: {"state": health.buses.get(name), **{k: health.counters[k][name] for k in (
        "error_frames", "bus_off", "unknown_id", "rejected_length", "enobufs", "send_errors")}}
             for name in config.buses}
    return {"config": str(config.path), "motors": motors, "buses": buses,
            "ok": all(m["reason"] is None for m in motors)}


# ---------------------------------------------------------------------- calibrate
def motion_model(arm, theta_ref) -> np.ndarray:
    """S M^-1 S^T at ``theta_ref``: the motors' accelerations per motor torque from rest (M: the joint
    inertia with the rotors reflected through S, S^T J S)."""
    import pinocchio as pin
    M = pin.crba(arm.model, arm.model.createData(), np.asarray(theta_ref, dtype=float))
    M = np.triu(M) + np.triu(M, 1).T
    S = arm.structure_matrix
    J = np.diag([m.rotor_inertia_kgm2 for m in arm.config.motors])
    return S @ np.linalg.solve(M + S.T @ J @ S, S.T)


def diagnose_directions(motion: np.ndarray, torque_sign: np.ndarray, model: np.ndarray) -> tuple[np.ndarray, float]:
    """(sign per motor: -1 where the motor turns the other way than configured, the fit in [-1, 1]).

    ``motion[j]``: the motors' motion (configured frame) during motor j's pulse of sign ``torque_sign[j]``.
    For each assignment of signs s, the motion s * motion[j] is compared (cosine) with the model's
    s_j torque_sign[j] model[:, j]; the best mean wins, the fewest flips among equals."""
    n = len(torque_sign)
    best, best_fit = None, -np.inf
    for signs in sorted(itertools.product((1, -1), repeat=n), key=lambda s: s.count(-1)):
        s = np.array(signs, dtype=float)
        fit = 0.0
        for j in range(n):
            measured, expected = s * motion[j], s[j] * torque_sign[j] * model[:, j]
            norm = np.linalg.norm(measured) * np.linalg.norm(expected)
            fit += float(measured @ expected / norm) if norm > 0 else 0.0
        if fit / n > best_fit + 1e-9:
            best, best_fit = s, fit / n
    return best, best_fit


def _still(session: Session, ticks: int, what: str):
    """Zero commands (motors off or limp) for ``ticks``: the readings (ticks, n); BringUpError if a motor is silent."""
    readings = np.full((ticks, session.n), np.nan)
    silent = np.zeros(session.n, dtype=np.int64)
    for k in range(ticks):
        state = session.tick()
        readings[k] = np.where(state.fresh, state.position, np.nan)
        silent = np.where(state.fresh, 0, silent + 1)
        _check_silent(session, silent, what)
    return readings


def _check_silent(session, silent, what):
    for i in np.flatnonzero(silent >= SILENT_TICKS):
        raise BringUpError(f"{what}: motor {session.bus.names[i]}: {session.bus.health(1).motors[i].silence} for "
                           f"{silent[i]} ticks (run `beltarmd probe`)")


def direction_check(session: Session, reference: np.ndarray) -> np.ndarray:
    """The pulses of the module docstring, the motors in motor mode, off again at the end (also on an error);
    returns each pulse's motion of every motor (n, n), configured frame."""
    n, limits = session.n, np.array(session.config.torque_limits_Nm)
    motion = np.zeros((n, n))
    kd_pulse, kd_brake, kp_return = np.full(n, KD_PULSE), np.full(n, KD_BRAKE), np.full(n, KP_RETURN)
    silent = np.zeros(n, dtype=np.int64)
    position = reference.copy()

    def step(kd, t_ff=None, p_des=None, kp=None):
        state = session.tick(kd=kd, t_ff=t_ff, p_des=p_des, kp=kp)
        silent[:] = np.where(state.fresh, 0, silent + 1)
        _check_silent(session, silent, "direction check")
        position[:] = np.where(state.fresh, state.position, position)
        far = np.abs(position - reference)
        if far.max() > ABORT_RAD:
            i = int(far.argmax())
            raise BringUpError(f"direction check aborted: motor {session.bus.names[i]} moved {far[i]:.2f} rad "
                               f"(more than {ABORT_RAD} rad); motors off. Is the arm free to hang, the "
                               f"configuration this arm's?")
        return state

    session.special("enter")
    try:
        for j in range(n):
            start = position.copy()
            t_ff = np.zeros(n)
            t_ff[j] = PULSE_TORQUE_FRACTION * limits[j]
            for _ in range(PULSE_MAX_TICKS):
                step(kd_pulse, t_ff)
                if abs(position[j] - start[j]) >= PULSE_MOTION_RAD:
                    break
            motion[j] = position - start
            still = 0
            for _ in range(BRAKE_MAX_TICKS):
                state = step(kd_brake, p_des=reference, kp=kp_return)
                still = still + 1 if np.abs(state.velocity).max() < BRAKE_STILL_RAD_S else 0
                if still >= BRAKE_STILL_TICKS:
                    break
    finally:
        session.special("exit")
    return motion


def reference_offsets(config, reading, theta_ref) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(offset_rad, single_turn_offset_rad, single-turn angle at the pose) per motor from the readings
    (configured frame, no offsets) at the reference pose (module docstring, step 3)."""
    from ..description.belt_graph import BeltGraph
    S = BeltGraph.from_config(config.transmission).structure_matrix()
    mu_ref = S @ np.asarray(theta_ref, dtype=float)
    types = config.motor_types
    offset, single_turn, angle = (np.zeros(len(reading)) for _ in range(3))
    for i, m in enumerate(config.motors):
        d, gr = m.direction, types[m.type].encoder_gear_ratio
        raw = d * reading[i]                               # as the encoder gives it
        a = math.fmod(gr * raw, TWO_PI)
        a += TWO_PI if a < 0 else 0.0                      # the single-turn angle at the pose, [0, 2 pi)
        first = a - (TWO_PI if a > math.pi / 2 else 0.0)  # what a power-up here reads: (-3 pi/2, pi/2]
        offset[i] = first / gr - d * mu_ref[i]
        single_turn[i] = math.fmod(gr * (raw - d * mu_ref[i]), TWO_PI) % TWO_PI
        angle[i] = a
    return offset, single_turn, angle


def calibrate(session: Session, arm, output: Path | None = None) -> dict:
    """Steps 1-4 of the module docstring; the report (``file``: the path written, or None)."""
    config = session.config
    theta_ref = np.asarray(config.calibration.reference_joint_angles_rad, dtype=float)
    names = session.bus.names
    report = {"config": str(config.path), "motors": [], "file": None, "consistency": None, "warnings": [],
              "errors": [], "ok": False}
    try:
        session.special("exit")
        readings = _still(session, STILL_TICKS, "reading the reference pose")
        tail = readings[STILL_TICKS // 2:]
        spread = np.nanmax(readings, axis=0) - np.nanmin(readings, axis=0)
        if (spread > STILL_RAD).any():
            i = int(spread.argmax())
            raise BringUpError(f"the arm is not at rest: motor {names[i]} moved {spread[i]:.3f} rad while the "
                               f"motors were off (let it hang still at the reference pose)")
        reading = np.nanmean(tail, axis=0)
        motion = direction_check(session, reading)
    except BringUpError as exc:
        report["errors"].append(str(exc))
        return report
    model = motion_model(arm, theta_ref)
    signs, fit = diagnose_directions(motion, np.ones(session.n), model)
    report["consistency"] = round(fit, 3)
    offset, single_turn, angle = reference_offsets(config, reading, theta_ref)
    for i, m in enumerate(config.motors):
        report["motors"].append({"name": m.name, "offset_rad": float(offset[i]),
                                 "single_turn_offset_rad": float(single_turn[i]), "direction": m.direction,
                                 "direction_ok": bool(signs[i] > 0), "reading_rad": float(reading[i]),
                                 "pulse_motion_rad": [round(float(x), 5) for x in motion[i]]})
        if signs[i] < 0:
            report["errors"].append(f"motor {m.name} turns the other way: set motors[{i}].direction: "
                                    f"{-m.direction} (then calibrate again)")
        wrap = abs(angle[i] - math.pi / 2)
        if min(wrap, TWO_PI - wrap) < WRAP_MARGIN_RAD:
            report["warnings"].append(
                f"motor {m.name}: at the reference pose its encoder's single-turn angle ({angle[i]:.2f} rad) lies "
                f"within {WRAP_MARGIN_RAD} rad of the power-up wrap (pi/2): a power-up slightly off the pose reads "
                f"a turn off; set the motor's zero elsewhere (bgkatz menu: z) and calibrate again")
    if fit < MIN_CONSISTENCY:
        report["errors"].append(f"the direction check is inconclusive: the motors' motion fits the model only "
                                f"{fit:.2f} (1 = as predicted): check the transmission and that the arm hangs free")
    if report["errors"]:
        return report
    from ..description.calibration import write_calibration
    path = Path(output) if output is not None else (
        config.calibration_file or config.path.with_name(f"{config.path.stem}.calibration.yaml"))
    date = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    report["file"] = str(write_calibration(path, config, offset, single_turn, date))
    if config.calibration_file is None or config.calibration_file != path.resolve():
        report["warnings"].append(f"set calibration.file: {path.resolve()} in {config.path}: the daemon loads it "
                                  f"from there")
    report["ok"] = True
    return report


# ---------------------------------------------------------------------- the commands
def _parser(name: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"beltarmd {name}", description=description)
    p.add_argument("--config", help="arm description YAML (default: config/beltarm.yaml)")
    p.add_argument("--json", action="store_true", help="end with the report as one JSON line")
    p.add_argument("--sim", choices=("auto", "on", "off"), default="auto",
                   help="start the simulated arm first (auto: when every bus is 'unixcan', as the daemon)")
    p.add_argument("--fmu", help="plant FMU for the simulated arm (default: built from the description)")
    return p


def _session(args, config) -> Session:
    sim = args.sim == "on" or (args.sim == "auto" and
                               all(b.interface == "unixcan" for b in config.buses.values()))
    return Session(config, sim=sim, fmu=args.fmu)


def _print_probe(report: dict) -> None:
    for m in report["motors"]:
        head = f"motor {m['name']} (bus {m['bus']}, id {m['can_id']}): "
        if m["reason"] is not None:
            print(head + m["reason"])
            continue
        extra = (f", {m['voltage_V']:.1f} V" if m["voltage_V"] is not None else "") + \
                (f", {m['temperature_C']:.0f} C" if m["temperature_C"] is not None else "")
        print(head + f"answers, {m['reply_bytes']}-byte replies ({m['variant']}), encoder {m['position_rad']:+.4f} rad, "
                     f"{m['velocity_rad_s']:+.2f} rad/s{extra}")
    for name, b in report["buses"].items():
        print(f"bus {name}: {b['state']}, " + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in b.items() if k != "state"))


def _run(argv, name, description, work, printer, extra=None) -> int:
    from ..description.config import load_config
    p = _parser(name, description)
    if extra is not None:
        extra(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(name)s %(levelname)s %(message)s")
    try:
        config = load_config(args.config)
        with _session(args, config) as session:
            report = work(args, config, session)
    except BeltarmError as exc:
        if args.json:
            print(json.dumps({"config": args.config, "ok": False, "errors": [str(exc)], "motors": []}))
        print(f"beltarmd {name}: error: {exc}", file=sys.stderr)
        return 2
    if not args.json:
        printer(report)
    for w in report.get("warnings", []):
        print(f"warning: {w}", file=sys.stderr)
    for e in report.get("errors", []):
        print(f"error: {e}", file=sys.stderr)
    if args.json:
        print(json.dumps(report))
    return 0 if report["ok"] else 1


@closed_pipe_quiet
def probe_main(argv=None) -> int:
    """``beltarmd probe`` (module docstring); returns the exit status."""
    def work(args, config, session):
        report = probe(session)
        for m in report["motors"]:
            if m["reason"] is not None:
                print(f"error: motor {m['name']} (bus {m['bus']}, id {m['can_id']}): {m['reason']}", file=sys.stderr)
        return report
    return _run(sys.argv[1:] if argv is None else list(argv), "probe", "which motors answer on which bus",
                work, _print_probe)


def _print_calibration(report: dict) -> None:
    for m in report["motors"]:
        print(f"motor {m['name']}: offset {m['offset_rad']:+.5f} rad (single-turn zero {m['single_turn_offset_rad']:.4f} "
              f"rad), direction {m['direction']:+d} {'ok' if m['direction_ok'] else 'WRONG'}")
    if report["consistency"] is not None:
        print(f"direction check: the motion fits the model {report['consistency']:.2f} (1 = as predicted)")
    print(f"wrote {report['file']}" if report["file"] else "nothing written")


@closed_pipe_quiet
def calibrate_main(argv=None) -> int:
    """``beltarmd calibrate`` (module docstring); returns the exit status."""
    def extra(p):
        p.add_argument("--output", help="the calibration file to write (default: calibration.file, or "
                                        "<config>.calibration.yaml beside the config)")

    def work(args, config, session):
        from ..model.arm import load_arm
        return calibrate(session, load_arm(config), args.output)
    return _run(sys.argv[1:] if argv is None else list(argv), "calibrate",
                "encoder offsets and motor directions, from the arm hanging at the reference pose", work,
                _print_calibration, extra)
