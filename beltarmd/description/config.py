"""The arm description (``config/beltarm.yaml``): its schema, loading and cross-checks.

``load_config(path)`` returns an :class:`ArmConfig` or raises one :class:`ConfigError` that names the
file, line, key path and what was expected. The schema below holds every key's default; the validated
sections become the typed, frozen dataclasses of :mod:`beltarmd.description.sections` (``config.control``,
``config.motors[i]``, ...), built once. A modified config is a modified YAML or dict loaded again:
``load_config(path, overrides={"control": {"rate_hz": 500.0}})``.
"""
from __future__ import annotations

import copy
import hashlib
import json
import re
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

from ..errors import ConfigError
from ..control import FEEDBACKS
from ..joints import N_JOINTS
from ..planning import PROFILES
from .firmware import FIRMWARE_VARIANTS, derived_ranges
from . import sections as sec
from .sections import (AccessControlConfig, BeltChainConfig, BusConfig, CalibrationConfig, CanConfig,  # noqa: F401
                       ControlConfig, MotorConfig, MotorTypeConfig, PlanningConfig, RobotConfig, SafetyConfig,
                       SecurityConfig, SimConfig, SimFaultsConfig, TlsConfig, TransmissionConfig, ZenohConfig)
from .schema import (Bool, Checked, Context, Int, List, Map, Num, Spec, Str, Struct,
                     load_yaml_with_lines)

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "config" / "beltarm.yaml"


def _range_ok(v):
    return None if v[0] < v[1] else f"expected [min, max] with min < max, got {v}"


RANGE = Checked(List(Num(), length=2), _range_ok)
VEC4 = List(Num(), length=N_JOINTS)
VEC4_POS = List(Num(min=0.0, exclusive_min=True), length=N_JOINTS)
VEC4_NONNEG = List(Num(min=0.0), length=N_JOINTS)
ENDPOINT = Checked(Str(), lambda s: None if s == "local" or s.startswith(("tcp/", "tls/", "unixsock-stream/")) else
                   f"expected 'local' or a zenoh endpoint like 'tcp/127.0.0.1:7447', got {s!r}")

ROBOT = Struct({
    "urdf": Str(),
    "payload_kg": (Num(min=0.0), 1.0),
    "tool_frame": (Str(), "tool"),
    "ee_inertia_scale": (Num(min=0.0, exclusive_min=True), 10.0),
})

TRANSMISSION = Struct({
    "axes": Map(Str(), Str(choices=("pitch", "roll")), min_length=1),
    "bodies": Map(Int(min=1), Struct({"name": (Str(), ""), "on_body": Int(min=0), "axis": Str()}), min_length=1),
    "belts": List(Struct({"wheels": List(Int(min=0), length=2),
                          "teeth": List(Num(min=0.0, exclusive_min=True), length=2),
                          "carrier": Int(min=0)}), min_length=1),
    "bevel_differentials": (List(Struct({
        "carrier": Int(min=0), "inputs": List(Int(min=1), length=2), "cage": Int(min=1),
        "output": Int(min=1), "teeth_input": (Num(min=0.0, exclusive_min=True), 1.0),
        "teeth_output": (Num(min=0.0, exclusive_min=True), 1.0)})), list),
    "motor_bodies": List(Int(min=1), min_length=1),
    "joint_bodies": List(Int(min=1), min_length=1),
    "teeth": (Map(Str(), Num(min=0.0, exclusive_min=True)), dict),
})

class _OrNull(Spec):
    """``null`` (None) or a value of the inner spec."""

    def __init__(self, inner: Spec):
        self.inner = inner
        self.description = f"null or {inner.description}"

    def check(self, value, path, ctx):
        return None if value is None else self.inner.check(value, path, ctx)


STAGE = Struct({
    "kappa_N": Num(min=0.0, exclusive_min=True),
    "free_length_m": Num(min=0.0, exclusive_min=True),
    "r_in_m": (Num(min=0.0, exclusive_min=True), None),
    "r_out_m": (Num(min=0.0, exclusive_min=True), None),
})
BELT_CHAIN = Struct({"motor_radius_m": Num(min=0.0, exclusive_min=True),
                     "stages": List(STAGE, min_length=1)})

