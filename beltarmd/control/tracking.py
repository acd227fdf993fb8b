"""What the control laws (:mod:`beltarmd.control.laws`) are built from, each writing into given arrays.

- :class:`JointStateEstimator`: theta = S^-1 mu, theta_dot = S^-1 mu_dot, optionally with the belt
  deflection removed, theta_hat = S^-1 (mu - K_mu^-1 zeta) (paper §IV: the belts stretch by K_mu^-1 zeta).
- :class:`GravityCompensation` and :class:`JointPD`: HOLD (g(theta) + PD at the held pose) and MOVING
  (inverse dynamics of the ruckig reference + PD), with Pinocchio's RNEA on the physical arm's model.
- :class:`TrajectoryTracker`: TRACKING, u = u_ff(t) + K(t) (x_ref(t) - x) with the iLQR gains of a
  library trajectory, in its ``gain_space`` ("joint": u = tau; "actuation": u = zeta, tau = S^T zeta).

All of them preallocate their work arrays; per tick they only write into existing buffers.
"""
from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from ..model.arm import inverse_dynamics_difference
from ..planning.library import N_JOINTS, Trajectory
from .record import FLAG_REPLY_MISSING


class JointStateEstimator:
    """Joint angles/velocities from motor angles/velocities (and motor torques for the deflection).

    ``velocity_filter_hz`` > 0 low-passes theta_dot (first order, at ``dt_s``): the motor encoders also
    see the light rotors ringing on the belts, which a delayed loop must not feed back.
    """

    def __init__(self, transmission, K_mu=None, deflection_compensation: bool = False,
                 velocity_filter_hz: float = 0.0, dt_s: float = 1e-3):
        self.S_inv = np.ascontiguousarray(transmission.S_inv)
        self.compliance = None if not deflection_compensation else 1.0 / np.asarray(K_mu, dtype=float)
        self.alpha = 1.0 - math.exp(-2.0 * math.pi * velocity_filter_hz * dt_s) if velocity_filter_hz > 0 else 1.0
        self._mu = np.zeros(len(self.S_inv))
        self._raw = np.zeros(len(self.S_inv))
        self._primed = False

    def reset(self) -> None:
        """Start the velocity filter afresh at the next update (e.g. after the motors were off)."""
        self._primed = False

    def update(self, mu, mu_dot, zeta, theta_out, theta_dot_out) -> None:
        """mu (rad), mu_dot (rad/s), zeta (Nm, measured) -> theta_out (rad), theta_dot_out (rad/s, filtered)."""
        if self.compliance is None:
            np.dot(self.S_inv, mu, out=theta_out)
        else:
            np.multiply(self.compliance, zeta, out=self._mu)
            np.subtract(mu, self._mu, out=self._mu)
            np.dot(self.S_inv, self._mu, out=theta_out)
        if not self._primed or self.alpha >= 1.0:
            np.dot(self.S_inv, mu_dot, out=theta_dot_out)
            self._primed = True
            return
        np.dot(self.S_inv, mu_dot, out=self._raw)      # theta_dot += alpha (raw - theta_dot)
        self._raw -= theta_dot_out
        self._raw *= self.alpha
        theta_dot_out += self._raw


class GravityCompensation:
    """g(theta) and the inverse dynamics M(q) a + C(q, v) v + g(q) (Nm) from Pinocchio, on preallocated data."""

    def __init__(self, model: pin.Model):
        self.model = model
        self.data = model.createData()

    def gravity(self, q, out) -> None:
        out[:] = pin.computeGeneralizedGravity(self.model, self.data, q)

    def inverse_dynamics(self, q, v, a, out) -> None:
        out[:] = pin.rnea(self.model, self.data, q, v, a)


class JointPD:
    """tau += Kp (q_ref - q) + Kd (v_ref - v) (Nm), gains per joint (Nm/rad, Nms/rad)."""

    def __init__(self, kp, kd):
        self.kp = np.asarray(kp, dtype=float).copy()
        self.kd = np.asarray(kd, dtype=float).copy()
        self._e = np.zeros(len(self.kp))

    def add(self, q_ref, v_ref, q, v, tau) -> None:
        np.subtract(q_ref, q, out=self._e)
        self._e *= self.kp
        tau += self._e
        np.subtract(v_ref, v, out=self._e)
        self._e *= self.kd
        tau += self._e


