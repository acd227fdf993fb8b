"""The arm as the rest of the code sees it: config + Pinocchio model + transmission + stiffness.

Like Pinocchio's Model/Data split, :class:`Arm` holds constants only; algorithms are free functions
(``beltarmd.model.vibration_modes``, ``beltarmd.planning``) that take it and allocate their own work data.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from ..description.belt_graph import BeltGraph
from ..description.config import ArmConfig, load_config
from ..description.urdf import build_model, urdf_has_link
from .stiffness import actuation_stiffness, joint_stiffness
from .transmission import Transmission


@dataclass
class Arm:
    config: ArmConfig
    model: pin.Model                 # rigid-body model, payload included
    transmission: Transmission       # S from the belt graph
    K_mu: np.ndarray                 # actuation-space stiffness diagonal (Nm/rad)
    payload_kg: float
    ee_inertia_scale: float
    tool_frame: str | None = "tool"  # a frame of the model, or None (another URDF without one, no payload)

    @property
    def structure_matrix(self) -> np.ndarray:
        return self.transmission.S

    @property
    def joint_stiffness(self) -> np.ndarray:
        """K_theta = S^T K_mu S (Nm/rad)."""
        return joint_stiffness(self.transmission.S, self.K_mu)

    @property
    def torque_limits_Nm(self) -> np.ndarray:
        return np.array(self.config.torque_limits_Nm)

    @property
    def joint_lower_rad(self) -> np.ndarray:
        return np.array(self.config.control.joint_lower_rad)

    @property
    def joint_upper_rad(self) -> np.ndarray:
        return np.array(self.config.control.joint_upper_rad)


def load_arm(config: str | Path | ArmConfig | None = None, urdf: str | Path | None = None,
             payload_kg: float | None = None, ee_inertia_scale: float = 1.0, tool_frame: str | None = None) -> Arm:
    """Load the arm: ``urdf`` replaces the config's URDF, ``payload_kg`` its payload (0 adds none),
    ``tool_frame`` the config's tool frame (``robot.tool_frame``). Another URDF without the tool frame
    loads when no payload is placed and no frame named (the arm's ``tool_frame`` is then None).

    ``ee_inertia_scale`` defaults to 1 (the physical arm); planning passes the config's factor.
    """
    cfg = config if isinstance(config, ArmConfig) else load_config(config)
    robot = cfg.robot
    payload = robot.payload_kg if payload_kg is None else float(payload_kg)
    frame = tool_frame or robot.tool_frame
    if urdf and payload <= 0.0 and tool_frame is None and not urdf_has_link(Path(urdf), frame):
        frame = None
    model = build_model(Path(urdf) if urdf else cfg.urdf_path, payload, frame, ee_inertia_scale)
    graph = BeltGraph.from_config(cfg.transmission)
    transmission = Transmission(graph.structure_matrix())
    return Arm(cfg, model, transmission, actuation_stiffness(cfg.belt_chains), payload, ee_inertia_scale,
               frame)


def inverse_dynamics_difference(model: pin.Model, other: pin.Model, q, v, a) -> np.ndarray:
    """(n, nv) joint torques (Nm): RNEA on ``model`` minus RNEA on ``other`` at each (q[k], v[k], a[k]) — what
    one model of the arm needs more than the other along a motion (another payload, another inertia)."""
    d, d_other = model.createData(), other.createData()
    out = np.empty_like(np.asarray(a, dtype=float))
    for k in range(len(out)):
        out[k] = pin.rnea(model, d, q[k], v[k], a[k]) - pin.rnea(other, d_other, q[k], v[k], a[k])
    return out