# A motor type: its firmware variant and the MIT ranges as the motor's flash names them (what its serial
# menu sets): P_MAX (P_MIN = -P_MAX), V_MAX (V_MIN = -V_MAX), KP_MAX, KD_MAX (the minima are 0), the torque
# range +-I_MAX KT GR (current limit A, torque constant Nm/A, gear ratio; or T_MAX where a firmware fixes it,
# CubeMars), and the CAN timeout after which the firmware zeros kp, kd and t_ff (0: never).
# ``load_config`` adds the derived ``p_range``, ``v_range``, ``kp_range``, ``kd_range``, ``t_range`` (what the
# codec maps onto the frame's integers) and ``reply_bytes``.
POS = Num(min=0.0, exclusive_min=True)
MOTOR_TYPE = Struct({
    "firmware": Str(choices=tuple(FIRMWARE_VARIANTS)),
    "P_MAX": POS, "V_MAX": POS, "KP_MAX": POS, "KD_MAX": POS,
    "I_MAX": (_OrNull(POS), None), "KT": (_OrNull(POS), None), "GR": (_OrNull(POS), None),
    "T_MAX": (_OrNull(POS), None),
    "can_timeout_s": (Num(min=0.0, max=2.5), 0.025),   # the firmware's CAN_TIMEOUT (bgkatz: 1000 cycles at 40 kHz)
})
MOTOR = Struct({
    "name": Str(),
    "bus": Str(),
    "can_id": Int(min=1, max=0xFF),     # a reply names its motor in one byte (bgkatz's menu: 0..127)
    "type": Str(),
    "torque_limit_Nm": Num(min=0.0, exclusive_min=True),
    "rotor_inertia_kgm2": (Num(min=0.0, exclusive_min=True), 1.2e-4),
    "viscous_friction_Nms": (Num(min=0.0), 1.0e-3),
    # +1: the motor turns as S says; -1: it is mounted or wired the other way (beltarmd calibrate checks it).
    # MotorBus multiplies commands and replies by it: mu = direction (reading - offset)
    "direction": (Checked(Int(min=-1, max=1), lambda v: None if v in (-1, 1) else f"expected 1 or -1, got {v}"), 1),
})
BUS = Struct({
    "interface": Str(choices=("virtual", "socketcan", "unixcan")),
    "channel": Str(),
    "bitrate": Int(min=10_000, max=8_000_000),
})

CONTROL = Struct({
    "rate_hz": (Num(min=1.0, max=10_000.0), 1000.0),
    "joint_lower_rad": VEC4,
    "joint_upper_rad": VEC4,
    "joint_stop_margin_rad": (Num(min=0.0), 0.1),   # the mechanical stops lie this far beyond the joint limits
    "max_velocity_rad_s": VEC4_POS,
    "max_acceleration_rad_s2": VEC4_POS,
    "max_jerk_rad_s3": VEC4_POS,
    "hold_kp_Nm_rad": VEC4_NONNEG,
    "hold_kd_Nms_rad": VEC4_NONNEG,
    "damping_kd_Nms_rad": VEC4_NONNEG,
    "trajectory_dir": (Str(), "trajectories"),
    "recording_dir": (Str(), "recordings"),      # the `record` query writes here only (bare names; not created)
    "extra_trajectory_dirs": (List(Str()), list),  # `run` may name files in these too (besides trajectory_dir)
    # the daemon (beltarmd.control, beltarmd.daemon); every key has a default
    "damping_time_s": (Num(min=0.0), 0.5),                          # FAULT: damping before motors off
    "deflection_compensation": (Bool(), True),                      # theta = S^-1 (mu - K_mu^-1 zeta)
    "filter_joint_weight": (VEC4_POS, lambda: [1.0] * N_JOINTS),    # W of the torque filter
    "filter_regularization": (Num(min=0.0), 1.0e-6),                # eps of the torque filter
    "torque_rate_limit_Nm_s": (_OrNull(Num(min=0.0, exclusive_min=True)), None),  # absent: no rate limit
    "realtime_priority": (Int(min=0, max=99), 80),                  # SCHED_FIFO priority; 0: don't ask
    "cpu": (Int(min=-1), -1),                                       # core to pin the loop to; -1: the last
    "lock_memory": (Bool(), True),                                  # mlockall where permitted
    "reply_timeout_s": (Num(min=0.0), 1.2e-3),                      # replies due this long after the send
    "spin_us": (Num(min=0.0, max=10_000.0), 250.0),                 # wake-up: sleep to this before the deadline, spin
    "send_phase_us": (Num(min=0.0, max=10_000.0), 300.0),           # the commands go out this long after the deadline
    "command_delay_ticks": (Int(min=0, max=10), 1),                 # transport delay the controller predicts
    "velocity_filter_hz": (Num(min=0.0), 50.0),                     # low-pass on theta_dot (0: off)
    "motor_damping_Nms_rad": (VEC4_NONNEG, lambda: [0.1] * N_JOINTS),  # MIT kd about S theta_dot_ref
    # MIT kp about the motor angle predicted at the command's time (0: none): what a command leaves behind
    # when the controller dies and the firmware has no CAN timeout is a hold there, not a runaway torque
    "motor_stiffness_Nm_rad": (VEC4_NONNEG, lambda: [2.0] * N_JOINTS),
    "tracking_feedback": (Str(choices=FEEDBACKS), "pd"),  # TRACKING: u_ff + which feedback
    "feedforward_correction": (Bool(), True),       # TRACKING: correct u_ff for the planner's model
    "tracking_feedforward": (Bool(), True),         # TRACKING: use u_ff (off: a PD-only baseline)
})

