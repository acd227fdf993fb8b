"""The controller: one tick without any I/O, motor state -> joint state -> the mode's law -> torque filter -> zeta.

:class:`Controller` is what the daemon's loop calls once per tick, from the loop's own thread, with
single-writer records in and out (:mod:`beltarmd.control.record`). Per tick
``estimate(motors, timing, truth)`` reads the loop's corrected motor state (:class:`MotorState`) and the
tick's time (:class:`Timing`) and writes the :class:`Estimate` (theta, theta_dot, theta predicted where the
command acts, the tick's time), which it returns; ``truth`` is the lock-step rig's input for run reports
(the simulator's true joint angles, or None; it is in no record). The loop then hands the tick's requests
and faults to the goal supervisor (:mod:`beltarmd.control.supervisor`), which drives the controller through
its transitions (``enable``, ``disable``, ``reset``, ``fault``, ``start_goto``, ``start_run``, ``stop``);
each picks the mode's law (:mod:`beltarmd.control.laws`) and the reference it follows. ``control(estimate)``
runs that law, ``law.update(motors, estimate, reference) -> Command``, makes the transitions its events ask
for (a move or a run over: HOLD at its end; a path error: HOLD here or FAULT, with this tick's torque the
new law's), keeps the run's report figures, and finishes the command the same way for every law: the torque
filter (tau_des -> zeta within the motors' limits) and the MIT block. The Command (reference, desired joint
torques, the full MIT command of every motor, mode, flags, the law's ``events`` for the supervisor) is
returned. Nothing else goes in or out per tick; the controller knows nothing of goals.

Transport delay: a tick reads the replies to the last tick's commands, computes, then sends (MIT motors
answer each command with their state when it arrives), so the state a command is computed from is a
period old when the command acts. With ``control.command_delay_ticks`` = d the controller
works at the time its command will act, t + d T: references are sampled there and the state is
predicted there (theta + d T theta_dot), so a tracked trajectory is not followed d ticks late.
Run reports compare the state measured at t (the simulator's truth when given) with the reference at t.
"""
from __future__ import annotations

import numpy as np

from ..errors import GoalError
from ..model.arm import Arm
from .filter import TorqueFilter
from .goals import Move, JerkLimitedMoves
from .laws import (DAMP, EVENT_MOVE_OVER, EVENT_PATH_ERROR, EVENT_RUN_OVER, OFF, Damp, FollowMove, Hold,
                   HoldPose, LawParts, MotorsOff, MoveReference, RunReference, Track)
from .operating_modes import Mode, ModeMachine
from .record import (FLAG_ENABLE, FLAG_FAULT, FLAG_LIMIT_ACTIVE, N_MOTORS, Command, Estimate, MotorState,
                     Timing)
from .tracking import JointPD, JointStateEstimator

N = N_MOTORS
# the modes as module constants: on Python 3.11 an enum member's attribute lookup (HOLD) costs
# microseconds, several times per tick
DISABLED, HOLD, MOVING, TRACKING, FAULT = Mode.DISABLED, Mode.HOLD, Mode.MOVING, Mode.TRACKING, Mode.FAULT


