"""Matching the simulator's truth to the daemon's state records (beltarmd.sim.truth.truth_of_states): by the
motor angles the replies reported, not by the stamps alone, which wander by ms against the loop's."""
from __future__ import annotations

import numpy as np

from beltarmd.io.zenoh_link import STATE_DTYPE
from beltarmd.sim.truth import FIELDS, tracking_against_truth, truth_at, truth_of_states


def _truth(n: int, rng) -> dict:
    """n plant steps of 1 ms, a joint moving at 4 rad/s, stamps late by 0-6 ms (the simulator's wander)."""
    t = np.arange(n) * 1e-3
    out = {name: np.zeros((n, k)) if k > 1 else np.zeros(n) for name, k in FIELDS}
    out["time"] = t
    out["joint_angle"][:, 0] = 4.0 * t
    out["motor_angle"][:, 0] = 4.0 * t * 2.5            # the motors turn through S: distinct per step
    out["monotonic_s"] = 100.0 + t + np.repeat(rng.uniform(0.0, 6e-3, n // 50 + 1), 50)[:n]   # wander per 50 steps
    return out


def test_states_are_matched_to_the_step_their_replies_reported():
    rng = np.random.default_rng(7)
    truth = _truth(400, rng)
    states = np.zeros(300, STATE_DTYPE)
    steps = np.arange(50, 350)                        # the plant step each state's replies came from
    states["stamp_ns"] = ((100.0 + steps * 1e-3 + 5e-4) * 1e9).astype(np.uint64)   # the loop's own clock
    states["motor_angle"] = truth["motor_angle"][steps]
    states["joint_angle"] = truth["joint_angle"][steps]
    states["motor_fresh"] = 1
    states["reference_joint_angle"][:-1] = truth["joint_angle"][steps[1:]]   # a perfect tracker
    by_stamp = truth_at(truth, states["stamp_ns"] * 1e-9)["joint_angle"]
    assert np.abs(by_stamp - states["joint_angle"]).max() > 5e-3     # the stamps alone: mrad off at 4 rad/s
    matched = truth_of_states(states, truth)
    np.testing.assert_array_equal(matched["joint_angle"], states["joint_angle"])
    assert matched["matched"].all()
    t = tracking_against_truth(states, truth)
    assert t["max_rad"] < 1e-12 and t["unmatched"] == 0


def test_a_state_with_a_missing_reply_is_aligned_by_its_tick_and_counted():
    rng = np.random.default_rng(8)
    truth = _truth(200, rng)
    states = np.zeros(100, STATE_DTYPE)
    steps = np.arange(20, 120)
    states["stamp_ns"] = ((100.0 + steps * 1e-3) * 1e9).astype(np.uint64)
    states["motor_angle"] = truth["motor_angle"][steps]
    states["motor_fresh"] = 1
    states["motor_fresh"][40, 2] = 0                   # motor 3's reply missing: the loop extrapolated
    states["reference_joint_angle"][:-1] = truth["joint_angle"][steps[1:]]
    states["tick"] = steps                             # one tick per plant step
    matched = truth_of_states(states, truth)
    assert not matched["matched"][40] and matched["matched"].sum() == 99
    np.testing.assert_array_equal(matched["time"], truth["time"][steps])   # the extrapolated one by its tick
    t = tracking_against_truth(states, truth)
    assert t["unmatched"] == 1 and t["n"] == 99 and t["max_rad"] < 1e-12