ZENOH = Struct({
    "mode": (Str(choices=("peer", "client", "router")), "peer"),
    "listen": (List(ENDPOINT), list),
    "connect": (List(ENDPOINT), list),
    "multicast_scouting": (Checked(Bool(), lambda v: "multicast scouting must stay off on this network"
                                   if v else None), False),
    "state_decimation": (Int(min=1, max=10_000), 1),
    "query_timeout_s": (Num(min=0.0, exclusive_min=True), 2.0),     # client side: wait for a reply
})

# the daemon's fault detection and goal policing (beltarmd.daemon); safe defaults, see the README
SAFETY = Struct({
    "missing_reply_ticks": (Int(min=1), 10),             # FAULT after this many ticks without a reply
    "missing_reply_time_s": (Num(min=0.0, exclusive_min=True), 0.02),  # ... spanning at least this long
    "max_reply_loss_fraction": (Num(min=0.0, max=1.0), 0.2),   # FAULT when a motor loses more replies ...
    "reply_loss_window_s": (Num(min=0.0, exclusive_min=True), 1.0),  # ... within a window this long
    "path_tolerance_rad": (Num(min=0.0, exclusive_min=True), 0.3),     # abort if |theta - ref| exceeds it ...
    "path_tolerance_action": (Str(choices=("hold", "fault")), "hold"),  # ... and HOLD there, or FAULT
    "goal_tolerance_rad": (Num(min=0.0, exclusive_min=True), 0.01),    # a goto counts as reached within it
    "goal_settle_time_s": (Num(min=0.0), 1.0),           # ... by this long after the move's end
    "overrun_streak_limit": (Int(min=1), 50),            # FAULT after this many missed deadlines in a row
    "client_liveliness": (Str(choices=("hold", "ignore")), "hold"),  # commanding client gone: stop, hold
    "goal_rate_limit_hz": (Num(min=0.0, exclusive_min=True), 50.0),  # goals (goto/run) faster are refused
    "query_rate_limit_hz": (Num(min=0.0, exclusive_min=True), 200.0),  # queries (all but estop) beyond: refused
    "client_query_rate_limit_hz": (Num(min=0.0, exclusive_min=True), 100.0),  # ... from one client id
    "max_motor_temperature_C": (Num(), 80.0),
    "enable_valid_reply_ticks": (Int(min=1), 50),   # enable only after every motor answered validly this many ticks
    "enable_wait_s": (Num(min=0.0, max=sec.ENABLE_WAIT_MAX_S), 2.0),   # an enable waits this long for those replies before refusing
})

