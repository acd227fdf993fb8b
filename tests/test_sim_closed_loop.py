"""Closed loop through codec + the compiled simulated arm (wires, firmware, plant FMU) in lock-step on unixcan."""
from __future__ import annotations

import time

import numpy as np
import pinocchio as pin

from beltarmd.io.can.mit import MitCodec
from sim_support import KD, KP, ZEROS, Rig, gravity_hold

POSE = np.array([0.5, 0.6, 0.3, 0.2])   # rad: out of the hanging rest pose, so gravity loads every motor


def quantisation_bound(arm, codecs, q, kp, kd):
    """Largest static joint error (rad) that the quantised set point and feed-forward torque allow.

    Motor PD in series with the belt is the stiffness K_s = kp K_mu / (kp + K_mu) per motor; at rest
    delta_theta = (S^T K_s S + dg/dtheta)^-1 S^T K_s (delta_p + delta_t / kp), with |delta_p|, |delta_t| at
    most half a quantum each, independently per motor; v_des = 0 is no code point either, so the motor's
    kd adds a torque of up to kd times half a velocity quantum.
    """
    S, K_mu = arm.transmission.S, arm.K_mu
    data = arm.model.createData()
    eps = 1e-6
    G = np.column_stack([(pin.computeGeneralizedGravity(arm.model, data, q + eps * e) -
                          pin.computeGeneralizedGravity(arm.model, data, q - eps * e)) / (2 * eps)
                         for e in np.eye(4)])
    K_s = np.diag(kp * K_mu / (kp + K_mu))
    A = np.linalg.solve(S.T @ K_s @ S + G, S.T @ K_s)
    q_p = np.array([c.p.quantum for c in codecs])
    q_t = np.array([c.t.quantum for c in codecs]) + kd * np.array([c.v.quantum for c in codecs])
    return np.abs(A) @ (q_p / 2) + np.abs(A / kp) @ (q_t / 2)


def test_motor_pd_holds_a_pose_against_gravity_for_2_s(config, arm):
    rate = config.control.rate_hz
    mu_des, zeta_ff = gravity_hold(arm, POSE)
    assert np.abs(zeta_ff).min() > 0.1          # gravity really loads the motors at this pose
    codecs = [MitCodec.from_config(config.motor_types[m.type]) for m in config.motors]
    kp_sent = np.array([c.kp.decode(round(k * c.kp.to_int)) for c, k in zip(codecs, KP)])
    bound = quantisation_bound(arm, codecs, POSE, kp_sent, KD)
    rig = Rig(config, POSE)
    try:
        assert rig.enable().fresh.all()
        n = int(2.0 * rate)
        errors = np.empty((n, 4))
        estimate_errors = np.empty((n, 4))
        for k in range(n):
            state = rig.tick(mu_des, ZEROS, KP, KD, zeta_ff, deadline_s=0.5)
            assert state.fresh.all(), f"tick {k}: replies missing {state.fresh}"
            records = rig.read_truth()
            errors[k] = records[-1, 1:5] - POSE
            # each reply carries its motor's angle sampled at its command's end, quantised: within one quantum
            for i in range(4):
                estimate_errors[k, i] = state.position[i] - records[records[:, 26] == i][-1, 13 + i]
        stats = rig.mb.stats
        truth = rig.truth()
        counters = rig.counters
    finally:
        rig.close()
    # lock-step: the plant moved only to the commands' ends (from the first one's), never on its own
    assert counters["commands"] == 4 * n and counters["late_commands"] == 0 and counters["idle_steps"] == 0
    assert (n - 1) / rate <= truth["time"] < (n - 0.5) / rate
    assert stats.missing.sum() == 0 and stats.rejected == 0 and stats.late.sum() == 0
    assert stats.saturated.sum() == 0
    # after the first 0.5 s the true joint error stays within what the quantisation allows (+10 % for
    # what is left of the settling), and never went far during it
    settled = np.abs(errors[int(0.5 * rate):]).max(axis=0)
    assert (settled <= 1.1 * bound + 2e-5).all(), f"error {settled} rad, quantisation bound {bound} rad"
    assert np.abs(errors).max() < 5e-3
    # a reply is the plant's motor angle at its sample truncated as the firmware does (up to one quantum below)
    q_p = codecs[0].p.quantum
    assert np.abs(estimate_errors[int(0.5 * rate):]).max() < q_p + 1e-9


def test_lock_step_is_deterministic(config, arm):
    mu_des, zeta_ff = gravity_hold(arm, POSE)
    runs = []
    start_ns = time.monotonic_ns()
    for _ in range(2):
        rig = Rig(config, POSE, start_ns=start_ns)
        try:
            rig.enable()
            trace = []
            for k in range(150):
                # a set point step at tick 50 makes the motion non-trivial
                state = rig.tick(mu_des + (0.05 if k >= 50 else 0.0), ZEROS, KP, KD, zeta_ff, deadline_s=0.5)
                trace.append(np.concatenate([state.position, state.velocity, state.torque]))
            runs.append((np.array(trace), rig.records))
        finally:
            rig.close()
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    a, b = runs[0][1], runs[1][1]                    # the same truth records
    np.testing.assert_array_equal(a, b)
    assert np.abs(a[-1, 1:5] - POSE).max() > 1e-3    # it moved


def test_stiff_motor_damping_is_sub_stepped(config, arm):
    # kd = 1 Nms/rad on a 1.2e-4 kg m^2 rotor: kd dt / J = 8.3 per 1 ms period - one RK4 step (or a
    # zero-order hold) over the whole period would diverge; the plant FMU evaluates the motors' law in every
    # RK4 stage and shortens its sub-step to the gains (h kd / J <= 2.5)
    mu_des, zeta_ff = gravity_hold(arm, POSE)
    kd = np.full(4, 1.0)
    rig = Rig(config, POSE)
    try:
        rig.enable()
        for _ in range(300):
            state = rig.tick(mu_des, ZEROS, KP, kd, zeta_ff)
        truth = rig.truth()
        # the last integration (from the previous command's end to the last one's, split at the grid) in
        # sub-steps of h kd / J <= 2.5
        J = min(m.rotor_inertia_kgm2 for m in config.motors)
        last = np.diff(np.unique(rig.records[:, 0])[-2:])[0]   # (the two buses' motors sample at the same instants)
        assert last > 0 and rig.substeps() >= np.floor(last * kd.max() / (2.5 * J))
        # v_des = 0 is no code point: kd times half a velocity quantum (0.049 rad/s on +-200 rad/s) is a
        # torque bias the motor PD holds against, a few mrad at joint 3 with kd = 1
        assert np.abs(truth["joint_angle"] - POSE).max() < 5e-3
        assert np.abs(state.velocity).max() < 0.1
    finally:
        rig.close()
