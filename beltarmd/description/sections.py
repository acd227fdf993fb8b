"""The arm description's sections as typed, frozen dataclasses, built once by ``load_config``.

``config.control.rate_hz``, ``config.motors[0].name``, ``config.motor_types["beltarm-6nm"].t_range``: each
section of ``config/beltarm.yaml`` is one class below, with one field per schema key (lists are tuples,
mappings read-only). The schema (``beltarmd.description.config``) holds the defaults and the validation; a
class holds no defaults of its own, and :func:`build` refuses a dict whose keys are not exactly its fields.
Values computed from others (the loop period, the timeouts that must stay below another's) are properties.
"""
from __future__ import annotations

import dataclasses
import types
import typing
from typing import Mapping

# The timeouts the daemon's processes chain: the gateway answers a query the control process left this
# long as 'unknown'; everything the daemon waits for within one query must end before it.
GATEWAY_REPLY_TIMEOUT_S = 10.0
PLANNER_REPLY_MARGIN_S = 2.0      # a plan not back within planning.time_budget_s + this: the planner is stuck
ENABLE_REPLY_MARGIN_S = 1.0       # an enable's reply may take safety.enable_wait_s + this
PLANNING_BUDGET_MAX_S = 5.0       # the schema's bound on planning.time_budget_s
ENABLE_WAIT_MAX_S = 5.0           # the schema's bound on safety.enable_wait_s (clients wait that much longer)
READ_WAIT_MIN_S = 5e-4            # bring-up reads wait at least this long for replies ...
READ_WAIT_MAX_PERIODS = 0.9       # ... and at most this fraction of a period
assert PLANNING_BUDGET_MAX_S + PLANNER_REPLY_MARGIN_S < GATEWAY_REPLY_TIMEOUT_S
assert ENABLE_WAIT_MAX_S + ENABLE_REPLY_MARGIN_S < GATEWAY_REPLY_TIMEOUT_S


def _section(cls):
    return dataclasses.dataclass(frozen=True, slots=True)(cls)


@_section
class RobotConfig:
    urdf: str
    payload_kg: float
    tool_frame: str
    ee_inertia_scale: float


@_section
class BevelDifferentialConfig:
    carrier: int
    inputs: tuple[int, ...]
    cage: int
    output: int
    teeth_input: float
    teeth_output: float


@_section
class BeltConfig:
    wheels: tuple[int, ...]
    teeth: tuple[float, ...]
    carrier: int


@_section
class BodyConfig:
    name: str
    on_body: int
    axis: str


@_section
class TransmissionConfig:
    axes: Mapping[str, str]
    bodies: Mapping[int, BodyConfig]
    belts: tuple[BeltConfig, ...]
    bevel_differentials: tuple[BevelDifferentialConfig, ...]
    motor_bodies: tuple[int, ...]
    joint_bodies: tuple[int, ...]
    teeth: Mapping[str, float]


@_section
class BeltStageConfig:
    kappa_N: float
    free_length_m: float
    r_in_m: float | None
    r_out_m: float | None


@_section
class BeltChainConfig:
    motor_radius_m: float
    stages: tuple[BeltStageConfig, ...]


@_section
class MotorTypeConfig:
    firmware: str
    P_MAX: float
    V_MAX: float
    KP_MAX: float
    KD_MAX: float
    I_MAX: float | None
    KT: float | None
    GR: float | None
    T_MAX: float | None
    can_timeout_s: float
    # derived from the above by load_config (beltarmd.description.firmware.derived_ranges): the codec's ranges
    p_range: tuple[float, float]
    v_range: tuple[float, float]
    kp_range: tuple[float, float]
    kd_range: tuple[float, float]
    t_range: tuple[float, float]
    reply_bytes: int

    @property
    def encoder_gear_ratio(self) -> float:
        """Rotor turns per output turn as the firmware divides its encoder angle (GR; 1 where the type has
        none): a single-turn encoder repeats every 2 pi / GR of output angle."""
        return self.GR or 1.0


@_section
class MotorConfig:
    name: str
    bus: str
    can_id: int
    type: str
    torque_limit_Nm: float
    rotor_inertia_kgm2: float
    viscous_friction_Nms: float
    direction: int


@_section
class BusConfig:
    interface: str
    channel: str
    bitrate: int


@_section
class ControlConfig:
    rate_hz: float
    joint_lower_rad: tuple[float, ...]
    joint_upper_rad: tuple[float, ...]
    joint_stop_margin_rad: float
    max_velocity_rad_s: tuple[float, ...]
    max_acceleration_rad_s2: tuple[float, ...]
    max_jerk_rad_s3: tuple[float, ...]
    hold_kp_Nm_rad: tuple[float, ...]
    hold_kd_Nms_rad: tuple[float, ...]
    damping_kd_Nms_rad: tuple[float, ...]
    trajectory_dir: str
    recording_dir: str
    extra_trajectory_dirs: tuple[str, ...]
    damping_time_s: float
    deflection_compensation: bool
    filter_joint_weight: tuple[float, ...]
    filter_regularization: float
    torque_rate_limit_Nm_s: float | None
    realtime_priority: int
    cpu: int
    lock_memory: bool
    reply_timeout_s: float
    spin_us: float
    send_phase_us: float
    command_delay_ticks: int
    velocity_filter_hz: float
    motor_damping_Nms_rad: tuple[float, ...]
    motor_stiffness_Nm_rad: tuple[float, ...]
    tracking_feedback: str
    feedforward_correction: bool
    tracking_feedforward: bool

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def read_wait_s(self) -> float:
        """How long a bring-up read waits for replies: reply_timeout_s, within [READ_WAIT_MIN_S, 0.9 period]."""
        return min(max(self.reply_timeout_s, READ_WAIT_MIN_S), READ_WAIT_MAX_PERIODS * self.period_s)