# Planned goals (beltarmd.planning.profiles, the planner process): goto profiles energy/time
PLANNING = Struct({
    "default_profile": (Str(choices=PROFILES), "smooth"),   # a goto without profile
    "knot_s": (Num(min=0.0, exclusive_min=True, max=0.05), 0.016),   # iLQR knot spacing (s), the tick samples 1 ms
    # planning longer than this: budget_fallback (bound: sections.PLANNING_BUDGET_MAX_S)
    "time_budget_s": (Num(min=0.0, exclusive_min=True, max=sec.PLANNING_BUDGET_MAX_S), 0.5),
    "budget_fallback": (Str(choices=("smooth", "refuse")), "smooth"),   # ... the smooth move, or refuse the goal
    "time_margin": (Num(min=0.0, max=0.5), 0.1),   # time profile: this fraction of each motor's torque kept free
    # energy profile: weight of the motors' braking loss (J) in the iLQR refinement of the paper's plan, which
    # runs while the budget lasts (0: the paper's cost alone, about 3x faster to plan)
    "energy_loss_weight": (Num(min=0.0), 10.0),
})


# Who may move the arm (beltarmd.io.zenoh_security): mutual TLS and zenoh access control, both off by
# default (the daemon then listens on loopback only). Relative paths are relative to the config file.
_TLS_KEYS = ("root_ca_certificate", "certificate", "private_key")
SECURITY_TLS = Checked(Struct({k: (_OrNull(Str()), None) for k in _TLS_KEYS}),
                       lambda t: None if all(t[k] for k in _TLS_KEYS) or not any(t[k] for k in _TLS_KEYS)
                       else f"expected all of {list(_TLS_KEYS)} (mutual TLS) or none, got {t}")
SECURITY_ACCESS = Struct({
    "enabled": (Bool(), False),                  # zenoh ACL by certificate common name (needs tls)
    "operators": (List(Str()), list),            # CNs that may command (enable, goto, run, ...)
    "viewers": (List(Str()), list),              # CNs that may read state/status and estop
    "routers": (List(Str()), list),              # CNs of routers in front (they enforce the clients' rules)
})
SECURITY = Checked(Struct({
    "tls": (SECURITY_TLS, lambda: {k: None for k in _TLS_KEYS}),
    "access_control": (SECURITY_ACCESS, lambda: SECURITY_ACCESS.check({}, ("security", "access_control"),
                                                                       Context("", {}))),
    "allow_open": (Bool(), False),     # listen beyond loopback without access_control (anyone may command)
}), lambda s: "access_control.enabled needs tls (clients are told apart by their certificate's common name)"
    if s["access_control"]["enabled"] and not s["tls"]["certificate"] else None)


# CAN motor layer (beltarmd.io.can): the master id replies go to, bus-load thresholds, bus watchdog.
CAN = Struct({
    "reply_can_id": (Int(min=0, max=0x7FF), 0),          # MIT replies are sent to the master id
    "load_warn_fraction": (Num(min=0.0, exclusive_min=True), 0.7),   # worst-case load that warns
    "load_max_fraction": (Num(min=0.0, exclusive_min=True), 1.0),    # worst-case load that refuses to start
    "bus_silent_after_s": (Num(min=0.0, exclusive_min=True), 0.05),  # no frame for this long: bus "silent"
    "replies_truncated": (Bool(), True),   # the firmware truncates reply values: decode at the quantum's centre
})

# Simulated motors (beltarmd.sim): fault injection; every fault is off by default.
SIM_FAULTS = Struct({
    "drop_fraction": (Num(min=0.0, max=1.0), 0.0),          # replies dropped at random
    "delay_s": (Num(min=0.0, max=1.0), 0.0),                # every reply sent this much later
    "silent_motors": (List(Int(min=0, max=N_JOINTS - 1)), list),   # motor indices that stop answering
    "corrupt_fraction": (Num(min=0.0, max=1.0), 0.0),       # replies truncated or with a position jump
    "out_of_range_fraction": (Num(min=0.0, max=1.0), 0.0),  # replies with the position at the range rim
    "unknown_id_fraction": (Num(min=0.0, max=1.0), 0.0),    # replies carrying an id no motor has
    "bus_off": (List(Str()), list),                         # bus names that are off
    "blocked_joint": (_OrNull(Int(min=0, max=N_JOINTS - 1)), None),  # joint index held by the plant (FMU joint_blocked_i)
    "seed": (Int(min=0), 0),                                # of the fault draws: runs are repeatable
})
SIM = Struct({
    "fmu": (_OrNull(Str()), None),     # plant FMU (default: beltarmd.plant.ensure_fmu)
    "initial_joint_angles_rad": (VEC4, lambda: [0.0] * N_JOINTS),
    "temperature_C": (Num(min=-40.0, max=215.0), 30.0),     # reported by the simulated motors
    # the simulated firmware (beltarmd.sim.firmware): encoders with unknown single-turn offsets drawn from this
    # seed (null: they read the plant's motor angles, a calibrated arm), the voltage byte of 7-byte replies,
    # the torque field as the peak current since the last command (bgkatz-7)
    "encoder_offset_seed": (_OrNull(Int(min=0)), None),
    "supply_voltage_V": (Num(min=0.0, max=40.0), 24.0),
    "peak_current_torque": (Bool(), False),
    # motor indices whose simulated wiring is reversed (encoder and torque: a motor mounted the other way),
    # as a wiring error for beltarmd calibrate's direction check to find
    "flipped_motors": (List(Int(min=0, max=N_JOINTS - 1)), list),
    "faults": (SIM_FAULTS, lambda: SIM_FAULTS.check({}, ("sim", "faults"), Context("", {}))),
})