class TrajectoryTracker:
    """u = u_ff[k] + K[k] (x_ref[k] - x) for the interval k that contains t, mapped to joint torques.

    Baselines: ``use_feedforward=False`` drops u_ff; ``feedback_gain`` replaces the iLQR gains, either by
    one joint-space gain (4, 8) for every interval (e.g. PD: [diag(kp), diag(kd)]) or by 0 (none).
    """

    holds_goal = False          # its run's goal is held by the PD hold (BeltStateFeedback: by its own regulator)

    def __init__(self, trajectory: Trajectory, transmission, use_feedforward: bool = True,
                 feedback_gain=None, correction=None):
        self.trajectory = trajectory
        self.dt_s = trajectory.dt
        self.n_intervals = trajectory.n_intervals
        self.duration_s = trajectory.duration_s
        self.actuation = trajectory.gain_space == "actuation"
        self._S_T = np.ascontiguousarray(transmission.S_T)
        self._state = np.ascontiguousarray(trajectory.state)                 # (N+1, 8)
        u_ff = np.ascontiguousarray(trajectory.feedforward)
        if feedback_gain is None:
            gain = np.ascontiguousarray(trajectory.feedback_gain)
        else:   # a joint-space gain: express u_ff in joint space too
            if self.actuation:
                u_ff = np.ascontiguousarray(trajectory.joint_torque)
                self.actuation = False
            gain = np.ascontiguousarray(np.broadcast_to(feedback_gain, trajectory.feedback_gain.shape))
        if correction is not None and use_feedforward:   # joint torques (N, 4), see feedforward_correction
            u_ff = u_ff + (correction @ transmission.S_inv if self.actuation else correction)
        self._u_ff = u_ff if use_feedforward else np.zeros((self.n_intervals, 4))
        self._gain = gain
        self._dx = np.zeros(8)
        self._u = np.zeros(4)
        self.index = 0

    def interval(self, t_s: float) -> int:
        """Index k of the interval holding t (s), or n_intervals once t is past the end."""
        return min(int(t_s / self.dt_s + 1e-6), self.n_intervals)

    def reference(self, k: int) -> np.ndarray:
        """x_ref[k] = [theta, theta_dot] (8,) (a view)."""
        return self._state[min(k, self.n_intervals)]

    def torque(self, t_s: float, motors, estimate, pending_zeta, tau_out) -> bool:
        """Desired joint torques at t (s) since the trajectory's start into ``tau_out``, about the estimate's
        predicted theta and its theta_dot (``motors``, ``pending_zeta``: the tick's other inputs, which
        these gains do not use); True once t is past the end."""
        k = self.interval(t_s)
        self.index = k
        if k >= self.n_intervals:
            return True
        x_ref = self._state[k]
        np.subtract(x_ref[:4], estimate.joint_angle_pred, out=self._dx[:4])
        np.subtract(x_ref[4:], estimate.joint_velocity, out=self._dx[4:])
        np.dot(self._gain[k], self._dx, out=self._u)
        self._u += self._u_ff[k]
        if self.actuation:
            np.dot(self._S_T, self._u, out=tau_out)   # tau = S^T zeta
        else:
            tau_out[:] = self._u
        return False


def feedforward_correction(trajectory: Trajectory, physical: pin.Model, planned: pin.Model, transmission,
                           rotor_inertia_kgm2, viscous_friction_Nms) -> np.ndarray:
    """Joint torques (N, 4) to add to a trajectory's feed-forward for the arm it runs on (Nm).

    The planner's model differs from the physical arm on purpose (end-effector inertia scaled for
    conditioning, paper §VI-B) and leaves out the motors' rotors: per interval, with the reference's mean
    state and its constant acceleration a = (theta_dot[k+1] - theta_dot[k]) / dt,
    tau_corr = ID_physical(theta, theta_dot, a) - ID_planned(theta, theta_dot, a)
               + S^T (J_rotor (S a) + b_motor (S theta_dot)).
    Without it the reference is not the motion the feed-forward produces, and feedback has to make up
    the difference (tools/bench_tracking.py shows both).
    """
    q = 0.5 * (trajectory.joint_angle[:-1] + trajectory.joint_angle[1:])
    v = 0.5 * (trajectory.joint_velocity[:-1] + trajectory.joint_velocity[1:])
    a = np.diff(trajectory.joint_velocity, axis=0) / trajectory.dt
    out = inverse_dynamics_difference(physical, planned, q, v, a)
    S = transmission.S
    out += ((a @ S.T) * np.asarray(rotor_inertia_kgm2) + (v @ S.T) * np.asarray(viscous_friction_Nms)) @ S
    return out


