"""The tool's pose in the arm's plane and inverse kinematics within the joint ranges (Pinocchio).

Joints 1-3 pitch about the base's y axis (the arm moves in its x-z plane), joint 4 rolls the wrist about
the tool's axis. A tool pose is (x, z, pitch, roll): the tool frame's origin in the plane (m, base
frame), its pitch (rad, about y: the tool axis is (sin pitch, 0, cos pitch)) and roll (rad, about the tool
axis, as joint 4 turns it). :func:`tool_pose` gives it for joint angles; :func:`inverse_kinematics` finds
joint angles within the ranges by damped Gauss-Newton on the frame Jacobian from several starts (the
current pose first, its elbow mirrored, then a grid), the nearer of the first two solutions winning; a pose the arm
cannot take is refused with the reason (out of reach, or reachable only outside the joint ranges).
"""
from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from ..errors import GoalError
from .arm import Arm

TOLERANCE = 1e-6       # m / rad: a solution's largest residual
MAX_ITERATIONS = 60
MAX_STEP_RAD = 0.5
SEED_GRID = (-2.0, 0.0, 2.0)   # rad: starts for joints 1-3 after the current pose (both elbow branches)


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


class ToolKinematics:
    """Forward and inverse kinematics of ``arm``'s tool frame (``robot.tool_frame``)."""

    def __init__(self, arm: Arm):
        self.model = arm.model
        self.data = arm.model.createData()
        name = arm.config.robot.tool_frame
        if not self.model.existFrame(name):
            raise GoalError(f"the URDF has no tool frame {name!r} (robot.tool_frame): tool goals unavailable")
        self.frame = self.model.getFrameId(name)
        self.lower, self.upper = arm.joint_lower_rad, arm.joint_upper_rad
        self.reach_m = self._reach()

    def _reach(self) -> float:
        """The tool's largest distance from joint 1's axis (m): the links stretched out."""
        q = np.zeros(self.model.nq)
        x, z, _, _ = self.tool_pose(q)
        return math.hypot(x, z)

    def tool_pose(self, q) -> tuple[float, float, float, float]:
        """(x, z, pitch, roll) of the tool at joint angles q."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, float))
        M = self.data.oMf[self.frame]
        R, p = M.rotation, M.translation
        pitch = math.atan2(R[0, 2], R[2, 2])
        Ry = np.array([[math.cos(pitch), 0, math.sin(pitch)], [0, 1, 0], [-math.sin(pitch), 0, math.cos(pitch)]])
        Rz = Ry.T @ R                                 # the roll about the tool's own axis
        roll = -math.atan2(Rz[1, 0], Rz[0, 0])        # joint 4's axis is the tool's -z
        return float(p[0]), float(p[2]), pitch, roll

    def _residual(self, q, goal):
        x, z, pitch, roll = self.tool_pose(q)
        return np.array([x - goal[0], z - goal[1], _wrap(pitch - goal[2]), _wrap(roll - goal[3])])

    def _jacobian(self, q):
        J = pin.computeFrameJacobian(self.model, self.data, q, self.frame, pin.LOCAL_WORLD_ALIGNED)
        out = np.zeros((4, self.model.nq))
        out[0], out[1], out[2] = J[0], J[2], J[4]     # dx, dz, d pitch (about y)
        out[3, 3] = 1.0                                # roll: joint 4
        return out

    def _solve(self, goal, seed):
        q = np.clip(np.asarray(seed, float), self.lower, self.upper)
        best, stalled = np.inf, 0
        for _ in range(MAX_ITERATIONS):
            r = self._residual(q, goal)
            if np.abs(r).max() < TOLERANCE:
                return q
            norm = float(np.abs(r).max())
            stalled = stalled + 1 if norm > 0.99 * best else 0   # held at a joint limit, or a local minimum
            if stalled >= 5:
                return None
            best = min(best, norm)
            J = self._jacobian(q)
            step = np.linalg.solve(J.T @ J + 1e-8 * np.eye(len(q)), J.T @ r)
            norm = np.abs(step).max()
            if norm > MAX_STEP_RAD:                    # Gauss-Newton far from the solution: shorter steps
                step *= MAX_STEP_RAD / norm
            q = np.clip(q - step, self.lower, self.upper)
        return None

    def inverse_kinematics(self, tool, current) -> np.ndarray:
        """Joint angles (4,) within the ranges putting the tool at ``tool`` = (x, z, pitch, roll), nearest
        ``current``; GoalError with the reason when there are none."""
        values = list(tool) if isinstance(tool, (list, tuple, np.ndarray)) else None
        if values is None or len(values) != 4 or not all(
                isinstance(v, (int, float, np.number)) and not isinstance(v, bool) and math.isfinite(v) for v in values):
            raise GoalError(f"tool goal must be 4 finite numbers (x m, z m, pitch rad, roll rad), got {str(tool)[:80]!r}")
        goal = np.array(values, float)
        distance = math.hypot(goal[0], goal[1])
        if distance > self.reach_m + 1e-9:
            raise GoalError(f"tool goal unreachable: ({goal[0]:.3f}, {goal[1]:.3f}) m is {distance:.3f} m from "
                            f"joint 1's axis, beyond the arm's reach of {self.reach_m:.3f} m")
        current = np.asarray(current, float)
        seeds = [current, current * np.array([1, -1, 1, 1])] + [
            np.array([a, b, c, goal[3]]) for a in SEED_GRID for b in SEED_GRID for c in SEED_GRID]
        found = []
        for seed in seeds:
            q = self._solve(goal, seed)
            if q is not None:
                found.append(q)
                if len(found) >= 2:                     # enough to choose from (elbow up / down)
                    break
        if not found:
            raise GoalError(f"tool goal unreachable within the joint ranges: no joint angles in "
                            f"{np.round(self.lower, 3).tolist()} .. {np.round(self.upper, 3).tolist()} rad put "
                            f"the tool at x {goal[0]:.3f} m, z {goal[1]:.3f} m, pitch {goal[2]:.3f} rad, "
                            f"roll {goal[3]:.3f} rad")
        return min(found, key=lambda q: float(np.abs(q - current).sum()))
