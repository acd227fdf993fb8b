"""The daemon's state record and status as the viewer's channel messages.

The state record is decoded by :func:`beltarmd.io.zenoh_interface.decode_state` (the one decoder the client
and ``beltarmctl watch`` use); this module only picks and names fields:

- :func:`plot_message`: the full-rate plot channel (``/beltarm/state``, JSON), every state message;
- :func:`joint_positions`: what ``/joint_states`` carries (angle, velocity, joint torque τ = Sᵀζ from the
  measured motor torques);
- :class:`EventWatcher`: daemon events as log lines (mode changes from the state stream; faults with their
  reasons, goals' ends, the motors answering and gateway restarts from ``status``);
- :func:`diagnostics`: a ``diagnostic_msgs/DiagnosticArray``-like status (per motor, per bus, the loop,
  the torque filter, the zenoh gateway), from ``status`` and the newest state.
"""
from __future__ import annotations

import math

import numpy as np

from ..io.zenoh_interface import FLAG_FAULT, FLAG_LIMIT_ACTIVE, FLAG_MOTORS_ON, FLAG_REPLY_MISSING

JOINT_STATES_TOPIC = "/joint_states"
STATE_TOPIC = "/beltarm/state"
LOG_TOPIC = "/beltarm/log"
DIAGNOSTICS_TOPIC = "/diagnostics"

# diagnostic_msgs/DiagnosticStatus levels
OK, WARN, ERROR, STALE = 0, 1, 2, 3
LEVEL_NAMES = ("OK", "WARN", "ERROR", "STALE")

_FOUR = {"type": "array", "items": {"type": ["number", "null"]}, "minItems": 4, "maxItems": 4}
# field on the plot channel: (the state record's field, description)
PLOT_ARRAYS = {
    "reference": ("reference_joint_angle", "θ_ref (rad): the reference at time_s + the lookahead"),
    "reference_velocity": ("reference_joint_velocity", "θ̇_ref (rad/s)"),
    "measured": ("joint_angle", "θ (rad): the daemon's estimated joint angles"),
    "measured_velocity": ("joint_velocity", "θ̇ (rad/s)"),
    "predicted": ("joint_angle_pred", "θ predicted where the command acts (rad)"),
    "joint_torque_cmd": ("joint_torque_cmd", "τ desired before the torque filter (Nm)"),
    "motor_torque_cmd": ("motor_torque_cmd", "ζ commanded, MIT t_ff (Nm)"),
    "motor_torque": ("motor_torque", "ζ measured (Nm)"),
    "motor_angle": ("motor_angle", "μ (rad)"),
    "motor_angle_cmd": ("motor_angle_cmd", "MIT p_des (rad)"),
}
PLOT_SCALARS = ("jitter_us", "compute_us", "jitter_p99_us", "compute_p99_us", "tick_rate_hz", "overruns",
                "overrun_streak")

STATE_SCHEMA = {
    "title": "beltarm.State",
    "type": "object",
    "properties": {
        "seq": {"type": "integer"}, "tick": {"type": "integer"}, "time_s": {"type": "number"},
        "mode": {"type": "string"}, "goal_id": {"type": "integer"},
        **{name: {**_FOUR, "description": text} for name, (_, text) in PLOT_ARRAYS.items()},
        "filter_active": {"type": "integer", "description": "1 where the torque filter (QP) limited the torques"},
        "motors_on": {"type": "integer"}, "fault": {"type": "integer"}, "reply_missing": {"type": "integer"},
        **{name: {"type": "number"} for name in PLOT_SCALARS},
    },
}

DIAGNOSTICS_SCHEMA = {
    "title": "beltarm.Diagnostics",
    "description": "diagnostic_msgs/DiagnosticArray-like: level 0 OK, 1 WARN, 2 ERROR, 3 STALE",
    "type": "object",
    "properties": {
        "status": {"type": "array", "items": {"type": "object", "properties": {
            "level": {"type": "integer"}, "level_name": {"type": "string"}, "name": {"type": "string"},
            "message": {"type": "string"}, "hardware_id": {"type": "string"},
            "values": {"type": "array", "items": {"type": "object", "properties": {
                "key": {"type": "string"}, "value": {"type": "string"}}}}}}},
    },
}


def plot_message(state: dict) -> dict:
    """The plot channel's message of one decoded state."""
    flags = state["flags"]
    msg = {"seq": state["seq"], "tick": state["tick"], "time_s": state["time_s"], "mode": state["mode"],
           "goal_id": state["goal_id"]}
    for name, (field, _) in PLOT_ARRAYS.items():
        msg[name] = state[field]
    msg["filter_active"] = 1 if flags & FLAG_LIMIT_ACTIVE else 0
    msg["motors_on"] = 1 if flags & FLAG_MOTORS_ON else 0
    msg["fault"] = 1 if flags & FLAG_FAULT else 0
    msg["reply_missing"] = 1 if flags & FLAG_REPLY_MISSING else 0
    for name in PLOT_SCALARS:
        value = state[name]
        msg[name] = value if math.isfinite(value) else None
    return msg


def joint_positions(state: dict, structure_matrix: np.ndarray) -> tuple[list, list, list]:
    """(θ, θ̇, τ = Sᵀζ measured) of one decoded state."""
    effort = (structure_matrix.T @ np.asarray(state["motor_torque"])).tolist()
    return state["joint_angle"], state["joint_velocity"], effort


