"""Motion profiles of a goal: ``smooth`` (the loop's ruckig move), ``energy`` and ``time``.

``energy``: the paper's actuation-space iLQR (eq. 15, :mod:`.problem`'s weights, |zeta_j| <= the motor's
limit) from rest at q0 to rest at qf in a given duration (default: the smooth move's, rounded up to a
knot), solved on coarse knots (``planning.knot_s``, 16 ms: N = 50 for 0.8 s instead of 800), with the
motors' braking loss in the cost (``planning.energy_loss_weight``; :class:`.cost.MotorLossCost`): the
paper's quadratic cost does not see the loss, which on this arm is mostly a motor holding against gravity
while it turns the other way. One solve, from the warm start below, until a step gains less than
``LOSS_COST_TOLERANCE`` of the cost; if it misses the goal while the budget lasts, the paper's cost alone
is solved (weight 0 is the paper's cost from the start).

``time``: the shortest duration for which a torque-limited motion exists, by a search on t_f. The upper
end is closed-form: along the quintic (minimum-jerk) path q(s) = q0 + (qf - q0) p(s), s = t / T, the
motor torques are zeta(s, T) = S^-T [(M(q) q'' + C(q, q') q') / T^2 + g(q)], affine in w = 1 / T^2, so
the largest w with |zeta_j| <= (1 - planning.time_margin) zeta_max_j at every sample (and |S q' / T|
within ``VELOCITY_MARGIN`` of the motors' protocol velocity ranges) gives the quintic's shortest duration
T_q exactly. iLQR with the box (the margin kept) then plans at T_q (where that solve leaves the limits:
at ``LONGER_FACTORS`` x T_q, the first feasible one) and bisects below it until ``SEARCH_S`` after the
goal's receipt (or half the budget, if shorter): a duration is feasible when the box-constrained solve
reaches the goal (within ``GOAL_TOLERANCE``) inside the torque box, the joint ranges and the velocity
margin. Every plan keeps that margin: the loop's tracking overshoot must stay inside the range a motor's
reply can represent (beyond it the reply saturates and the state is lost).

Warm start (both profiles): the quintic at the chosen duration, its inverse-dynamics motor torques held
over each knot interval, rolled out open loop; or, when an earlier goal with as many knots had both end
points within ``WARM_RADIUS_RAD``, that goal's solution shifted by the difference of the two quintics'
torques (the goals of a pick cycle repeat); solutions are remembered per loss weight. The same goal again
(both ends within ``REPEAT_RAD``, as many knots, the same box and weight) is not solved again: its
remembered solution is checked and used (``warm_start: "repeat"``). With no such goal, the energy
profile's quintic start is first solved on knots twice as long (half as many, each iteration half the cost) for at most
``COARSE_BUDGET_FRACTION`` of the budget, and that solution, each control held over two knots, starts the
solve (``warm_start: "coarse"``). docs/design.md has the measurements.

Budget: every solve stops at ``planning.time_budget_s`` (wall time since the goal reached the planner);
a plan not ready by then (reaching the goal within the limits) is a fallback (``planning.budget_fallback``: the smooth move,
or a refusal), and :class:`Plan` says which happened.

The plan handed to the loop is a 1 ms trajectory file (:class:`.library.Trajectory`, the loop's period):
feed-forward motor torques and iLQR gains held over each knot interval (zero-order hold: exactly what the
coarse solve assumed), the reference state between knots by cubic Hermite interpolation of the knots'
angles and velocities (so the reference velocity is the angle's derivative). The loop tracks it like any
trajectory file (``run``): u = u_ff + K (x_ref - x).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
import pinocchio as pin

from ..errors import GoalError
from ..model.arm import Arm
from . import PROFILES
from .cost import MotorLossCost, QuadraticCost
from .dynamics import ArmDynamics
from .goal_library import GoalLibrary, library_path
from .ilqr import ILQROptions
from .integrator import rollout
from .library import Trajectory
from .power import power_analysis
from .problem import Task, solve_task
from .velocity_limits import VELOCITY_MARGIN, motor_velocity_ranges

GOAL_TOLERANCE = (5e-3, 5e-2)      # rad, rad/s: a plan's final state this close to the goal reached it
PATH_SAMPLES = 101                 # quintic samples for the closed-form shortest duration
GOAL_OPTIONS = ILQROptions(max_iterations=60, step_tolerance=2e-2)   # goals: Nm of the last step, looser
LIMIT_MARGIN_RAD = 0.02            # the joint ranges' penalty starts this far inside them ...
LIMIT_WEIGHT = 1e5                 # ... with this weight (Nm^2 s / rad^2 per s of running cost)
WARM_RADIUS_RAD = 0.3             # an earlier goal this close (both ends, every joint) warm-starts a solve
REPEAT_RAD = 1e-9                  # ... and one this close is the same goal: its solution is used as it is
MEMORY_SIZE = 64                   # solutions remembered per knot count, torque box and loss weight
SEARCH_FRACTION = 0.5              # time profile: the bisection's solves end within this share of the budget
SEARCH_S = 0.07                    # ... and within this long (s) of the goal's receipt (the hops, correction and reply
                                   # follow): a time plan within 0.1 s (offline: durations 0.35 x smooth, 0.34 at 0.1 s)
SEARCH_STEPS = 3                   # time profile: bisection steps below the quintic's duration at most
LONGER_FACTORS = (1.25, 1.5, 2.0)  # ... and where it is not feasible, these multiples of it tried first
COARSE_MIN_KNOTS = 8               # a quintic start with at least this many knots (an even number) goes coarse first
COARSE_BUDGET_FRACTION = 0.5       # ... for at most this share of the time left
COARSE_TO_FINE = True              # (tools/bench_goals.py --offline measures both)
LOSS_COST_TOLERANCE = 2e-3         # energy profile: converged once a step gains less than this fraction of the cost


@dataclass
class Plan:
    """The planner's answer: ``trajectory`` (1 ms, None for a smooth move or a refusal) and its figures."""

    profile: str                         # the profile asked for
    used: str                            # what the arm will do: "energy" | "time" | "smooth" | "refused"
    trajectory: Trajectory | None
    duration_s: float
    planning_s: float                    # goal at the planner -> plan ready
    motor_loss_J: float | None = None    # predicted (planning model): -sum_j int min(zeta_j mu_dot_j, 0) dt
    peak_motor_power_W: float | None = None
    max_motor_torque_Nm: float | None = None
    iterations: int = 0
    fallback: str | None = None          # None, or why it fell back / was refused
    extra: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """The figures for replies and ``status`` (JSON-able)."""
        out = {"profile": self.profile, "used": self.used, "planned_duration_s": self.duration_s,
               "planning_ms": 1e3 * self.planning_s, "predicted_motor_loss_J": self.motor_loss_J,
               "predicted_peak_motor_power_W": self.peak_motor_power_W,
               "max_motor_torque_Nm": self.max_motor_torque_Nm, "iterations": self.iterations,
               "fallback": self.fallback}
        out.update(self.extra)
        return out