# The motors' calibration (beltarmd calibrate, beltarmd.description.calibration): the file it wrote, relative
# to this config; the daemon applies its encoder offsets. Needed (else enable is refused) on real buses and
# on a simulated arm whose encoders have unknown offsets (sim.encoder_offset_seed) or a reversed motor.
CALIBRATION = Struct({
    "file": (_OrNull(Str()), None),
    "reference_joint_angles_rad": (VEC4, lambda: [0.0] * N_JOINTS),   # the pose calibrate assumes: hanging
})

# The built-in motor types, as their flash names the ranges (beltarmd.io.can.firmware); the YAML may add more.
BUILTIN_MOTOR_TYPES = {
    # the arm's own motor: p +-25 rad (motor 1 turns 6 theta_1, up to 19.8 rad within the joint limits;
    # beltarmd check verifies), v +-200 rad/s (the paper trajectory drives m2 at 135 rad/s), torque
    # +-I_MAX KT GR = +-40 A x 0.2 Nm/A x 1 = +-8 Nm. CHOSEN: I_MAX 40 A and KT 0.2 Nm/A (not published).
    "beltarm-6nm": {"firmware": "bgkatz-7", "P_MAX": 25.0, "V_MAX": 200.0, "KP_MAX": 500.0, "KD_MAX": 5.0,
                    "I_MAX": 40.0, "KT": 0.2, "GR": 1.0, "T_MAX": None, "can_timeout_s": 0.025},
    # CubeMars AK80-6 (V2) in MIT mode: the firmware fixes p +-12.5, v +-50, kp 0..500, kd 0..5, t +-12
    "ak80-6-v2": {"firmware": "cubemars-8", "P_MAX": 12.5, "V_MAX": 50.0, "KP_MAX": 500.0, "KD_MAX": 5.0,
                  "I_MAX": None, "KT": None, "GR": None, "T_MAX": 12.0, "can_timeout_s": 0.025},
}
for _type in BUILTIN_MOTOR_TYPES.values():
    derived_ranges(_type)

SCHEMA = Struct({
    "arm_id": Checked(Str(), lambda s: None if s.replace("_", "").replace("-", "").isalnum()
                      else f"expected letters, digits, '-' or '_' (it is a zenoh key part), got {s!r}"),
    "robot": ROBOT,
    "transmission": TRANSMISSION,
    "belt_chains": List(BELT_CHAIN, length=N_JOINTS),
    "motor_types": (Map(Str(), MOTOR_TYPE), dict),
    "motors": List(MOTOR, length=N_JOINTS),
    "buses": Map(Str(), BUS, min_length=1),
    "control": CONTROL,
    "zenoh": (ZENOH, lambda: ZENOH.check({}, ("zenoh",), Context("", {}))),
    "safety": (SAFETY, lambda: SAFETY.check({}, ("safety",), Context("", {}))),
    "can": (CAN, lambda: CAN.check({}, ("can",), Context("", {}))),
    "sim": (SIM, lambda: SIM.check({}, ("sim",), Context("", {}))),
    "security": (SECURITY, lambda: SECURITY.check({}, ("security",), Context("", {}))),
    "planning": (PLANNING, lambda: PLANNING.check({}, ("planning",), Context("", {}))),
    "calibration": (CALIBRATION, lambda: CALIBRATION.check({}, ("calibration",), Context("", {}))),
})


