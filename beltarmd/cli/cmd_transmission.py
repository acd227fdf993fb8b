"""beltarm transmission: S from teeth (eq. 4-5) and from the belt graph, K_mu, K_theta."""
from __future__ import annotations

import numpy as np

from ..description.config import load_config
from ..model.arm import load_arm
from ..model.transmission import gear_ratios_from_teeth, structure_matrix_from_gear_ratios
from .common import print_json


def add_parser(p):
    p.add_argument("--config", help="arm description YAML")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args) -> int:
    arm = load_arm(load_config(args.config))
    teeth = arm.config.transmission.teeth
    g = gear_ratios_from_teeth(teeth) if teeth else None
    S_graph = arm.structure_matrix
    S = structure_matrix_from_gear_ratios(g) if g is not None else S_graph
    out = {"S": S, "S_T": S.T, "S_from_graph": S_graph, "g": g if g is not None else [],
           "K_mu": arm.K_mu, "K_theta": arm.joint_stiffness, "condition_number": np.linalg.cond(S)}
    if args.json:
        print_json(out)
        return 0
    np.set_printoptions(precision=4, suppress=True, linewidth=120)
    print("structure matrix S^T (tau = S^T zeta):\n", S.T)
    print("S from the belt graph equals S from g:", bool(np.allclose(S, S_graph)))
    if g is not None:
        print("gear ratios g (eq. 5):", g)
    print("K_mu (Nm/rad):", arm.K_mu)
    print("K_theta = S^T K_mu S (Nm/rad):\n", arm.joint_stiffness)
    print(f"condition number of S: {np.linalg.cond(S):.3f}")
    return 0