@_section
class ZenohConfig:
    mode: str
    listen: tuple[str, ...]
    connect: tuple[str, ...]
    multicast_scouting: bool
    state_decimation: int
    query_timeout_s: float


@_section
class SafetyConfig:
    missing_reply_ticks: int
    missing_reply_time_s: float
    max_reply_loss_fraction: float
    reply_loss_window_s: float
    path_tolerance_rad: float
    path_tolerance_action: str
    goal_tolerance_rad: float
    goal_settle_time_s: float
    overrun_streak_limit: int
    client_liveliness: str
    goal_rate_limit_hz: float
    query_rate_limit_hz: float
    client_query_rate_limit_hz: float
    max_motor_temperature_C: float
    enable_valid_reply_ticks: int
    enable_wait_s: float

    @property
    def enable_reply_timeout_s(self) -> float:
        """How long the gateway's query for an enable may wait on the loop (below GATEWAY_REPLY_TIMEOUT_S)."""
        return self.enable_wait_s + ENABLE_REPLY_MARGIN_S


@_section
class CanConfig:
    reply_can_id: int
    load_warn_fraction: float
    load_max_fraction: float
    bus_silent_after_s: float
    replies_truncated: bool


@_section
class SimFaultsConfig:
    drop_fraction: float
    delay_s: float
    silent_motors: tuple[int, ...]
    corrupt_fraction: float
    out_of_range_fraction: float
    unknown_id_fraction: float
    bus_off: tuple[str, ...]
    blocked_joint: int | None
    seed: int


@_section
class SimConfig:
    fmu: str | None
    initial_joint_angles_rad: tuple[float, ...]
    temperature_C: float
    encoder_offset_seed: int | None
    supply_voltage_V: float
    peak_current_torque: bool
    flipped_motors: tuple[int, ...]
    faults: SimFaultsConfig


@_section
class AccessControlConfig:
    enabled: bool
    operators: tuple[str, ...]
    viewers: tuple[str, ...]
    routers: tuple[str, ...]


@_section
class TlsConfig:
    root_ca_certificate: str | None
    certificate: str | None
    private_key: str | None


@_section
class SecurityConfig:
    tls: TlsConfig
    access_control: AccessControlConfig
    allow_open: bool


@_section
class PlanningConfig:
    default_profile: str
    knot_s: float
    time_budget_s: float
    budget_fallback: str
    time_margin: float
    energy_loss_weight: float

    @property
    def reply_timeout_s(self) -> float:
        """A plan not back after this is the planner stuck (below GATEWAY_REPLY_TIMEOUT_S)."""
        return self.time_budget_s + PLANNER_REPLY_MARGIN_S


@_section
class CalibrationConfig:
    file: str | None
    reference_joint_angles_rad: tuple[float, ...]


_CONVERTERS: dict[type, list] = {}


def _converter(hint):
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if dataclasses.is_dataclass(hint):
        return lambda v: build(hint, v)
    if origin is tuple:
        item = _converter(args[0])
        return lambda v: tuple(item(x) for x in v)
    if origin in (Mapping, dict) or origin is typing.get_origin(Mapping[str, str]):
        key, value = _converter(args[0]), _converter(args[1])
        return lambda v: types.MappingProxyType({key(k): value(x) for k, x in v.items()})
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        conv = _converter(inner[0])
        return lambda v: None if v is None else conv(v)
    return lambda v: v


def build(cls, value: Mapping):
    """``cls`` from a validated dict of its section: every field, nothing else (TypeError otherwise)."""
    converters = _CONVERTERS.get(cls)
    if converters is None:
        hints = typing.get_type_hints(cls)
        converters = _CONVERTERS[cls] = [(f.name, _converter(hints[f.name])) for f in dataclasses.fields(cls)]
    names = {name for name, _ in converters}
    if set(value) != names:
        raise TypeError(f"{cls.__name__}: expected the keys {sorted(names)}, got {sorted(value)}")
    return cls(**{name: conv(value[name]) for name, conv in converters})


def plain(value):
    """A section (or any value of one) as plain dicts and lists, as the YAML has it."""
    if dataclasses.is_dataclass(value):
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (tuple, list)):
        return [plain(v) for v in value]
    if isinstance(value, (Mapping, types.MappingProxyType)):
        return {k: plain(v) for k, v in value.items()}
    return value