@dataclass(frozen=True, eq=False)
class ArmConfig:
    """A validated arm description: one typed, frozen section per YAML section (defaults filled in)."""

    path: Path
    description_hash: str  # sha256 of the config and URDF texts: ties trajectory files to this arm
    arm_id: str
    robot: RobotConfig
    transmission: TransmissionConfig
    belt_chains: tuple[BeltChainConfig, ...]
    motor_types: Mapping[str, MotorTypeConfig]
    motors: tuple[MotorConfig, ...]
    buses: Mapping[str, BusConfig]
    control: ControlConfig
    zenoh: ZenohConfig
    safety: SafetyConfig
    can: CanConfig
    sim: SimConfig
    security: SecurityConfig
    planning: PlanningConfig
    calibration: CalibrationConfig
    _data: dict = field(repr=False)   # the validated dict: for the description hash and to send the config

    @classmethod
    def from_data(cls, path, data: dict, description_hash: str) -> "ArmConfig":
        """The config of a validated dict (``load_config``'s, or one sent across processes)."""
        return cls(path=Path(path), description_hash=description_hash, arm_id=data["arm_id"],
                   robot=sec.build(RobotConfig, data["robot"]),
                   transmission=sec.build(TransmissionConfig, data["transmission"]),
                   belt_chains=tuple(sec.build(BeltChainConfig, c) for c in data["belt_chains"]),
                   motor_types=types.MappingProxyType({k: sec.build(MotorTypeConfig, v)
                                                       for k, v in data["motor_types"].items()}),
                   motors=tuple(sec.build(MotorConfig, m) for m in data["motors"]),
                   buses=types.MappingProxyType({k: sec.build(BusConfig, v) for k, v in data["buses"].items()}),
                   control=sec.build(ControlConfig, data["control"]), zenoh=sec.build(ZenohConfig, data["zenoh"]),
                   safety=sec.build(SafetyConfig, data["safety"]), can=sec.build(CanConfig, data["can"]),
                   sim=sec.build(SimConfig, data["sim"]), security=sec.build(SecurityConfig, data["security"]),
                   planning=sec.build(PlanningConfig, data["planning"]),
                   calibration=sec.build(CalibrationConfig, data["calibration"]), _data=data)

    def _frame_fields(self) -> dict:
        """What ``beltarmd.daemon.frames`` sends of it: the validated dict (the receiver builds the sections)."""
        return {"path": self.path, "data": self._data, "description_hash": self.description_hash}

    @classmethod
    def _from_frame_fields(cls, path, data, description_hash) -> "ArmConfig":
        return cls.from_data(path, data, description_hash)

    def to_dict(self) -> dict:
        """The validated description as plain dicts and lists (a deep copy; defaults filled in)."""
        return copy.deepcopy(self._data)

    @property
    def urdf_path(self) -> Path:
        return (self.path.parent / self.robot.urdf).resolve()

    @property
    def trajectory_dir(self) -> Path:
        return (self.path.parent / self.control.trajectory_dir).resolve()

    @property
    def extra_trajectory_dirs(self) -> list[Path]:
        return [(self.path.parent / d).resolve() for d in self.control.extra_trajectory_dirs]

    @property
    def recording_dir(self) -> Path:
        return (self.path.parent / self.control.recording_dir).resolve()

    @property
    def calibration_file(self) -> Path | None:
        """``calibration.file`` (absolute: relative paths were resolved against the file naming them), or None."""
        name = self.calibration.file
        return None if name is None else (self.path.parent / name).resolve()

    @property
    def torque_limits_Nm(self) -> list[float]:
        return [m.torque_limit_Nm for m in self.motors]


