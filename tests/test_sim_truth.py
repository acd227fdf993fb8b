"""Matching the simulator's truth (one record per encoder sample) to the daemon's state records
(beltarmd.sim.truth.truth_of_states): per state and motor that motor's last sample in (stamp - period, stamp],
moved along its velocities to the motor's usual sampling instant, the four averaged."""
from __future__ import annotations

import numpy as np

from beltarmd.io.zenoh_interface import STATE_DTYPE
from beltarmd.sim.truth import FIELDS, N_VALUES, decode_truths, tracking_against_truth, truth_of_states

PERIOD = 1e-3
T0 = 100.0
RATE = np.array([1.0, -0.5, 0.25, 2.0])
MOVED = ("time", "joint_angle", "motor_angle", "monotonic_s")   # taken to the usual sampling instant


def _records(ticks: int, rng, missing=()) -> np.ndarray:
    """Per tick k (its state stamped T0 + (k + 1) PERIOD) each motor sampled once at an irregular instant
    within the period before the stamp (in the order the bus answers), plus an idle record (motor -1) now
    and then; a joint moving at 4 rad/s, so every field differs from sample to sample. ``missing``:
    (tick, motor) without a sample."""
    rows = []
    for k in range(ticks):
        for i in range(4):
            if (k, i) in missing:
                continue
            mono = T0 + k * PERIOD + rng.uniform(0.05, 0.95) * PERIOD
            row = np.zeros(N_VALUES)
            row[0] = mono - T0                             # plant time
            row[1:5] = 4.0 * row[0] * RATE                 # joint angle
            row[5:9] = 4.0 * RATE                          # joint velocity
            row[13:17] = 2.5 * row[1:5]                    # motor angle
            row[17:21] = 2.5 * row[5:9]                    # motor velocity
            row[25], row[26] = mono, i
            rows.append(row)
        if k % 7 == 3:                                     # the plant followed the clock: no motor sampled
            row = np.zeros(N_VALUES)
            row[25], row[26] = T0 + (k + 0.99) * PERIOD, -1
            row[1:5] = 99.0                                # never a state's truth while samples are there
            rows.append(row)
    return np.array(rows)


def _truth(records: np.ndarray) -> dict:
    return decode_truths([records.astype("<f8").tobytes()])


def _states(ticks: int) -> np.ndarray:
    states = np.zeros(ticks, STATE_DTYPE)
    states["stamp_ns"] = np.round((T0 + (np.arange(ticks) + 1) * PERIOD) * 1e9).astype(np.uint64)
    states["tick"] = np.arange(ticks)
    return states


def _expected(records: np.ndarray, stamp: float) -> np.ndarray:
    """The mean over the motors of each one's last sample in (stamp - PERIOD, stamp] (all fields)."""
    picked = []
    for i in range(4):
        mine = records[(records[:, 26] == i) & (records[:, 25] > stamp - PERIOD) & (records[:, 25] <= stamp)]
        if len(mine):
            picked.append(mine[np.argmax(mine[:, 25])])
    return np.mean(picked, axis=0)


def test_each_state_takes_its_motors_samples_of_the_period_before_its_stamp():
    rng = np.random.default_rng(7)
    records = _records(300, rng)
    truth, states = _truth(records), _states(300)
    stamps = states["stamp_ns"] * 1e-9
    matched = truth_of_states(states, truth)
    assert matched["matched"].all()
    for k in (0, 3, 150, 299):
        want = _expected(records, stamps[k])
        k_field = 0
        for name, n in FIELDS:
            if name not in MOVED:
                np.testing.assert_allclose(matched[name][k], want[k_field] if n == 1 else want[k_field:k_field + n],
                                           rtol=0, atol=1e-12)
            k_field += n
    assert np.abs(matched["joint_angle"]).max() < 90.0    # the idle records are never taken
    # the mean of the four moved samples is the plant at the usual mean sampling instant: the joint moves
    # linearly, and that instant keeps its place in every period however each tick's samples fell
    np.testing.assert_allclose(matched["joint_angle"], 4.0 * matched["time"][:, None] * RATE, atol=1e-12)
    np.testing.assert_allclose(matched["motor_angle"], 2.5 * matched["joint_angle"], atol=1e-12)
    offset = matched["time"] - (stamps - T0)
    np.testing.assert_allclose(offset, offset[0], atol=1e-12)
    assert -PERIOD < offset[0] < 0
    # a perfect tracker: each state's reference is the truth of the next state
    states["reference_joint_angle"][:-1] = matched["joint_angle"][1:]
    t = tracking_against_truth(states, truth)
    assert t["n"] == 299 and t["max_rad"] < 1e-12 and t["unmatched"] == 0