class Controller:
    def __init__(self, arm: Arm):
        cfg = arm.config
        control, safety = cfg.control, cfg.safety
        self.arm = arm
        self.dt_s = 1.0 / control.rate_hz
        self.lookahead_s = control.command_delay_ticks * self.dt_s
        self.mode_machine = ModeMachine()
        self.moves = JerkLimitedMoves(control)
        self.lower, self.upper = arm.joint_lower_rad, arm.joint_upper_rad
        self.estimator = JointStateEstimator(arm.transmission, arm.K_mu, control.deflection_compensation,
                                             control.velocity_filter_hz, self.dt_s)
        self._S = np.ascontiguousarray(arm.transmission.S)
        self.motor_damping = np.asarray(control.motor_damping_Nms_rad, dtype=float)
        self.motor_stiffness = np.asarray(control.motor_stiffness_Nm_rad, dtype=float)
        self._holds = bool(self.motor_stiffness.any())
        self.tracking_feedback = control.tracking_feedback
        self.tracking_feedforward = control.tracking_feedforward
        self.pd = JointPD(control.hold_kp_Nm_rad, control.hold_kd_Nms_rad)
        self.damping_time_s = control.damping_time_s
        self.filter = TorqueFilter(arm.transmission.S, arm.torque_limits_Nm, control.filter_joint_weight,
                                   control.filter_regularization, control.torque_rate_limit_Nm_s, self.dt_s)
        # the estimator's output: the Estimate (its views are the joint state the laws compute on)
        self.estimated = Estimate()
        self.theta, self.theta_dot, self.theta_pred = self.estimated.all_rows
        # the tick's output, written by the mode's law and finished here; its reference rows keep the
        # reference between ticks (the next move plans from there)
        self.command = c = Command()
        self.theta_ref, self.theta_dot_ref, self.theta_ddot_ref = (
            c.reference_joint_angle, c.reference_joint_velocity, c.reference_joint_acceleration)
        # one law per mode, sharing the dynamics, the gains and the Command
        parts = LawParts(arm.model, self.pd, control.damping_kd_Nms_rad, self.lookahead_s,
                         safety.path_tolerance_rad, c)
        self.dynamics = parts.dynamics
        follow = FollowMove(parts)
        self.laws = {"off": MotorsOff(parts), "hold": Hold(parts), "move": follow,
                     "track": Track(parts, follow), "damp": Damp(parts)}
        self._path_faults = safety.path_tolerance_action == "fault"
        self.motors = MotorState()                  # the tick's motor state (the one given to estimate)
        self.theta_true = None                      # the lock-step rig's truth of this tick (None: none)
        self.hold = HoldPose()                      # HOLD's reference
        self.limit_active = False
        # what the laws follow now
        self._law = self.laws["off"]
        self._reference = None
        self.move_reference: MoveReference | None = None   # MOVING's, or a stop's
        self.run: RunReference | None = None
        self.fault_start_s = 0.0
        self.finished_run: RunReference | None = None   # the run of the latest EVENT_RUN_OVER
        self.path_error = ""                        # why the latest EVENT_PATH_ERROR
        self.now_s = 0.0                             # controller time (s): one period per tick
        self.wall_s = None                           # CLOCK_MONOTONIC of the tick's deadline (s), from the loop

    @property
    def mode(self) -> Mode:
        return self.mode_machine.mode

    @property
    def motors_on(self) -> bool:
        """Whether the motors should be enabled (FAULT keeps them on while it damps)."""
        if self.mode is FAULT:
            return self.now_s - self.fault_start_s < self.damping_time_s
        return self.mode_machine.motors_enabled

    @property
    def hold_angle(self) -> np.ndarray:
        """The pose HOLD keeps (rad)."""
        return self.hold.angle

    @property
    def move(self) -> Move | None:
        """The move MOVING follows (a goto's or a stop's), or None."""
        return self.move_reference.move if self.move_reference is not None else None

    @property
    def track_start_s(self) -> float | None:
        """When the run's tracking began (controller time, s); None during its approach or without a run."""
        return self.run.track_start_s if self.run is not None else None

    def wall_time_s(self) -> float:
        """CLOCK_MONOTONIC (s) of this tick's deadline (the controller's time where the loop gave none)."""
        return self.now_s if self.wall_s is None else self.wall_s

    # ------------------------------------------------------------------ transitions (the supervisor's, loop thread)
    def enable(self) -> None:
        was = self.mode
        self.mode_machine.apply("enable")
        if was is DISABLED:
            self._hold_at(self.theta)
            self.filter.reset(self.motors.motor_torque)
            self.estimator.reset()

    def disable(self) -> None:
        self.mode_machine.apply("disable")
        self._end_motion()
        if self.mode is DISABLED:                   # (a latched FAULT stays, and goes on damping)
            self._follow("off", None)

    def reset(self) -> None:
        if self.mode is FAULT and self.motors_on:
            raise GoalError("still damping after the fault: reset again in a moment")
        self.mode_machine.apply("reset")
        self._follow("off", None)

    def fault(self, reason: str) -> None:
        if self.mode is not FAULT:
            self.fault_start_s = self.now_s
        self.mode_machine.apply("fault" if reason != "estop" else "estop", reason)
        self._end_motion()
        self._follow("damp" if self.motors_on else "off", None)

    def start_goto(self, move: Move) -> None:
        """MOVING along ``move`` (planned from the reference now), HOLD at its end."""
        self.mode_machine.apply("goto")
        self._start_move(move)

    def start_run(self, run: RunReference, approach: Move) -> None:
        """TRACKING: along ``approach`` to the trajectory's start state, then the trajectory."""
        self.mode_machine.apply("run")
        self.hold.regulator = None
        self.move_reference = None
        run.approach, run.track_start_s = MoveReference(approach, self.now_s), None
        self.run = run
        self._follow("track", run)

    def stop(self) -> None:
        """A move or a run: decelerate along a jerk-limited stop, then HOLD."""
        if self.mode in (MOVING, TRACKING):
            self.mode_machine.apply("stop")
            self.run = None
            self._start_move(self.moves.plan_stop(self.theta_ref, self.theta_dot_ref, self.theta_ddot_ref))

    # ------------------------------------------------------------------ helpers
    def _follow(self, law: str, reference) -> None:
        self._law = self.laws[law]
        self._reference = reference

    def _end_motion(self) -> None:
        self.hold.regulator = None
        self.move_reference = None
        self.run = None

    def _hold_at(self, angle, regulator=None) -> None:
        self.hold.angle[:] = angle
        self.hold.regulator = regulator
        self.theta_ref[:] = angle
        self.theta_dot_ref[:] = 0.0
        self.theta_ddot_ref[:] = 0.0
        self._follow("hold", self.hold)

    def _start_move(self, move: Move) -> None:
        self.hold.regulator = None
        self.move_reference = MoveReference(move, self.now_s)
        self._follow("move", self.move_reference)

    # ------------------------------------------------------------------ the tick
    def estimate(self, motors: MotorState, timing: Timing, truth=None) -> Estimate:
        """The tick's state in: the joint state and the prediction at the command's time, from the loop's
        corrected motor state ``motors`` at ``timing``'s time, into the :class:`Estimate` (returned).
        ``truth``: the simulator's true joint angles of this tick (rad, (4,)) where a lock-step rig reads
        them, for run reports; None otherwise. The loop hands the supervisor its queued requests and the
        faults it found after this (they see this tick's state) and before :meth:`control` (they act from
        this tick on)."""
        self.now_s = float(timing.time_s[0])
        stamp_ns = int(timing.stamp_ns[0])
        self.wall_s = stamp_ns * 1e-9 if stamp_ns else None
        self.motors = motors
        self.theta_true = truth
        self.estimator.update(motors.motor_angle, motors.motor_velocity, motors.motor_torque,
                              self.theta, self.theta_dot)
        np.multiply(self.theta_dot, self.lookahead_s, out=self.theta_pred)
        self.theta_pred += self.theta
        self.estimated.time_s[0] = self.now_s
        return self.estimated

    def control(self, estimate: Estimate | None = None) -> Command:
        """The mode's law on ``estimate`` (the controller's own by default; another is copied in first),
        its transitions, the run's figures, the torque filter and the MIT block: the :class:`Command`
        (returned; its ``events`` are the law's ``EVENT_*`` bits, 0 on most ticks)."""
        if estimate is not None and estimate is not self.estimated:
            np.copyto(self.estimated.buffer, estimate.buffer)
        estimate, motors = self.estimated, self.motors
        if self.mode is FAULT and self._law.actuation == DAMP and not self.motors_on:
            self._follow("off", None)                  # damped long enough: motors off
        command = self._law.update(motors, estimate, self._reference)
        events = int(command.events[0])
        run = self.run
        if run is not None and run.track_start_s is not None:      # the report: measured now vs reference now
            run.record_error(self.now_s - run.track_start_s, self.theta, self.theta_true)
        if events:
            self._after_events(events, motors, estimate)
        law = self._law
        if law.actuation == OFF:
            command.mit[:] = 0.0
            self.limit_active = False
        else:
            self.limit_active = self.filter.apply(command.joint_torque_cmd, command.motor_torque_cmd)
            # the MIT command: kd about v_des = S theta_dot_ref, t_ff = zeta, and (control.motor_stiffness_Nm_rad)
            # kp about p_des = the motor angle predicted at the command's time, mu + mu_dot * lookahead: about
            # nothing while the loop runs (it acts on the deviation within a period), a hold where the arm was
            # going if the loop dies and the firmware keeps its last command
            if law.actuation == DAMP:              # damping only: the motors' kd about standstill
                command.motor_velocity_cmd[:] = 0.0
                command.motor_kp[:] = 0.0
            else:
                np.dot(self._S, self.theta_dot_ref, out=command.motor_velocity_cmd)
                if self._holds:
                    np.multiply(motors.motor_velocity, self.lookahead_s, out=command.motor_angle_cmd)
                    command.motor_angle_cmd += motors.motor_angle
                    command.motor_kp[:] = self.motor_stiffness
            command.motor_kd[:] = self.motor_damping
            run = self.run
            if run is not None and run.track_start_s is not None:
                run.qp_active_ticks += self.limit_active
                peak = float(np.abs(command.motor_torque_cmd).max())
                if peak > run.max_motor_torque_Nm:
                    run.max_motor_torque_Nm = peak
        command.mode[0] = self.mode_machine.mode
        command.flags[0] = ((FLAG_LIMIT_ACTIVE if self.limit_active else 0)
                            | (FLAG_FAULT if self.mode_machine.faults else 0) | (FLAG_ENABLE if self.motors_on else 0))
        return command

    def _after_events(self, events: int, motors: MotorState, estimate: Estimate) -> None:
        """The transitions a law's events ask for, in this tick."""
        if events & EVENT_PATH_ERROR:              # HOLD where the arm is, or FAULT: this tick's torque the new law's
            self.path_error = self._law.path_error
            if self._path_faults:
                self.fault(self.path_error)
            else:
                self.mode_machine.apply("finished")          # MOVING/TRACKING -> HOLD, here
                self._end_motion()
                self._hold_at(self.theta)
            self._law.update(motors, estimate, self._reference)
            self.command.events[0] = events
        elif events & EVENT_MOVE_OVER:             # HOLD at the move's target from the next tick
            target = self.move_reference.move.target_rad
            self.move_reference = None
            self.mode_machine.apply("finished")
            self._hold_at(target)
        elif events & EVENT_RUN_OVER:              # its report is the supervisor's; HOLD at its final pose
            run = self.finished_run = self.run
            tracker = run.tracker
            self.run = None
            self.mode_machine.apply("finished")
            self._hold_at(tracker.trajectory.joint_angle[-1],
                          tracker if tracker.holds_goal else None)