class EventWatcher:
    """Turns what changed into log lines: ``(level, text)`` with level "info", "warning" or "error"."""

    def __init__(self):
        self.mode = None
        self.faults: list[str] | None = None
        self.goal: tuple | None = None
        self.motors = None
        self.gateway_restarts = None

    def on_mode(self, mode: str) -> list[tuple[str, str]]:
        if mode == self.mode:
            return []
        before, self.mode = self.mode, mode
        if before is None:
            return [("info", f"mode {mode}")]
        return [("error" if mode == "FAULT" else "info", f"mode {before} -> {mode}")]

    def on_status(self, status: dict) -> list[tuple[str, str]]:
        events = []
        faults = [str(f) for f in status.get("faults") or []]
        if self.faults is not None:
            events += [("error", f"fault: {f}") for f in faults if f not in self.faults]
            if self.faults and not faults:
                events.append(("info", "faults cleared (reset)"))
        self.faults = faults
        goal = status.get("goal")
        if isinstance(goal, dict):
            key = (goal.get("id"), goal.get("state"))
            if key != self.goal:
                what = f"goal {goal.get('id')} ({goal.get('kind')}{' ' + str(goal['name']) if goal.get('name') else ''})"
                state = goal.get("state")
                if state == "aborted":
                    events.append(("warning", f"{what} aborted: {goal.get('reason')}"))
                elif state == "not_reached":
                    events.append(("warning", f"{what} not reached: {goal.get('reason')}"))
                elif state in ("reached", "done"):
                    events.append(("info", f"{what} {state}"))
                elif self.goal is None or key[0] != self.goal[0]:
                    events.append(("info", f"{what} {state}"))
                self.goal = key
        motors = status.get("motors")
        if motors != self.motors:
            if motors == "answering":
                events.append(("info", "every motor answering"))
            elif self.motors is not None:
                events.append(("warning", f"motors {motors}"))
            self.motors = motors
        restarts = status.get("gateway_restarts")
        if self.gateway_restarts is not None and restarts is not None and restarts > self.gateway_restarts:
            events.append(("error", f"the daemon's zenoh gateway restarted ({restarts} so far)"))
        self.gateway_restarts = restarts
        return events


def _status(level: int, name: str, message: str, values: dict, hardware_id: str = "") -> dict:
    return {"level": level, "level_name": LEVEL_NAMES[level], "name": name, "message": message,
            "hardware_id": hardware_id, "values": [{"key": k, "value": _text(v)} for k, v in values.items()]}


def _text(value) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def diagnostics(arm_id: str, status: dict | None, state: dict | None, state_age_s: float | None,
                gaps: int, motor_names: list[str]) -> dict:
    """The diagnostics message: one entry per motor, per bus, the loop, the filter, the gateway and the
    state stream (STALE where nothing came)."""
    out = []
    prefix = f"beltarm/{arm_id}"
    stale = state is None or state_age_s is None or state_age_s > 0.5
    out.append(_status(STALE if stale else (WARN if gaps else OK), f"{prefix}/state",
                       "no state" if state is None else (f"newest {state_age_s * 1e3:.0f} ms ago" if stale
                                                         else "streaming"),
                       {"age_ms": None if state_age_s is None else state_age_s * 1e3, "gaps": gaps,
                        "mode": None if state is None else state["mode"]}))
    if status is None:
        out.append(_status(STALE, f"{prefix}/daemon", "status not answered", {}))
        return {"status": out}
    replies = status.get("motor_replies") or []
    missing = status.get("missing_replies") or []
    late = (status.get("bus_stats") or {}).get("late") or []
    for i, name in enumerate(motor_names):
        reply = replies[i] if i < len(replies) else {}
        values = {"trusted": reply.get("trusted"), "missing_replies": missing[i] if i < len(missing) else None,
                  "late_replies": late[i] if i < len(late) else None}
        if state is not None:
            values["replied_this_tick"] = bool(state["motor_fresh"][i])
            values["error_code"] = state["motor_error"][i]
            values["torque_Nm"] = state["motor_torque"][i]
            for field, key in (("motor_temperature", "temperature_C"), ("motor_voltage", "voltage_V")):
                if math.isfinite(state[field][i]):
                    values[key] = state[field][i]
        for key in ("temperature_C", "voltage_V"):
            if key not in values and reply.get(key) is not None:
                values[key] = reply[key]
        level = OK if reply.get("trusted", True) else WARN
        if state is not None and state["motor_error"][i] > 0:
            level = ERROR
        out.append(_status(level, f"{prefix}/motor/{name}", reply.get("reason") or ("ok" if level == OK else "check"),
                           values, hardware_id=name))
    stats = status.get("bus_stats") or {}
    for bus, bus_state in (status.get("bus") or {}).items():
        values = {"state": bus_state, **{k: stats[k].get(bus) for k in ("error_frames", "bus_off", "enobufs",
                                                                          "send_errors", "rejected_length")
                                         if isinstance(stats.get(k), dict)}}
        out.append(_status(OK if bus_state == "ok" else ERROR, f"{prefix}/bus/{bus}", str(bus_state), values, bus))
    loop = status.get("loop") or {}
    overruns = loop.get("overruns", 0)
    out.append(_status(OK, f"{prefix}/loop", f"{loop.get('tick_rate_hz', 0):.1f} Hz", loop | {"overruns": overruns}))
    filt = status.get("filter") or {}
    out.append(_status(WARN if filt.get("failed_solves") else OK, f"{prefix}/torque_filter",
                       f"active {filt.get('active_ticks', 0)} of {filt.get('ticks', 0)} ticks", filt))
    faults = status.get("faults") or []
    out.append(_status(ERROR if status.get("mode") == "FAULT" else OK, f"{prefix}/daemon",
                       f"mode {status.get('mode')}" + (f": {faults[-1]}" if faults else ""),
                       {"mode": status.get("mode"), "motors": status.get("motors"), "faults": len(faults),
                        "gateway_restarts": status.get("gateway_restarts"),
                        "gateway_messages_dropped": status.get("gateway_messages_dropped"),
                        "simulated": status.get("simulated")}))
    return {"status": out}
