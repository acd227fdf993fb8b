"""The control laws, one per operating mode, each behind one step:

    command = law.update(motors, estimate, reference)

``motors`` is the tick's :class:`MotorState` (mu, mu_dot, zeta measured, whether every motor replied),
``estimate`` the estimator's :class:`Estimate` (theta, theta_dot, theta predicted where the command acts,
the tick's time), ``reference`` what the law follows (a :class:`HoldPose`, a :class:`MoveReference`, a
:class:`RunReference`; the controller hands over the one of its mode). The law writes its part of the
tick's :class:`Command` and returns it: the reference it commands (theta_ref, theta_dot_ref,
theta_ddot_ref, at the time the command acts), the desired joint torques tau_des and its events
(``EVENT_*`` bits). The controller (:mod:`beltarmd.control.controller`) picks the law by the mode, makes
the transitions the events ask for, and finishes the command the same way for every law: the torque filter
(tau_des -> zeta) and the MIT block, as the law's :attr:`actuation` says.

  ==========  ========================  ==============================================================
  law         mode                      tau (Nm)
  ==========  ========================  ==============================================================
  MotorsOff   DISABLED, FAULT (damped)  0, motors off
  Hold        HOLD                      g(theta) + Kp (theta_hold - theta) - Kd theta_dot, or a finished
                                        belt_lqr run's own regulator at its goal
  FollowMove  MOVING                    ID(theta_ref, theta_dot_ref, theta_ddot_ref) + PD about the
                                        ruckig move's reference
  Track       TRACKING                  the approach as FollowMove, then u = u_ff[k] + K[k] (x_ref[k] - x)
                                        in the trajectory's space, then its final pose held
  Damp        FAULT (damping)           -D theta_dot while every reply is fresh, else 0
  ==========  ========================  ==============================================================

A law keeps no state between ticks but its reference's (a move's start, whether its first command is out,
when tracking began): the reference rows of the Command are where each tick's reference stays, so the
next move plans from there. Nothing is allocated per tick.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .goals import Move
from .record import FLAG_REPLY_MISSING, N_MOTORS, Command, Estimate, MotorState
from .tracking import GravityCompensation, JointPD, TrajectoryTracker

N = N_MOTORS

# what a law reports (bits of its Command's ``events``): the goal supervisor follows the goal with them
EVENT_FIRST_COMMAND = 1     # the first command of a move (goto, approach or stop) goes out this tick
EVENT_TRACKING = 2          # the approach is over: the trajectory is tracked from this tick
EVENT_MOVE_OVER = 4         # a goto's move reached its end: HOLD at its target from the next tick
EVENT_RUN_OVER = 8          # a run tracked to its end, its final state measured: HOLD at its final pose
EVENT_PATH_ERROR = 16       # beyond safety.path_tolerance_rad (the law's ``path_error`` says why)

# how the controller finishes a law's command (the law's ``actuation``)
DRIVE = 0    # the torque filter, then the MIT block with v_des = S theta_dot_ref (and the motors' own kp hold)
DAMP = 1     # the torque filter, then the motors' own kd about standstill
OFF = 2      # everything zero, the motors off


@dataclass
class HoldPose:
    """HOLD's reference: the pose held (rad), or the regulator of a finished belt_lqr run that holds its
    goal (its ``hold``) until the next goal."""

    angle: np.ndarray = field(default_factory=lambda: np.zeros(N))
    regulator: object | None = None


@dataclass
class MoveReference:
    """MOVING's reference (and TRACKING's approach): a ruckig move and the controller time it starts at."""

    move: Move
    start_s: float
    first_command: bool = True      # its first command is still to go out


@dataclass
class RunReference:
    """TRACKING's reference, preallocated when a run is accepted: the trajectory's tracker, the approach to
    its start state, when tracking began (None during the approach) and what the run's report is made of
    (the per-tick error against the reference, the torque filter's and the motors' figures)."""

    tracker: TrajectoryTracker
    error: np.ndarray               # (N+1, 4) rad, theta - theta_ref
    approach: MoveReference | None = None
    track_start_s: float | None = None
    ticks: int = 0
    qp_active_ticks: int = 0
    max_motor_torque_Nm: float = 0.0
    truth: bool = True
    gravity: bool = False       # PD-only baseline: add g(theta) (no feed-forward to carry gravity)
    extra: dict = field(default_factory=dict)

    def record_error(self, t_s: float, theta, theta_true=None) -> None:
        """The state measured at ``t_s`` since tracking began (``theta``, or the lock-step rig's
        ``theta_true`` while every tick had it) against the reference there, once per interval (its first
        tick)."""
        if t_s >= -1e-9:
            k = self.tracker.interval(t_s)
            if k >= self.ticks:
                if self.truth and theta_true is not None:
                    theta = theta_true
                else:
                    self.truth = False
                np.subtract(theta, self.tracker.reference(k)[:N], out=self.error[k])
                self.ticks = k + 1


class LawParts:
    """What the laws share: the arm's dynamics (Pinocchio, preallocated data), the joint PD, the FAULT
    damping, the lookahead, the path tolerance, and the Command they write."""

    def __init__(self, model, pd: JointPD, damping_Nms_rad, lookahead_s: float, path_tolerance_rad: float,
                 command: Command):
        self.dynamics = GravityCompensation(model)
        self.pd = pd
        self.damping = np.asarray(damping_Nms_rad, dtype=float)
        self.lookahead_s = lookahead_s
        self.path_tolerance_rad = path_tolerance_rad
        self.command = command
        self.tau = command.joint_torque_cmd
        self.reference_rows = command.rows(("reference_joint_angle", "reference_joint_velocity",
                                            "reference_joint_acceleration"))   # ruckig's output, one block
        self.zero = np.zeros(N)
        self.work = np.zeros(N)


class Law:
    """One mode's law: :meth:`update` writes the reference, tau_des and the events into the Command."""

    actuation = DRIVE

    def __init__(self, parts: LawParts):
        self.parts = parts
        self.path_error = ""        # why the latest EVENT_PATH_ERROR

    def update(self, motors: MotorState, estimate: Estimate, reference) -> Command:
        raise NotImplementedError

    def _path_error(self, estimate: Estimate) -> int:
        """EVENT_PATH_ERROR when the predicted state is beyond ``safety.path_tolerance_rad`` of the reference."""
        p = self.parts
        work = p.work
        np.subtract(estimate.joint_angle_pred, p.command.reference_joint_angle, out=work)
        np.abs(work, out=work)
        worst = work.max()
        if worst <= p.path_tolerance_rad:
            return 0
        self.path_error = (f"path error: joint {int(work.argmax()) + 1} is {worst:.3f} rad from its reference "
                           f"(safety.path_tolerance_rad = {p.path_tolerance_rad})")
        return EVENT_PATH_ERROR