def trajectory_correction(config, arm, trajectory: Trajectory, planning_models: dict | None = None):
    """``control.feedforward_correction`` for ``trajectory`` on ``arm`` (None when the config turns it off).

    The planning model is rebuilt with the trajectory's ``ee_inertia_scale``; pass a dict as
    ``planning_models`` to cache them by scale (the daemon does).
    """
    if not config.control.feedforward_correction:
        return None
    from ..model.arm import load_arm
    scale = float(trajectory.meta.get("ee_inertia_scale", 1.0))
    cache = {} if planning_models is None else planning_models
    if scale not in cache:
        cache[scale] = load_arm(config, ee_inertia_scale=scale).model
    motors = config.motors
    return feedforward_correction(trajectory, arm.model, cache[scale], arm.transmission,
                                  [m.rotor_inertia_kgm2 for m in motors],
                                  [m.viscous_friction_Nms for m in motors])


MAX_MISSED_TICKS = 10    # BeltStateFeedback predicts across this many missed deadlines; after more it restarts


def add_belt_offsets(belt: dict) -> dict:
    """The offsets of :class:`BeltStateFeedback`'s absolute form into a trajectory's ``belt`` dict (so a tick
    subtracts no nominal): the prediction x = T[r] z_prev + c[r] with c[r] = x_nom[r] - T[r] z_nom[prev(r)],
    prev(r) = r-1 (r = N: N, the goal's model about the goal); the command u = a[r] - G[r] z with
    a[r] = u_nom[r] + G[r] z_nom[r]. The daemon's run preparation adds them in the gateway process (the
    einsums over every knot are milliseconds of the GIL in the loop's process)."""
    z_nom, T, gain = belt["belt_state"], belt["belt_transition"], belt["belt_gain"]
    n = len(z_nom) - 1
    prev = np.r_[0, np.arange(n), n][:n + 1]
    prev[n] = n
    belt["belt_prediction_offset"] = z_nom[:, :16] - np.einsum("rij,rj->ri", T, z_nom[prev])
    belt["belt_command_offset"] = belt["belt_command"] + np.einsum("rij,rj->ri", gain, z_nom)
    return belt