def quintic(q0, qf, s):
    """Minimum-jerk path at s in [0, 1] (M,): q (M, 4) and its s-derivatives q', q''."""
    s = np.asarray(s, float)[:, None]
    d = np.asarray(qf, float) - np.asarray(q0, float)
    p = s ** 3 * (10.0 - 15.0 * s + 6.0 * s * s)
    dp = 30.0 * s ** 2 * (1.0 - s) ** 2
    ddp = 60.0 * s * (1.0 - s) * (1.0 - 2.0 * s)
    return q0 + d * p, d * dp, d * ddp


def hermite(t_knots, q, v, t):
    """Cubic Hermite interpolation of angles q (K+1, 4) with derivatives v at uniform t_knots, at t (M,)."""
    h = t_knots[1] - t_knots[0]
    k = np.minimum((t / h + 1e-9).astype(int), len(t_knots) - 2)
    s = ((t - t_knots[k]) / h)[:, None]
    q0, q1, v0, v1 = q[k], q[k + 1], v[k] * h, v[k + 1] * h
    s2, s3 = s * s, s * s * s
    pos = (2 * s3 - 3 * s2 + 1) * q0 + (s3 - 2 * s2 + s) * v0 + (-2 * s3 + 3 * s2) * q1 + (s3 - s2) * v1
    vel = ((6 * s2 - 6 * s) * q0 + (3 * s2 - 4 * s + 1) * v0 + (-6 * s2 + 6 * s) * q1 + (3 * s2 - 2 * s) * v1) / h
    return pos, vel