def test_the_window_is_open_below_and_closed_at_the_stamp():
    stamp = T0 + 5 * PERIOD
    rows = []
    for i, mono in enumerate((stamp, stamp - PERIOD, stamp - 0.5 * PERIOD, stamp - 0.2 * PERIOD)):
        row = np.zeros(N_VALUES)
        row[0], row[1], row[25], row[26] = mono - T0, float(i), mono, i
        rows.append(row)
    records = np.array(rows)
    states = np.zeros(1, STATE_DTYPE)
    states["stamp_ns"] = np.uint64(round(stamp * 1e9))
    matched = truth_of_states(states, _truth(records), period_s=PERIOD)
    assert not matched["matched"][0]                       # motor 1's sample lies at stamp - period: out
    assert matched["joint_angle"][0, 0] == np.mean([0.0, 2.0, 3.0])   # motors 0 (at the stamp), 2, 3


def test_a_state_with_a_missing_reply_takes_the_others_and_is_counted():
    rng = np.random.default_rng(8)
    records = _records(100, rng, missing={(40, 2), (60, 0), (60, 1), (60, 2), (60, 3)})
    truth, states = _truth(records), _states(100)
    stamps = states["stamp_ns"] * 1e-9
    matched = truth_of_states(states, truth)
    assert matched["matched"].sum() == 98 and not matched["matched"][40] and not matched["matched"][60]
    np.testing.assert_allclose(matched["joint_angle"][40], 4.0 * matched["time"][40] * RATE, atol=1e-12)
    # no sample at all in the period: the last record at or before the stamp
    before = records[records[:, 25] <= stamps[60]]
    np.testing.assert_array_equal(matched["joint_angle"][60], before[np.argmax(before[:, 25]), 1:5])
    states["reference_joint_angle"][:-1] = matched["joint_angle"][1:]
    t = tracking_against_truth(states, truth)
    assert t["unmatched"] == 2 and t["n"] == 99 and t["max_rad"] < 1e-12


def test_a_tick_whose_commands_went_out_late_is_taken_to_the_usual_instant():
    """Every motor samples at its usual offset before the stamp, but in one tick all four 0.3 ms late (the
    host sent late): the truth of that state is the plant at the usual instant, not 0.3 ms on."""
    rows, offsets = [], (0.45, 0.47, 0.67, 0.70)
    for k in range(50):
        for i, f in enumerate(offsets):
            mono = T0 + (k + f + (0.3 if k == 20 else 0.0)) * PERIOD
            row = np.zeros(N_VALUES)
            row[0] = mono - T0
            row[1:5] = 4.0 * row[0] * RATE
            row[5:9] = 4.0 * RATE
            row[25], row[26] = mono, i
            rows.append(row)
    records = np.array(rows)
    states = _states(50)
    matched = truth_of_states(states, _truth(records))
    assert matched["matched"].all()
    usual = (states["stamp_ns"] * 1e-9 - T0) - PERIOD + np.mean(offsets) * PERIOD
    np.testing.assert_allclose(matched["time"], usual, atol=1e-12)
    np.testing.assert_allclose(matched["joint_angle"], 4.0 * usual[:, None] * RATE, atol=1e-12)
