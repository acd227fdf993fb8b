"""Goals: validation and jerk-limited point-to-point moves (ruckig).

A goal is checked completely before anything changes (length, finiteness, joint limits), then a move is
planned with ruckig from the current reference state under the configured velocity, acceleration and
jerk limits. ruckig's community edition neither knows position limits nor local waypoints, so every
planned move's position extrema are checked against the joint limits here: a move that would overshoot
a limit on the way is refused like a goal outside them. Each refusal is a :class:`GoalError` whose
message is the reason sent back to the client.
"""
from __future__ import annotations

import math

import numpy as np
import ruckig

from ..errors import GoalError
from ..joints import N_JOINTS


def validate_joint_goal(goal, lower_rad, upper_rad, what: str = "goal") -> np.ndarray:
    """``goal`` as a float array (4,) (rad), or GoalError: wrong length, not numbers, NaN/inf, outside limits."""
    # a list of numbers only: a string ("0000") or a mapping would iterate into angles, a bool is no angle
    if not isinstance(goal, (list, tuple, np.ndarray)) or not all(
            isinstance(v, (int, float, np.number)) and not isinstance(v, (bool, np.bool_)) for v in goal):
        raise GoalError(f"{what} must be {N_JOINTS} joint angles in rad, got {str(goal)[:80]!r}")
    try:
        values = [float(v) for v in goal]
    except OverflowError:
        raise GoalError(f"{what}: a joint angle is too large for a float, got {str(goal)[:80]!r}") from None
    if len(values) != N_JOINTS:
        raise GoalError(f"{what} must have {N_JOINTS} joint angles (rad), got {len(values)}")
    q = np.array(values)
    for i, v in enumerate(q):
        if not math.isfinite(v):
            raise GoalError(f"{what}: joint {i + 1} is {v} (not a finite number)")
        if not lower_rad[i] <= v <= upper_rad[i]:
            raise GoalError(f"{what}: joint {i + 1} = {v:.4f} rad is outside its limits "
                            f"[{lower_rad[i]:.4f}, {upper_rad[i]:.4f}] rad")
    return q


class Move:
    """A planned ruckig trajectory; :meth:`sample` writes the reference at time t (s) into arrays."""

    def __init__(self, trajectory: ruckig.Trajectory, target_rad: np.ndarray):
        self._trajectory = trajectory
        self.duration_s = float(trajectory.duration)
        self.target_rad = target_rad

    def sample(self, t_s: float, position, velocity, acceleration) -> bool:
        """Reference at ``t_s`` (clamped to the end) into the (4,) arrays; True once the move is over."""
        p, v, a = self._trajectory.at_time(min(t_s, self.duration_s))
        position[:] = p
        velocity[:] = v
        acceleration[:] = a
        return t_s >= self.duration_s

    def sample_into(self, t_s: float, reference) -> bool:
        """:meth:`sample` into the rows of one (3, 4) array (position, velocity, acceleration): ruckig's
        three lists converted in one assignment; True once the move is over."""
        reference[...] = self._trajectory.at_time(min(t_s, self.duration_s))
        return t_s >= self.duration_s

    def position_extrema(self) -> tuple[np.ndarray, np.ndarray]:
        ext = self._trajectory.position_extrema
        return np.array([e.min for e in ext]), np.array([e.max for e in ext])


class JerkLimitedMoves:
    """Plans moves within the ``control`` section's limits (joint_lower/upper_rad, max_velocity_rad_s,
    max_acceleration_rad_s2, max_jerk_rad_s3)."""

    def __init__(self, control: dict):
        self.lower = np.asarray(control.joint_lower_rad, dtype=float)
        self.upper = np.asarray(control.joint_upper_rad, dtype=float)
        self.max_velocity = np.asarray(control.max_velocity_rad_s, dtype=float)
        self._otg = ruckig.Ruckig(N_JOINTS)
        self._input = ruckig.InputParameter(N_JOINTS)
        self._input.max_velocity = list(control.max_velocity_rad_s)
        self._input.max_acceleration = list(control.max_acceleration_rad_s2)
        self._input.max_jerk = list(control.max_jerk_rad_s3)

    def plan(self, position, velocity, acceleration, target, target_velocity=None, what: str = "goal",
             minimum_duration_s: float | None = None) -> Move:
        """A move from the current reference state to ``target`` (rad), at rest unless ``target_velocity``,
        lasting at least ``minimum_duration_s`` (ruckig's minimum_duration) when given.

        ``target`` must already be validated (:func:`validate_joint_goal`); raises GoalError when
        ruckig finds no trajectory or when the planned move leaves the joint limits on the way.
        """
        target = np.asarray(target, dtype=float)
        target_velocity = np.zeros(N_JOINTS) if target_velocity is None else np.asarray(target_velocity, float)
        too_fast = np.abs(target_velocity) > self.max_velocity
        if too_fast.any():
            i = int(np.argmax(too_fast))
            raise GoalError(f"{what}: joint {i + 1} target velocity {target_velocity[i]:.3f} rad/s exceeds "
                            f"max_velocity_rad_s {self.max_velocity[i]:.3f}")
        inp = self._input
        inp.control_interface = ruckig.ControlInterface.Position
        inp.current_position = list(position)
        inp.current_velocity = list(velocity)
        inp.current_acceleration = list(acceleration)
        inp.target_position = list(target)
        inp.target_velocity = list(target_velocity)
        inp.target_acceleration = [0.0] * N_JOINTS
        inp.minimum_duration = None if minimum_duration_s is None else float(minimum_duration_s)
        trajectory = ruckig.Trajectory(N_JOINTS)
        result = self._otg.calculate(inp, trajectory)
        inp.minimum_duration = None
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise GoalError(f"{what}: no jerk-limited move found ({result.name})")
        move = Move(trajectory, target)
        low, high = move.position_extrema()
        # An arm that stands outside a limit (it fell there with the motors off) may move back in, not out.
        lower = np.minimum(self.lower, position)
        upper = np.maximum(self.upper, position)
        for i in range(N_JOINTS):
            if low[i] < lower[i] - 1e-9 or high[i] > upper[i] + 1e-9:
                bad = low[i] if low[i] < lower[i] - 1e-9 else high[i]
                raise GoalError(f"{what}: the move would take joint {i + 1} to {bad:.4f} rad on the way, "
                                f"outside its limits [{self.lower[i]:.4f}, {self.upper[i]:.4f}] rad")
        return move

    def plan_stop(self, position, velocity, acceleration) -> Move:
        """The shortest jerk-limited stop from the current reference state (velocity control to rest).

        Never refused: stopping is always the safer choice, even if it ends slightly past a limit.
        """
        inp = self._input
        inp.control_interface = ruckig.ControlInterface.Velocity
        inp.current_position = list(position)
        inp.current_velocity = list(velocity)
        inp.current_acceleration = list(acceleration)
        inp.target_velocity = [0.0] * N_JOINTS
        inp.target_acceleration = [0.0] * N_JOINTS
        trajectory = ruckig.Trajectory(N_JOINTS)
        result = self._otg.calculate(inp, trajectory)
        inp.control_interface = ruckig.ControlInterface.Position
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise RuntimeError(f"ruckig found no stopping trajectory ({result.name})")
        end = trajectory.at_time(trajectory.duration)[0]
        return Move(trajectory, np.array(end))