class GoalPlanner:
    """Plans goals on ``arm`` (the planning model: the config's ee_inertia_scale) for the daemon's config.

    Free functions of the problem (:mod:`.problem`, :mod:`.ilqr`) do the work; this holds what every goal
    shares (the dynamics, Pinocchio data, the smooth move's planner) and the config's planning keys.
    """

    def __init__(self, arm: Arm, physical: Arm | None = None, planning: dict | None = None,
                 library: GoalLibrary | None = None):
        """``physical``: the arm as built (for the feed-forward correction); ``planning`` overrides keys of
        the config's ``planning`` section; ``library``: the remembered solutions persisted there (loaded
        now, written by :meth:`persist`)."""
        from ..control.goals import JerkLimitedMoves
        cfg = arm.config
        self.arm, self.physical = arm, physical
        self.planning = replace(cfg.planning, **(planning or {}))
        control = cfg.control
        self.tick_s = 1.0 / control.rate_hz
        self.knot_s = self._knot(self.planning.knot_s)
        self.dyn = ArmDynamics(arm, "actuation")
        self.data = arm.model.createData()
        self.S, self.S_T, self.S_inv_T = (arm.transmission.S, arm.transmission.S_T, arm.transmission.S_inv_T)
        self.limit = arm.torque_limits_Nm
        # rad/s: a plan keeps its motors within this share of their protocol ranges, so that the loop's
        # tracking overshoot stays readable (a reply beyond the range saturates, and the state is lost)
        self.velocity_range = VELOCITY_MARGIN * motor_velocity_ranges(arm)
        self.lower, self.upper = arm.joint_lower_rad, arm.joint_upper_rad
        self.smooth = JerkLimitedMoves(control)
        self.hold_gain = np.hstack([np.diag(control.hold_kp_Nm_rad), np.diag(control.hold_kd_Nms_rad)])
        self._correction_models = {}
        self._memory = {}          # (knots, box, loss weight) -> [(end points (8,), quintic controls, ILQRResult)]
        self._last_reference = None   # (task, result, reference): the last _reference
        self.library, self._unsaved = library, False
        if library is not None:
            self._memory = library.load()
        self.last_warm = None

    def _knot(self, knot_s: float) -> float:
        r = max(1, int(round(knot_s / self.tick_s)))
        return r * self.tick_s

    # ------------------------------------------------------------------ pieces
    def smooth_duration(self, q0, qf) -> float:
        """The ruckig move's duration from rest at q0 to rest at qf (s)."""
        z = np.zeros(4)
        return self.smooth.plan(np.asarray(q0, float), z, z, np.asarray(qf, float)).duration_s

    def round_up(self, duration_s: float) -> float:
        """``duration_s`` up to a whole number (>= 2) of knots."""
        return max(2, math.ceil(duration_s / self.knot_s - 1e-9)) * self.knot_s

    def quintic_shortest_duration(self, q0, qf, torque_fraction: float = 1.0) -> float:
        """T_q: the quintic's shortest duration with |zeta| <= torque_fraction * limit and the velocity
        ranges (closed form, module docstring). GoalError if gravity alone needs more than the limit."""
        s = np.linspace(0.0, 1.0, PATH_SAMPLES)
        q, dq, ddq = quintic(q0, qf, s)
        model, data = self.arm.model, self.data
        a = np.empty_like(q)
        b = np.empty_like(q)
        for i in range(len(s)):
            b[i] = pin.computeGeneralizedGravity(model, data, q[i])
            a[i] = pin.rnea(model, data, q[i], dq[i], ddq[i]) - b[i]
        A, B = a @ self.S_inv_T.T, b @ self.S_inv_T.T           # zeta = A w + B (motor torques, Nm)
        L = torque_fraction * self.limit
        if (np.abs(B) > L).any():
            raise GoalError("the motors cannot hold the arm against gravity along the path within "
                            f"{torque_fraction:.0%} of their torque limits")
        moving = np.abs(A) > 1e-12
        w_max = np.min(np.where(moving, (L - np.sign(A) * B) / np.where(moving, np.abs(A), 1.0), np.inf))
        t_torque = 1.0 / math.sqrt(w_max) if np.isfinite(w_max) and w_max > 0 else 0.0
        t_velocity = float(np.max(np.abs(dq @ self.S_T) / self.velocity_range))
        return max(t_torque, t_velocity, 2 * self.knot_s)

    def warm_start(self, task: Task) -> np.ndarray:
        """Controls (N, 4): the quintic's inverse dynamics at task.tf, as motor torques held over each knot
        interval (module docstring), rolled out open loop by the solver."""
        n = task.n_intervals
        s = np.arange(n + 1) / n
        T = task.tf
        mid = 0.5 * (s[:-1] + s[1:])
        qm, dqm, ddqm = quintic(task.q0, task.qf, mid)
        model, data = self.arm.model, self.data
        tau = np.array([pin.rnea(model, data, qm[k], dqm[k] / T, ddqm[k] / T ** 2) for k in range(n)])
        zeta = tau @ self.S_inv_T.T          # not clipped: the first solve is unconstrained (problem.py)
        return zeta

    # ------------------------------------------------------------------ the solves
    def _solve(self, q0, qf, tf, limit, deadline, loss_weight: float = 0.0, coarse_first: bool = False):
        """One box-constrained iLQR solve until ``deadline`` (perf_counter) from the warm start of the module
        docstring (``coarse_first``: a quintic start solved on coarse knots first; the energy profile's, not
        the time profile's search, whose solves are many and short): (task, cost, result, ok); ``ok``: reached
        the goal within the torque box, the joint and the velocity ranges."""
        task = Task(q0, qf, tf, self.knot_s)
        cost = self._cost(task, loss_weight)
        best = self._near(task, limit, loss_weight)
        repeat = best is not None and np.abs(best[0] - np.concatenate([task.q0, task.qf])).max() <= REPEAT_RAD
        if repeat:           # the same goal again (a pick cycle): its remembered solution, not solved again
            result, self.last_warm = replace(best[2], iterations=0, solve_s=0.0, history=[], timings_s={}), "repeat"
            repeat = ok = self._feasible(task, result, limit)   # (one remembered by an older planner may not be)
        if not repeat:
            quintic = self.warm_start(task)
            (us_init, gains_init, xs_init), self.last_warm = self._remembered(task, limit, quintic, loss_weight)
            tolerance = LOSS_COST_TOLERANCE if loss_weight > 0 else 0.0
            coarse = None
            if coarse_first and self.last_warm == "quintic" and COARSE_TO_FINE and task.n_intervals >= COARSE_MIN_KNOTS \
                    and task.n_intervals % 2 == 0:
                coarse = self._coarse(task, limit, deadline, loss_weight, tolerance)
                (us_init, gains_init, xs_init), self.last_warm = coarse[0], "coarse"
            options = replace(GOAL_OPTIONS, time_budget_s=max(deadline - time.perf_counter(), 0.0),
                              cost_tolerance=tolerance)
            result = solve_task(self.dyn, cost, task, us_init, limit, options, gains_init=gains_init,
                                xs_init=xs_init)
            if coarse is not None:                   # the iterations of both (the coarse ones cost half)
                result.iterations += coarse[1].iterations
                result.solve_s += coarse[1].solve_s
            ok = self._feasible(task, result, limit)
        if ok and not repeat:
            self._remember(task, limit, quintic, result, loss_weight)
        return task, cost, result, ok

    def _feasible(self, task: Task, result, limit) -> bool:
        """The solution reaches the goal within the torque box, the joint ranges and the velocity margin."""
        error = np.abs(result.xs[-1] - task.x_goal)
        reached = bool((error[:4] <= GOAL_TOLERANCE[0]).all() and (error[4:] <= GOAL_TOLERANCE[1]).all())
        inside = bool((np.abs(self.dyn.motor_torques(result.us)) <= limit + 1e-9).all())
        _, q, v = self._reference(task, result)       # the path the loop gets, between the knots too
        fast = np.abs(v @ self.S_T) >= self.velocity_range
        within = bool(((q >= self.lower) & (q <= self.upper)).all())
        return reached and inside and within and not fast.any()

    def _cost(self, task: Task, loss_weight: float) -> MotorLossCost:
        paper = QuadraticCost.paper("actuation", task.x_goal, task.dt)
        return MotorLossCost(paper.x_goal, paper.Q, paper.R, paper.Qf, paper.dt,
                             joint_lower=self.lower + LIMIT_MARGIN_RAD, joint_upper=self.upper - LIMIT_MARGIN_RAD,
                             limit_weight=LIMIT_WEIGHT, S=self.S, loss_weight=loss_weight)

    def _coarse(self, task: Task, limit, deadline, loss_weight: float, tolerance: float):
        """((controls, gains, states) on ``task``'s knots, the coarse result): the same task solved on knots
        twice as long, each control and gain held over two knots, the states between by the mean."""
        coarse = Task(task.q0, task.qf, task.tf, 2 * task.dt)
        budget = COARSE_BUDGET_FRACTION * max(deadline - time.perf_counter(), 0.0)
        result = solve_task(self.dyn, self._cost(coarse, loss_weight), coarse, self.warm_start(coarse), limit,
                            replace(GOAL_OPTIONS, time_budget_s=budget, cost_tolerance=tolerance))
        xs = np.empty((task.n_intervals + 1, result.xs.shape[1]))
        xs[0::2] = result.xs
        xs[1::2] = 0.5 * (result.xs[:-1] + result.xs[1:])
        return (np.repeat(result.us, 2, axis=0), np.repeat(result.gains, 2, axis=0), xs), result

    # ------------------------------------------------------------------ warm starts from earlier goals
    def _key(self, task: Task, limit, loss_weight: float):
        return task.n_intervals, tuple(np.round(limit, 9)), float(loss_weight)

    def _near(self, task: Task, limit, loss_weight: float):
        """The remembered solution (entry) with the same key nearest to this task, if within WARM_RADIUS_RAD."""
        ends = np.concatenate([task.q0, task.qf])
        best = min(self._memory.get(self._key(task, limit, loss_weight), []),
                   key=lambda e: float(np.abs(e[0] - ends).max()), default=None)
        return None if best is None or np.abs(best[0] - ends).max() > WARM_RADIUS_RAD else best

    def _remembered(self, task: Task, limit, quintic, loss_weight: float = 0.0):
        """(controls, "previous" | "quintic"): the nearest earlier solution with as many knots and the same
        box, shifted by the difference of the two quintics' torques, if its end points are within
        ``WARM_RADIUS_RAD`` of these (a pick cycle repeats its goals); else the quintic."""
        best = self._near(task, limit, loss_weight)
        if best is None:
            return (quintic, None, None), "quintic"
        _, quintic_then, result = best
        shift = self._quintic_states(task) - self._quintic_states(Task(best[0][:4], best[0][4:], task.tf, task.dt))
        return (result.us + (quintic - quintic_then), result.gains, result.xs + shift), "previous"

    def _quintic_states(self, task: Task) -> np.ndarray:
        q, dq, _ = quintic(task.q0, task.qf, np.arange(task.n_intervals + 1) / task.n_intervals)
        return np.concatenate([q, dq / task.tf], axis=1)

    def _remember(self, task: Task, limit, quintic, result, loss_weight: float = 0.0) -> None:
        entries = self._memory.setdefault(self._key(task, limit, loss_weight), [])
        entries.append((np.concatenate([task.q0, task.qf]), quintic, result))
        del entries[:-MEMORY_SIZE]
        self._unsaved = True

    def persist(self) -> bool:
        """Write the remembered solutions to the library (if any, and if a goal added one since): the
        daemon's planner calls it after answering a goal, off the goal's path. True if written."""
        if self.library is None or not self._unsaved:
            return False
        self._unsaved = False
        return self.library.save(self._memory)

    def _plan_energy(self, q0, qf, tf, deadline):
        """The module docstring's energy solve: (task, cost, result, ok, ready_s, iterations, extra)."""
        weight = self.planning.energy_loss_weight
        task, cost, result, ok = self._solve(q0, qf, tf, self.limit, deadline, weight, coarse_first=True)
        iterations = result.iterations
        extra = {"warm_start": self.last_warm, "loss_in_cost": weight > 0}
        if not ok and weight > 0 and time.perf_counter() < deadline:     # the paper's cost alone, in what is left
            task, cost, result, ok = self._solve(q0, qf, tf, self.limit, deadline, coarse_first=True)
            iterations += result.iterations
            extra = {"warm_start": self.last_warm, "loss_in_cost": False,
                     "paper_cost_after": "the solve with the braking loss missed the goal"}
        return task, cost, result, ok, time.perf_counter(), iterations, extra

    def plan(self, q0, qf, profile: str, duration_s: float | None = None, started_s: float | None = None) -> Plan:
        """Plan the goal q0 -> qf (rad, from and to rest) with ``profile``; ``started_s``
        (time.perf_counter) is when the goal reached the planner (the budget counts from there)."""
        t0 = time.perf_counter() if started_s is None else started_s
        deadline = t0 + self.planning.time_budget_s
        q0, qf = np.asarray(q0, float), np.asarray(qf, float)
        if profile not in PROFILES:
            raise GoalError(f"goto: profile must be one of {PROFILES}, got {profile!r}")
        if duration_s is not None and not (isinstance(duration_s, (int, float)) and math.isfinite(duration_s)
                                           and duration_s > 0):
            raise GoalError(f"goto: duration must be a positive number of seconds, got {duration_s!r}")
        if profile == "smooth":
            return Plan(profile, "smooth", None, self.smooth_duration(q0, qf), time.perf_counter() - t0)
        if profile == "time" and duration_s is not None:
            raise GoalError("goto: the time profile finds its own duration (no --duration)")
        if profile == "energy":
            tf = self.round_up(duration_s if duration_s is not None else self.smooth_duration(q0, qf))
            task, cost, result, ok, ready_s, iterations, extra = self._plan_energy(q0, qf, tf, deadline)
        else:
            fraction = 1.0 - self.planning.time_margin
            limit = fraction * self.limit
            t_q = self.round_up(self.quintic_shortest_duration(q0, qf, fraction))
            t_solve = time.perf_counter()
            task, cost, result, ok = self._solve(q0, qf, t_q, limit, deadline)
            ready_s = time.perf_counter()
            solve_s = ready_s - t_solve
            iterations = result.iterations
            tried = [(t_q, ok)]
            search_end = t0 + min(SEARCH_FRACTION * self.planning.time_budget_s, SEARCH_S)
            lo, hi = 0.5 * t_q, t_q
            if not ok:        # the solve leaves the quintic's path, and the limits: longer, while the budget lasts
                for factor in LONGER_FACTORS:
                    t_try = self.round_up(factor * t_q)
                    if deadline - time.perf_counter() < solve_s:
                        break
                    attempt = self._solve(q0, qf, t_try, limit, deadline)
                    iterations += attempt[2].iterations
                    tried.append((t_try, attempt[3]))
                    if attempt[3]:
                        lo, hi = t_q, t_try
                        task, cost, result, ok = attempt
                        ready_s = time.perf_counter()
                        break
            if ok:            # bisect below while the search's share of the budget lasts for another solve
                for _ in range(SEARCH_STEPS):
                    t_try = self.round_up(0.5 * (lo + hi))
                    if t_try >= hi or search_end - time.perf_counter() < solve_s:
                        break
                    attempt = self._solve(q0, qf, t_try, limit, search_end)   # the search ends there
                    iterations += attempt[2].iterations
                    tried.append((t_try, attempt[3]))
                    if attempt[3]:
                        hi = t_try
                        task, cost, result, ok = attempt
                        ready_s = time.perf_counter()
                    else:
                        lo = t_try
            extra = {"quintic_duration_s": t_q, "durations_tried_s": [[t, f] for t, f in tried],
                     "warm_start": self.last_warm}
        elapsed = time.perf_counter() - t0
        if not ok or ready_s > deadline:
            if time.perf_counter() >= deadline or ready_s > deadline:
                why = (f"no {profile} plan reaching the goal within the planning budget "
                       f"({self.planning.time_budget_s * 1e3:g} ms, planning.time_budget_s)")
            else:
                tried_s = "".join(f", {t:g} s" for t, _ in extra.get("durations_tried_s", []))
                why = (f"no {profile} plan reaching the goal within the motors' torque and velocity limits "
                       f"and the joint ranges{' (durations tried' + tried_s[1:] + ')' if tried_s else ''}")
            if self.planning.budget_fallback == "refuse":
                return Plan(profile, "refused", None, 0.0, elapsed, iterations=iterations, fallback=why, extra=extra)
            return Plan(profile, "smooth", None, self.smooth_duration(q0, qf), elapsed, iterations=iterations,
                        fallback=why + "; moving smoothly instead (planning.budget_fallback: smooth)", extra=extra)
        traj = self.to_trajectory(task, cost, result)
        power = power_analysis(self.arm.transmission, traj.time, traj.joint_velocity, traj.joint_torque)
        return Plan(profile, profile, traj, traj.duration_s, time.perf_counter() - t0,
                    motor_loss_J=power.motor.loss_J, peak_motor_power_W=power.motor.peak_W,
                    max_motor_torque_Nm=float(np.abs(traj.motor_torque).max()), iterations=iterations,
                    extra={**extra, "converged": result.converged, "cost": result.cost})

    # ------------------------------------------------------------------ the loop's format
    def to_trajectory(self, task: Task, cost: QuadraticCost, result) -> Trajectory:
        """The coarse solution as a trajectory on the loop's period (module docstring: the interpolation)."""
        r = int(round(task.dt / self.tick_s))
        t, q, v = self._reference(task, result)
        zeta = np.repeat(result.us, r, axis=0)
        gains = np.repeat(-result.gains, r, axis=0)          # file convention: u = u_ff + K (x_ref - x)
        meta = {"task": {**task.as_dict(), "dt": self.tick_s}, "knot_s": task.dt, "space": "actuation",
                "weights": cost.weights(), "cost": result.cost, "iterations": result.iterations,
                "converged": result.converged, "torque_limits_Nm": self.limit.tolist(),
                "max_motor_torque_Nm": float(np.abs(zeta).max()), "integrator": "rk4_zoh",
                "interpolation": "zoh u_ff and K, cubic Hermite x_ref", "payload_kg": self.arm.payload_kg,
                "ee_inertia_scale": self.arm.ee_inertia_scale,
                "description_hash": self.arm.config.description_hash}
        return Trajectory(time=t, joint_angle=q, joint_velocity=v, joint_torque=zeta @ self.S,
                          motor_torque=zeta, feedback_gain=gains, gain_space="actuation", meta=meta)

    def _reference(self, task: Task, result):
        """(t (N r + 1,) s, theta_ref, theta_dot_ref (N r + 1, 4)) on the loop's ticks: the knots' states by cubic
        Hermite interpolation, the last knot exactly the goal at rest (the loop then holds there). The last
        one is kept: the feasibility check and the trajectory of the same solution share it."""
        last = self._last_reference
        if last is not None and last[0] is task and last[1] is result:
            return last[2]
        xs = result.xs.copy()
        xs[-1] = task.x_goal
        t_knots = np.arange(task.n_intervals + 1) * task.dt
        t = np.arange(task.n_intervals * int(round(task.dt / self.tick_s)) + 1) * self.tick_s
        q, v = hermite(t_knots, xs[:, :4], xs[:, 4:], t)
        q[-1], v[-1] = task.qf, 0.0               # exactly (the interpolation's rounding aside)
        self._last_reference = (task, result, (t, q, v))
        return t, q, v

    def correction(self, plan: Plan):
        """``control.feedforward_correction`` of a plan's trajectory for the physical arm, computed on the
        knots and held (None when the config turns it off)."""
        from ..control.tracking import trajectory_correction
        traj = plan.trajectory
        if traj is None or self.physical is None:
            return None
        r = int(round(traj.meta["knot_s"] / self.tick_s))
        coarse = Trajectory(time=traj.time[::r], joint_angle=traj.joint_angle[::r],
                            joint_velocity=traj.joint_velocity[::r], joint_torque=traj.joint_torque[::r],
                            motor_torque=traj.motor_torque[::r], feedback_gain=traj.feedback_gain[::r],
                            gain_space=traj.gain_space, meta=traj.meta)
        c = trajectory_correction(self.arm.config, self.physical, coarse, self._correction_models)
        return None if c is None else np.repeat(c, r, axis=0)


def goal_planner(config, planning: dict | None = None, persist: bool = False) -> GoalPlanner:
    """The planner of ``config``'s arm: planned on the config's ee_inertia_scale, corrected for the physical arm;
    with ``persist``, its solved goals kept in the trajectory directory's goal library (:mod:`.goal_library`)."""
    from ..model.arm import load_arm
    arm = load_arm(config, ee_inertia_scale=config.robot.ee_inertia_scale)
    planner = GoalPlanner(arm, load_arm(config), planning)
    if persist:
        planner.library = GoalLibrary(library_path(config.trajectory_dir), config.description_hash, planner.knot_s)
        planner._memory = planner.library.load()
    return planner


def resimulate(dyn: ArmDynamics, traj: Trajectory, limit=None) -> tuple[np.ndarray, np.ndarray]:
    """Roll a trajectory's law u = u_ff + K (x_ref - x) out on ``dyn`` at its own step: (xs, us)."""
    return rollout(dyn, traj.state[0], traj.feedforward, traj.dt, -traj.feedback_gain, traj.state, limit)
