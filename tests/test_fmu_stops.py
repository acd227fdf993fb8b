"""The plant's mechanical stops: an arm left without motor torque comes to rest against them, not beyond."""
from __future__ import annotations

import numpy as np

from beltarmd.description.firmware import joint_stops_rad
from beltarmd.plant import ensure_fmu
from beltarmd.sim.plant import FmuPlant


def test_a_released_arm_falls_onto_its_stops_and_stays_within_them(config):
    lo, hi = joint_stops_rad(config)
    # the end pose of a swing, near the limits: released, gravity pulls the links round (joint 3 reached
    # -16 rad before the plant had stops)
    q0 = [0.0, 2.8, 2.2, 3.0]
    plant = FmuPlant(ensure_fmu(config), q0)
    try:
        lowest, highest = np.array(q0), np.array(q0)
        for _ in range(4000):                       # 4 s, motors limp (all law inputs zero)
            plant.step(1e-3)
            q = np.asarray(plant.joint_angle)
            assert np.isfinite(q).all()
            lowest, highest = np.minimum(lowest, q), np.maximum(highest, q)
        penetration = np.maximum(lo - lowest, highest - hi)
        assert (penetration < 0.03).all(), f"beyond the stops by {penetration} rad"
        assert (penetration > 0.0).any()            # it did hit a stop (and swings on: little friction)
    finally:
        plant.close()
