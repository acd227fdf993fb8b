"""Structure matrix from teeth (eq. 4-5) and from belt routing graphs; the maps both ways."""
from __future__ import annotations

import numpy as np
import pytest

from beltarmd.description import sections as sec
from beltarmd.description.belt_graph import BeltGraph
from beltarmd.errors import ConfigError
from beltarmd.model.transmission import (Transmission, gear_ratios_from_teeth,
                                         structure_matrix_from_gear_ratios)

S_T_BUILD = np.array([[6, 1, 1, 1], [0, 4.5, 1, 1], [0, 0, 1, 1], [0, 0, 1, -1]], dtype=float)


def test_structure_matrix_from_teeth_is_exactly_the_papers(config):
    g = gear_ratios_from_teeth(config.transmission.teeth)
    np.testing.assert_allclose(g, [1 / 6, 2 / 9, 1, 1, 1, 1], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(structure_matrix_from_gear_ratios(g).T, S_T_BUILD)


def test_structure_matrix_from_graph_is_exactly_the_papers(arm):
    np.testing.assert_allclose(arm.structure_matrix.T, S_T_BUILD, rtol=0, atol=1e-12)


def graph(bodies, belts, motors, joints, bevels=(), axes=None):
    section = {
        "axes": axes or {"A": "pitch", "B": "pitch", "C": "pitch", "R": "roll"},
        "bodies": {k: {"name": "", "on_body": on, "axis": ax} for k, (on, ax) in bodies.items()},
        "belts": [{"wheels": [a, b], "teeth": [na, nb], "carrier": c} for a, b, na, nb, c in belts],
        "bevel_differentials": [{"carrier": c, "inputs": [i1, i2], "cage": k, "output": o,
                                 "teeth_input": 1.0, "teeth_output": 1.0} for c, i1, i2, k, o in bevels],
        "motor_bodies": motors, "joint_bodies": joints, "teeth": {},
    }
    return BeltGraph.from_config(sec.build(sec.TransmissionConfig, section))


def test_plain_serial_1to1_chain():
    # motor 1 drives link 1 (bodies 3) from its own axis; motor 2 sits coaxial with joint 1 and drives
    # link 2 (body 4) through a belt carried by link 1: mu1 = theta1, mu2 = theta1 + theta2.
    g = graph({1: (0, "C"), 2: (0, "A"), 3: (0, "A"), 4: (3, "B")},
              [(1, 3, 20, 20, 0), (2, 4, 20, 20, 3)], motors=[1, 2], joints=[3, 4])
    np.testing.assert_allclose(g.structure_matrix(), [[1, 0], [1, 1]], atol=1e-12)


def test_serial_chain_with_reductions():
    # same routing with a 3:1 first stage and a 2:1 second stage: mu1 = 3 theta1, mu2 = theta1 + 2 theta2
    g = graph({1: (0, "C"), 2: (0, "A"), 3: (0, "A"), 4: (3, "B")},
              [(1, 3, 10, 30, 0), (2, 4, 15, 30, 3)], motors=[1, 2], joints=[3, 4])
    np.testing.assert_allclose(g.structure_matrix(), [[3, 0], [1, 2]], atol=1e-12)


def test_two_joint_bevel_differential():
    # two motor wheels are the bevel inputs on ground; cage = pitch joint, output = roll joint:
    # theta1 = (mu1 + mu2)/2, theta2 = (mu1 - mu2)/2  =>  S = [[1, 1], [1, -1]]
    g = graph({1: (0, "A"), 2: (0, "A"), 3: (0, "A"), 4: (3, "R")}, [], motors=[1, 2], joints=[3, 4],
              bevels=[(0, 1, 2, 3, 4)])
    np.testing.assert_allclose(g.structure_matrix(), [[1, 1], [1, -1]], atol=1e-12)


def test_underdetermined_routing_is_rejected():
    # motor 2's belt is missing: body 4 can turn freely
    with pytest.raises(ConfigError, match="equations|undetermined"):
        graph({1: (0, "C"), 2: (0, "A"), 3: (0, "A"), 4: (3, "B")},
              [(1, 3, 20, 20, 0)], motors=[1, 2], joints=[3, 4]).structure_matrix()


def test_maps_both_ways_vectorised(arm):
    tr = arm.transmission
    rng = np.random.default_rng(1)
    theta = rng.normal(size=(50, 4))
    mu = tr.motor_angles(theta)
    np.testing.assert_allclose(mu, theta @ tr.S.T)
    np.testing.assert_allclose(tr.joint_angles(mu), theta, atol=1e-12)
    zeta = rng.normal(size=(7, 3, 4))
    tau = tr.joint_torques(zeta)
    np.testing.assert_allclose(tau[2, 1], tr.S.T @ zeta[2, 1])
    np.testing.assert_allclose(tr.motor_torques(tau), zeta, atol=1e-12)
    # power is the same in both spaces: tau . theta_dot = zeta . mu_dot
    theta_dot = rng.normal(size=4)
    np.testing.assert_allclose(tau[0, 0] @ theta_dot, zeta[0, 0] @ tr.motor_velocities(theta_dot))


def test_transmission_condition_number():
    assert Transmission(np.eye(4)).condition_number == pytest.approx(1.0)