class MotorsOff(Law):
    actuation = OFF

    def update(self, motors, estimate, reference=None) -> Command:
        p = self.parts
        p.tau[:] = 0.0
        p.command.events[0] = 0
        return p.command


class Damp(Law):
    """tau = -D theta_dot while every motor's reply is fresh. With one missing, theta_dot is stale (a silent
    motor's last velocity would be damped for ever and drive the arm): tau = 0, and the motors' own kd about
    standstill (MIT, from their encoders) damps alone."""

    actuation = DAMP

    def update(self, motors, estimate, reference=None) -> Command:
        p = self.parts
        if motors.flags[0] & FLAG_REPLY_MISSING:
            p.tau[:] = 0.0
        else:
            np.multiply(p.damping, estimate.joint_velocity, out=p.tau)
            p.tau *= -1.0
        p.command.events[0] = 0
        return p.command


def hold_torque(p: LawParts, motors, estimate, angle, velocity_ref, regulator=None) -> None:
    """tau holding ``angle``: the regulator's hold where one is given, else g(theta) + PD about
    (``angle``, ``velocity_ref``), into the Command's desired joint torques."""
    if regulator is not None:
        regulator.hold(motors, estimate, p.command.motor_torque_cmd, p.tau)
    else:
        p.dynamics.gravity(estimate.joint_angle_pred, p.tau)
        p.pd.add(angle, velocity_ref, estimate.joint_angle_pred, estimate.joint_velocity, p.tau)