def _cross_check(data: dict, ctx: Context) -> None:
    control = data["control"]
    period_us = 1e6 / control["rate_hz"]
    if control["send_phase_us"] > 0.5 * period_us:
        raise ctx.error(("control", "send_phase_us"), f"expected at most half the period ({0.5 * period_us:g} us at "
                        f"{control['rate_hz']:g} Hz: the replies need the rest), got {control['send_phase_us']:g}")
    for i, (lo, hi) in enumerate(zip(control["joint_lower_rad"], control["joint_upper_rad"])):
        if lo >= hi:
            raise ctx.error(("control", "joint_upper_rad", i),
                            f"expected upper limit > lower limit {lo}, got {hi}")
    seen: dict[tuple, int] = {}
    for i, motor in enumerate(data["motors"]):
        if motor["bus"] not in data["buses"]:
            raise ctx.error(("motors", i, "bus"), f"unknown bus {motor['bus']!r}; buses are {sorted(data['buses'])}")
        if motor["type"] not in data["motor_types"]:
            raise ctx.error(("motors", i, "type"),
                            f"unknown motor type {motor['type']!r}; known: {sorted(data['motor_types'])}")
        t_lo, t_hi = data["motor_types"][motor["type"]]["t_range"]
        if motor["torque_limit_Nm"] > min(-t_lo, t_hi):
            raise ctx.error(("motors", i, "torque_limit_Nm"),
                            f"expected at most the protocol's torque range {min(-t_lo, t_hi)} Nm, "
                            f"got {motor['torque_limit_Nm']}")
        timeout_s = data["motor_types"][motor["type"]]["can_timeout_s"]
        if 0 < timeout_s < 2 * period_us * 1e-6:
            raise ctx.error(("control", "rate_hz"),
                            f"expected a period under half of motor {motor['name']}'s CAN timeout "
                            f"(motor_types.{motor['type']}.can_timeout_s = {timeout_s:g} s): at "
                            f"{control['rate_hz']:g} Hz one missed deadline leaves it {2 * period_us * 1e-3:g} ms "
                            f"without a command and its firmware zeros kp, kd and torque (limp); raise the rate "
                            f"or the firmware's CAN_TIMEOUT")
        key = (motor["bus"], motor["can_id"])
        if key in seen:
            raise ctx.error(("motors", i, "can_id"),
                            f"CAN id {motor['can_id']} on bus {motor['bus']!r} is already used by motors[{seen[key]}]")
        seen[key] = i
    names = [m["name"] for m in data["motors"]]
    if len(set(names)) != len(names):
        raise ctx.error(("motors",), f"motor names must be unique, got {names}")
    for j, chain in enumerate(data["belt_chains"]):
        for i, stage in enumerate(chain["stages"][1:], start=1):
            if stage["r_in_m"] is None or stage["r_out_m"] is None:
                raise ctx.error(("belt_chains", j, "stages", i),
                                "stages after the first need r_in_m and r_out_m (the wheel between the belts)")


def _check_timeouts(config: ArmConfig, ctx: Context) -> None:
    """The waits that chain across the daemon's processes end before the gateway gives a query up."""
    for key, what, wait_s in ((("safety", "enable_wait_s"), "an enable", config.safety.enable_reply_timeout_s),
                              (("planning", "time_budget_s"), "a plan", config.planning.reply_timeout_s)):
        if wait_s >= sec.GATEWAY_REPLY_TIMEOUT_S:
            raise ctx.error(key, f"expected {what} to end ({wait_s:g} s) before the gateway answers a query as "
                            f"unknown ({sec.GATEWAY_REPLY_TIMEOUT_S:g} s)")


def description_hash(data: dict, urdf_text: str) -> str:
    """sha256 over what the dynamics depend on: URDF, robot, transmission, belt chains, torque limits.

    Trajectory files carry it; editing the daemon's control, zenoh or bus settings leaves it unchanged.
    """
    relevant = {key: data[key] for key in ("transmission", "belt_chains")}
    relevant["robot"] = {k: v for k, v in data["robot"].items() if k != "urdf"}  # its text counts, not its path
    relevant["torque_limits_Nm"] = [m["torque_limit_Nm"] for m in data["motors"]]
    blob = json.dumps(relevant, sort_keys=True, default=str) + "\0" + urdf_text
    return hashlib.sha256(blob.encode()).hexdigest()


def _deep_merge(base: dict, override: dict) -> dict:
    out = dict(base)
    for key, value in override.items():
        out[key] = _deep_merge(base[key], value) if isinstance(value, dict) and isinstance(base.get(key), dict) \
            else value
    return out


MAX_CONFIG_BYTES = 1 << 20            # an arm description is a few kB
_SECTION_LIKE = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,39}\Z")   # an unknown top-level key quoted (a typo) only if so