class BeltStateFeedback:
    """TRACKING with the belt-aware gains of a trajectory file (``--feedback belt_lqr``, :mod:`~beltarmd.
    planning.belt_lqr`): u_k = belt_command[k] + belt_gain[k] (belt_state[k] - z) with z the augmented state
    [theta, theta_dot, mu, mu_dot, pending command, q] of the tick that computes interval k's command. Row N
    of the belt arrays is the regulator at the goal (infinite-horizon LQR and Kalman gains about the arm at
    rest there): from the tick that computes interval N on, ``hold`` keeps the goal with it (the controller's
    HOLD uses it until the next goal), so the belts are not handed over to the PD hold mid-swing.

    What is measured and what is estimated, per tick (all into preallocated arrays):
    - mu, mu_dot: the motors' replies; the pending command: the torque the controller sends this tick
      (known exactly: ``zeta_cmd`` before the tick overwrites it);
    - theta, theta_dot and the belts' state: a time-varying Kalman filter on the deviation from the
      nominal: predict dx = belt_transition[k] dz_prev (the linearised compliant model over one period
      with the pending command), correct with belt_observer_gain[k] times the [mu, mu_dot] innovation.
      Its first tick starts from the estimator's theta (S^-1 mu with the belt deflection K_mu^-1 zeta
      removed) and theta_dot (S^-1 mu_dot, low-passed);
    - q, the unknowns, estimated by the same filter: the payload's mass error m (kg; it asks m times the
      payload's inverse-dynamics regressor more joint torque along the motion), each belt's relative stiffness
      error epsilon (its torque (1 + epsilon) K_mu stretch) and a joint torque disturbance d per joint (the
      rest: joint friction, model errors), random walks; the gain's last columns feed them back about the
      state they shift the nominal to: integral action, offset-free at rest. From the goal on (row N) m and
      epsilon stay as the motion left them: at rest they are not observable apart from d.
      :meth:`estimates` reports them (the run report's ``estimates``).
    Per tick: three matrix-vector products (16x29, 25x8, 4x29) and a few vector operations, no allocation.
    """

    holds_goal = True

    def __init__(self, trajectory: Trajectory, transmission, torque_limits_Nm=None):
        belt = trajectory.belt
        if belt is None:
            raise ValueError("trajectory has no belt-aware gains")
        self.trajectory = trajectory
        self.dt_s = trajectory.dt
        self.n_intervals = trajectory.n_intervals
        self.duration_s = trajectory.duration_s
        self._S_T = np.ascontiguousarray(transmission.S_T)
        self._state = np.ascontiguousarray(trajectory.state)            # the plan (reference, report)
        self._z_nom = np.ascontiguousarray(belt["belt_state"])          # (N+1, 29)
        self._u_nom = np.ascontiguousarray(belt["belt_command"])
        self._gain = np.ascontiguousarray(belt["belt_gain"])
        self._T = np.ascontiguousarray(belt["belt_transition"])
        self._L = np.ascontiguousarray(belt["belt_observer_gain"])
        offsets = belt if "belt_prediction_offset" in belt else add_belt_offsets(dict(belt))
        self._c = np.ascontiguousarray(offsets["belt_prediction_offset"])
        self._a = np.ascontiguousarray(offsets["belt_command_offset"])
        self._z = np.zeros(self._z_nom.shape[1])   # the present tick's estimate: [x, pending command, q]
        self._x, self._p, self._q = self._z[:16], self._z[16:20], self._z[20:]   # q: the unknowns
        self._pred = np.zeros(16)
        self._pred_measured = self._pred[8:16]
        self._y = np.zeros(8)            # measured [mu, mu_dot], then the innovation
        self._y_mu, self._y_mu_dot = self._y[:4], self._y[4:]
        self._correction = np.zeros(self._L.shape[1])
        self._correction_x, self._correction_q = self._correction[:16], self._correction[16:]
        self._u = np.zeros(4)
        # the command is clipped per motor here, in the space the gains act in (the torque filter's
        # joint-space least squares would move a saturated motor's torque to the others)
        self._limit = None if torque_limits_Nm is None else np.asarray(torque_limits_Nm, float).copy()
        self._neg_limit = None if self._limit is None else -self._limit
        self._row = -1                   # the row used last (-1: none yet)
        self.index = 0

    interval = TrajectoryTracker.interval
    reference = TrajectoryTracker.reference

    def torque(self, t_s: float, motors, estimate, pending_zeta, tau_out) -> bool:
        """Joint torques tau = S^T u for the interval holding t (s) (the command's time); True once past
        the end (then nothing is written: ``hold`` gives the command). The tick's inputs: ``motors`` (its
        MotorState: mu, mu_dot measured, whether every motor replied: a tick without fresh replies only
        predicts, a motor's last value is not a measurement of now), ``estimate`` (the estimator's Estimate:
        predicted theta and theta_dot, the observer's start) and ``pending_zeta`` (Nm, the command going out
        this tick, read before the tick overwrites it)."""
        k = self.interval(t_s)
        self.index = k
        if k >= self.n_intervals:
            return True
        self._command(k, motors, estimate.joint_angle_pred, estimate.joint_velocity, pending_zeta, tau_out)
        return False

    def hold(self, motors, estimate, pending_zeta, tau_out) -> None:
        """The goal's regulator (row N): joint torques tau = S^T u into ``tau_out`` (inputs as ``torque``'s,
        the observer started from the estimate's theta where it must start)."""
        self._command(self.n_intervals, motors, estimate.joint_angle, estimate.joint_velocity, pending_zeta,
                      tau_out)

    def estimates(self) -> dict:
        """The observer's unknowns now (the run report's ``estimates``): the payload's mass error (kg, against
        the config's payload), each belt's relative stiffness error (against K_mu) and the joint torque
        disturbance left (Nm)."""
        q, n = self._q, N_JOINTS
        return {"payload_error_kg": float(q[2 * n]), "belt_stiffness_error": q[n:2 * n].tolist(),
                "joint_disturbance_Nm": q[:n].tolist()}

    def _command(self, row: int, motors, theta, theta_dot, pending_zeta, tau_out) -> None:
        x, q = self._x, self._q
        last = self._row
        if last >= 0 and (last < row <= last + MAX_MISSED_TICKS + 1 or row == last == self.n_intervals):
            pred = self._pred
            for missed in range(last + 1, row):     # deadlines the loop missed: the motors held the command
                np.dot(self._T[missed], self._z, out=pred)
                pred += self._c[missed]
                x[:] = pred
            np.dot(self._T[row], self._z, out=pred)                   # predict
            pred += self._c[row]
            if not motors.flags[0] & FLAG_REPLY_MISSING:              # correct (not with a motor's stale reply)
                y = self._y
                self._y_mu[:] = motors.motor_angle
                self._y_mu_dot[:] = motors.motor_velocity
                y -= self._pred_measured
                np.dot(self._L[row], y, out=self._correction)
                pred += self._correction_x
                q += self._correction_q
            x[:] = pred
        else:                                       # the first tick (or after a gap): from the estimator
            x[0:4] = theta
            x[4:8] = theta_dot
            x[8:12] = motors.motor_angle
            x[12:16] = motors.motor_velocity
            q[:] = 0.0
        self._p[:] = pending_zeta
        u = self._u
        np.dot(self._gain[row], self._z, out=u)                       # u = u_nom - G (z - z_nom)
        np.subtract(self._a[row], u, out=u)
        if self._limit is not None:
            np.minimum(u, self._limit, out=u)
            np.maximum(u, self._neg_limit, out=u)
        np.dot(self._S_T, u, out=tau_out)
        self._row = row