class Hold(Law):
    def update(self, motors, estimate, reference: HoldPose) -> Command:
        p = self.parts
        hold_torque(p, motors, estimate, reference.angle, p.command.reference_joint_velocity, reference.regulator)
        p.command.events[0] = 0
        return p.command


class FollowMove(Law):
    def update(self, motors, estimate, reference: MoveReference) -> Command:
        p = self.parts
        over = self.sample(estimate, reference)
        events = EVENT_FIRST_COMMAND if self.first_command(reference) else 0
        events |= self.drive(estimate)
        if over and not events & EVENT_PATH_ERROR:
            events |= EVENT_MOVE_OVER
        p.command.events[0] = events
        return p.command

    def sample(self, estimate: Estimate, reference: MoveReference) -> bool:
        """The move's reference where the command acts into the Command's reference rows; True once over."""
        t_act = float(estimate.time_s[0]) + self.parts.lookahead_s
        return reference.move.sample_into(t_act - reference.start_s, self.parts.reference_rows)

    @staticmethod
    def first_command(reference: MoveReference) -> bool:
        if reference.first_command:           # this tick's command carries it: out at the tick's end
            reference.first_command = False
            return True
        return False

    def drive(self, estimate: Estimate) -> int:
        """tau = ID(reference) + PD about it; the path check's event."""
        p, c = self.parts, self.parts.command
        p.dynamics.inverse_dynamics(c.reference_joint_angle, c.reference_joint_velocity,
                                    c.reference_joint_acceleration, p.tau)
        p.pd.add(c.reference_joint_angle, c.reference_joint_velocity, estimate.joint_angle_pred,
                 estimate.joint_velocity, p.tau)
        return self._path_error(estimate)


class Track(Law):
    """The approach along its move (as :class:`FollowMove`), then the trajectory's tracker, then, once its
    last command is out, its final pose held (by its regulator where it has one) until the final state is
    measured: EVENT_RUN_OVER."""

    def __init__(self, parts: LawParts, follow: FollowMove):
        super().__init__(parts)
        self.follow = follow

    def update(self, motors, estimate, reference: RunReference) -> Command:
        p = self.parts
        events = 0
        if reference.track_start_s is None:            # the approach
            approach = reference.approach
            over = self.follow.sample(estimate, approach)
            if self.follow.first_command(approach):
                events = EVENT_FIRST_COMMAND
            if not over:
                events |= self.follow.drive(estimate)
                self.path_error = self.follow.path_error
                p.command.events[0] = events
                return p.command
            reference.track_start_s = approach.start_s + approach.move.duration_s   # track from its end
            events |= EVENT_TRACKING
        p.command.events[0] = events | self._track(motors, estimate, reference)
        return p.command

    def _track(self, motors, estimate, run: RunReference) -> int:
        p, c = self.parts, self.parts.command
        tracker = run.tracker
        t_s = float(estimate.time_s[0])
        over = tracker.torque(t_s + p.lookahead_s - run.track_start_s, motors, estimate, c.motor_torque_cmd, p.tau)
        if run.gravity and not over:
            p.dynamics.gravity(estimate.joint_angle_pred, p.work)
            p.tau += p.work
        x_ref = tracker.reference(tracker.index)
        c.reference_joint_angle[:] = x_ref[:N]
        c.reference_joint_velocity[:] = x_ref[N:]
        if not over:
            return self._path_error(estimate)
        # the last command is out: hold the final pose (the run is over once its final state is measured)
        hold_torque(p, motors, estimate, tracker.trajectory.joint_angle[-1], p.zero,
                    tracker if tracker.holds_goal else None)
        return EVENT_RUN_OVER if tracker.interval(t_s - run.track_start_s) >= tracker.n_intervals else 0