def _read_layers(path: Path, seen: tuple = ()) -> tuple[dict, Context]:
    """Read a config file; ``extends: OTHER.yaml`` makes it a set of overrides of OTHER (mappings merge,
    lists and values replace). Paths inside (robot.urdf, control.trajectory_dir) stay relative to the
    file that names them."""
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the arm description: {exc.strerror}") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{path}: larger than {MAX_CONFIG_BYTES} bytes: not an arm description")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not UTF-8 text: not an arm description") from None
    data, ctx = load_yaml_with_lines(text, str(path))
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ctx.error((), f"expected a mapping of sections, got {type(data).__name__}")
    sections = set(SCHEMA.fields) | {"extends"}
    if data and not sections & set(data):
        raise ConfigError(f"{path}: not an arm description (none of its top-level keys is one of "
                          f"{sorted(sections)}); its content is not shown")
    for k in data:
        if k not in sections and not (isinstance(k, str) and _SECTION_LIKE.match(k)):
            raise ctx.error((), "a top-level key that is not a section name (not shown); expected one of "
                                f"{sorted(sections)}")
    for section, key in (("robot", "urdf"), ("control", "trajectory_dir"), ("control", "recording_dir"),
                         ("calibration", "file")):
        value = data.get(section, {}).get(key) if isinstance(data.get(section), dict) else None
        if isinstance(value, str):
            data[section][key] = str((path.parent / value).resolve())
    lines = {k: (str(path), v) for k, v in ctx.lines.items()}
    if "extends" in data:
        base_name = data.pop("extends")
        if not isinstance(base_name, str):
            raise ctx.error(("extends",), f"expected the path of the config this one overrides, got {base_name!r}")
        base_path = (path.parent / base_name).resolve()
        if base_path in seen + (path,):
            raise ctx.error(("extends",), f"{base_path} extends itself (a cycle of extends)")
        base, base_ctx = _read_layers(base_path, seen + (path,))
        data = _deep_merge(base, data)
        lines = {**base_ctx.lines, **lines}
    return data, Context(str(path), lines)


def _fill_builtin_motor_types(data: dict) -> None:
    """``motor_types`` entries named like a built-in type override only the fields they give (a motor
    flashed with another CAN_TIMEOUT: ``{beltarm-6nm: {can_timeout_s: 0.25}}``); the rest is the built-in's."""
    types = data.get("motor_types")
    if not isinstance(types, dict):
        return
    for name, given in types.items():
        if name in BUILTIN_MOTOR_TYPES and isinstance(given, dict):
            builtin = BUILTIN_MOTOR_TYPES[name]
            types[name] = {**{k: builtin[k] for k in MOTOR_TYPE.fields}, **given}


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> ArmConfig:
    """Load and validate an arm description; also checks its URDF and structure matrix.

    ``overrides``: sections to merge over the file's (as ``extends`` does: mappings merge, lists and values
    replace), validated with it; the one way to build a modified config."""
    # Imported here: both build on the validated data (and the belt graph needs this module's errors).
    from .belt_graph import BeltGraph
    from .urdf import check_urdf

    path = Path(path or DEFAULT_CONFIG).resolve()
    data, ctx = _read_layers(path)
    if overrides:
        data = _deep_merge(data, json.loads(json.dumps(overrides)))
    _fill_builtin_motor_types(data)
    data = SCHEMA.check(data, (), ctx)
    data["motor_types"] = {**{k: dict(v) for k, v in BUILTIN_MOTOR_TYPES.items()}, **data["motor_types"]}
    for name, motor_type in data["motor_types"].items():
        problem = derived_ranges(motor_type)      # adds p_range ... t_range, reply_bytes
        if problem:
            raise ctx.error(("motor_types", name), problem)
    _cross_check(data, ctx)
    graph = BeltGraph.from_config(sec.build(TransmissionConfig, data["transmission"]), ctx)
    if len(graph.joint_bodies) != N_JOINTS or len(graph.motor_bodies) != N_JOINTS:
        raise ctx.error(("transmission",), f"expected {N_JOINTS} motor_bodies and {N_JOINTS} joint_bodies")
    graph.structure_matrix()  # raises a ConfigError naming the routing when S is singular
    urdf_path = (path.parent / data["robot"]["urdf"]).resolve()
    urdf_text = check_urdf(urdf_path, data["robot"]["tool_frame"])
    config = ArmConfig.from_data(path, data, description_hash(data, urdf_text))
    _check_timeouts(config, ctx)
    return config
