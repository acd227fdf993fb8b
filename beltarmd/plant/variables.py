"""The FMU's variables: one list from which both ``modelDescription.xml`` and the C table
``variables.h`` (value reference -> field of ``Model`` in fmu/model.h) are generated.

Value references are the positions in the list, counted separately for Real and Boolean variables.
"""
from __future__ import annotations

from dataclasses import dataclass

from ..joints import N_JOINTS

# kind -> (causality, variability, initial) in modelDescription.xml
KINDS = {
    "input": ("input", "continuous", None),
    "output": ("output", "continuous", "calculated"),
    "fixed": ("parameter", "fixed", "exact"),
    "tunable": ("parameter", "tunable", "exact"),
    "calculated": ("calculatedParameter", "fixed", "calculated"),
}


@dataclass(frozen=True)
class Variable:
    name: str
    field: str           # C member of Model, e.g. "p.belt_stiffness[1]"
    kind: str            # input | output | fixed | tunable | calculated
    unit: str | None
    description: str
    start: float | bool | None = None
    type: str = "Real"   # Real | Boolean


def _per_joint(name: str, field: str, kind: str, unit: str | None, description: str, starts=None,
               type_: str = "Real") -> list[Variable]:
    return [Variable(f"{name}_{i + 1}", f"{field}[{i}]", kind, unit, f"{description} {i + 1}",
                     None if starts is None else starts[i], type_)
            for i in range(N_JOINTS)]


def plant_variables(defaults: dict) -> list[Variable]:
    """All variables, with parameter and input start values from ``defaults`` (see build.plant_defaults)."""
    d = defaults
    v: list[Variable] = []
    v += _per_joint("motor_torque", "motor_torque", "input", "N.m",
                    "commanded motor torque zeta (t_ff of the motor's law), motor", [0.0] * N_JOINTS)
    v += _per_joint("motor_angle", "y.motor_angle", "output", "rad", "motor angle mu")
    v += _per_joint("motor_velocity", "y.motor_velocity", "output", "rad/s", "motor velocity")
    v += _per_joint("joint_angle", "y.joint_angle", "output", "rad", "joint angle theta")
    v += _per_joint("joint_velocity", "y.joint_velocity", "output", "rad/s", "joint velocity")
    v += _per_joint("belt_torque", "y.belt_torque", "output", "N.m",
                    "belt torque beta = K_mu (mu - S theta) + D_mu (mu_dot - S theta_dot), actuation space, motor")
    v.append(Variable("total_energy", "y.total_energy", "output", "J",
                      "kinetic + gravitational (zero at z = 0) + belt spring energy"))
    v.append(Variable("payload_mass", "p.payload_mass", "fixed", "kg", "point mass at the tool frame",
                      d["payload_mass"]))
    v += _per_joint("belt_stiffness", "p.belt_stiffness", "fixed", "N.m/rad",
                    "actuation-space belt stiffness K_mu, motor", d["belt_stiffness"])
    v.append(Variable("belt_damping_ratio", "p.belt_damping_ratio", "fixed", "1",
                      "belt damping D_mu,i = 2 ratio sqrt(K_mu,i m_i), m_i the arm inertia seen by belt i "
                      "with the motors held, at the initial pose", d["belt_damping_ratio"]))
    v += _per_joint("rotor_inertia", "p.rotor_inertia", "fixed", "kg.m2", "rotor inertia, motor",
                    d["rotor_inertia"])
    v += _per_joint("motor_viscous_friction", "p.motor_viscous_friction", "fixed", "N.m.s/rad",
                    "viscous friction, motor", d["motor_viscous_friction"])
    v += _per_joint("motor_torque_limit", "p.motor_torque_limit", "tunable", "N.m",
                    "input torque saturation |zeta| <= limit, motor", d["motor_torque_limit"])
    v.append(Variable("gravity", "p.gravity", "fixed", "m/s2", "gravitational acceleration along -z",
                      d["gravity"]))
    v += _per_joint("joint_viscous_friction", "p.joint_viscous_friction", "tunable", "N.m.s/rad",
                    "viscous friction, joint", [0.0] * N_JOINTS)
    v += _per_joint("joint_coulomb_friction", "p.joint_coulomb_friction", "tunable", "N.m",
                    "Coulomb friction c tanh(w / coulomb_velocity), joint", [0.0] * N_JOINTS)
    v.append(Variable("coulomb_velocity", "p.coulomb_velocity", "fixed", "rad/s",
                      "velocity scale of the regularised Coulomb friction", d["coulomb_velocity"]))
    v += _per_joint("initial_joint_angle", "p.initial_joint_angle", "fixed", "rad",
                    "joint angle at the start (belts relaxed: mu = S theta), joint", [0.0] * N_JOINTS)
    v += _per_joint("initial_joint_velocity", "p.initial_joint_velocity", "fixed", "rad/s",
                    "joint velocity at the start (mu_dot = S theta_dot), joint", [0.0] * N_JOINTS)
    v.append(Variable("internal_step", "p.internal_step", "fixed", "s",
                      "largest RK4 sub-step inside a communication step", d["internal_step"]))
    v += _per_joint("joint_stop_lower", "p.joint_stop_lower", "tunable", "rad",
                    "the mechanical stop below: a stiff spring-damper beyond this angle, joint", d["joint_stop_lower"])
    v += _per_joint("joint_stop_upper", "p.joint_stop_upper", "tunable", "rad",
                    "the mechanical stop above, joint", d["joint_stop_upper"])
    v.append(Variable("rk4_substep", "substep", "calculated", "s",
                      "the RK4 sub-step limit used: internal_step, or shorter where the belt modes need it"))
    v += _per_joint("motor_position_setpoint", "motor_position_setpoint", "input", "rad",
                    "p_des of the law zeta = motor_torque + kp (p_des - mu) + kd (v_des - mu_dot), motor",
                    [0.0] * N_JOINTS)
    v += _per_joint("motor_velocity_setpoint", "motor_velocity_setpoint", "input", "rad/s",
                    "v_des of the motor's law, motor", [0.0] * N_JOINTS)
    v += _per_joint("motor_stiffness", "motor_stiffness", "input", "N.m/rad",
                    "kp (>= 0) of the motor's law, evaluated continuously; 0: torque input only, motor",
                    [0.0] * N_JOINTS)
    v += _per_joint("motor_damping", "motor_damping", "input", "N.m.s/rad",
                    "kd (>= 0) of the motor's law; the RK4 sub-step shortens for it, motor", [0.0] * N_JOINTS)
    v += _per_joint("motor_torque_applied", "y.motor_torque_applied", "output", "N.m",
                    "the motor's torque after saturation, mean over the last step, motor")
    v.append(Variable("substeps", "y.substeps", "output", "1", "RK4 sub-steps of the last step"))
    v.append(Variable("motors_locked", "p.motors_locked", "tunable", None,
                      "motor brakes: the motors are held at their angles, the belts alone carry the arm",
                      False, "Boolean"))
    v += _per_joint("joint_blocked", "p.joint_blocked", "tunable", None,
                    "fault: the joint is held at its angle (a rigid brake), joint", [False] * N_JOINTS, "Boolean")
    return v


def by_type(variables: list[Variable], type_: str) -> list[Variable]:
    return [v for v in variables if v.type == type_]


def value_references(variables: list[Variable]) -> dict[str, int]:
    """name -> value reference (position among the variables of the same type)."""
    refs: dict[str, int] = {}
    counters: dict[str, int] = {}
    for v in variables:
        refs[v.name] = counters.get(v.type, 0)
        counters[v.type] = refs[v.name] + 1
    return refs
