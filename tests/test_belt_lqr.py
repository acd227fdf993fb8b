"""Belt-aware tracking (issue 15): the compliant model with the one-tick command delay, the TVLQR and
observer gains in trajectory files, the fallback without them, and the lock-step figures."""
from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from conftest import REPO

from beltarmd.control.controller import Controller
from beltarmd.control.record import Estimate, MotorState, Timing
from beltarmd.control.supervisor import GoalSupervisor
from beltarmd.errors import TrajectoryFileError
from beltarmd.planning.belt_lqr import with_belt_gains
from beltarmd.planning.compliant_dynamics import MU, NX, THETA, CompliantDynamics, CompliantParameters
from beltarmd.planning.delayed import NZ, linearise, rollout, step
from beltarmd.planning.library import BELT_KEYS, TrajectoryLibrary, load_trajectory, save_trajectory

H = 1e-3


@pytest.fixture(scope="module")
def paper(config):
    return TrajectoryLibrary(config=config).load("paper_actuation")


def head(traj, n):
    """The first n intervals of a trajectory (its gains dropped)."""
    return replace(traj, time=traj.time[:n + 1], joint_angle=traj.joint_angle[:n + 1],
                   joint_velocity=traj.joint_velocity[:n + 1], joint_torque=traj.joint_torque[:n],
                   motor_torque=traj.motor_torque[:n], feedback_gain=traj.feedback_gain[:n], belt=None)


@pytest.fixture(scope="module")
def dyn(arm, paper):
    return CompliantDynamics(arm, CompliantParameters.of_arm(arm, paper.joint_angle[0]))


def test_model_holds_its_equilibrium_and_matches_the_plant_fmu(arm, config, dyn, paper):
    """At rest with the belts stretched for gravity nothing moves; and a torque step from there moves the
    model as the plant FMU moves under the same motor law (its own RK4, its own derivation of D_mu)."""
    from beltarmd.plant import ensure_fmu
    from beltarmd.sim.plant import FmuPlant

    q0 = paper.joint_angle[0]
    x_eq, u_eq = dyn.equilibrium(q0)
    np.testing.assert_allclose(step(dyn, x_eq, u_eq, np.zeros(4), H), x_eq, atol=1e-9)
    plant = FmuPlant(ensure_fmu(config), initial_joint_angles=q0)
    try:
        x = np.concatenate([q0, np.zeros(4), arm.transmission.motor_angles(q0), np.zeros(4)])  # relaxed belts
        u = np.array([0.5, -0.3, 0.2, 0.1])
        kd = dyn.p.motor_kd
        plant.law[:] = 0.0
        plant.law[0], plant.law[4] = u, kd           # t_ff, kd (v_des = 0)
        for _ in range(30):
            x = step(dyn, x, u, np.zeros(4), H)
            plant.step(H)
        np.testing.assert_allclose(plant.joint_angle, x[THETA], atol=2e-7)
        np.testing.assert_allclose(plant.motor_angle, x[MU], atol=2e-7)
    finally:
        plant.close()


def test_the_command_acts_one_tick_later(dyn, paper):
    """z_{j+1} = [F(x_j, p_j), w_j]: a step in the tick-0 decision shows in the arm's state first at tick 2,
    exactly as the plant stepped with the command one period late; the linearisation predicts it."""
    x_eq, u_eq = dyn.equilibrium(paper.joint_angle[0])
    z0 = np.concatenate([x_eq, u_eq])
    n, v = 6, np.zeros((6, 4))
    hold = np.tile(u_eq, (n, 1))
    kick = hold.copy()
    kick[0] += [0.05, 0.0, 0.0, 0.0]                 # decided in tick 0: acts over interval 1
    zs0, _ = rollout(dyn, z0, hold, v, H)
    zs1, _ = rollout(dyn, z0, kick, v, H)
    np.testing.assert_allclose(zs1[1, :NX], zs0[1, :NX], atol=1e-12)     # x_1: not yet
    np.testing.assert_allclose(zs1[1, NX:], kick[0])                      # ... but pending
    assert np.abs(zs1[2, :NX] - zs0[2, :NX]).max() > 1e-6                # x_2: acted over [t_1, t_2]
    # the plant with the delay written out: x_{j+1} = F(x_j, command of tick j-1)
    x, applied = x_eq.copy(), [u_eq] + list(kick)
    for j in range(n):
        x = step(dyn, x, applied[j], np.zeros(4), H)
        np.testing.assert_allclose(zs1[j + 1, :NX], x, atol=1e-12)
    A, B, _ = linearise(dyn, zs0[:-1], v, H)
    dz = np.zeros(NZ)
    for j in range(n):
        dz = A[j] @ dz + B[j] @ (kick[j] - hold[j])
    # exact zero-order hold of the linearised model vs RK4 x4 per tick: within a percent of the response
    np.testing.assert_allclose(dz, zs1[-1] - zs0[-1], atol=1e-2 * np.abs(zs1[-1] - zs0[-1]).max())


def test_the_observers_unknowns_predict_a_heavier_payload_and_other_belts(arm, config, dyn, paper):
    """The transition's columns of q = [d, epsilon, m] against the nonlinear model one tick on, mid-motion:
    the arm with 0.05 kg more payload, the belts 2 % stiffer (the belt damping kept), both from the same
    nominal state and command; the linear prediction holds to first order (within 10 %: the payload's
    regressor takes the nominal's acceleration over the tick)."""
    from beltarmd.model.arm import load_arm
    from beltarmd.planning.belt_lqr import plan_belt_tracking

    short = head(paper, 300)
    plan = plan_belt_tracking(arm, short, iterations=1)
    S = arm.transmission.S
    heavier = CompliantDynamics(load_arm(config, payload_kg=arm.payload_kg + 0.05), dyn.p)
    stiffer = CompliantDynamics(arm, replace(dyn.p, K_mu=dyn.p.K_mu * 1.02))
    plain = CompliantDynamics(arm, dyn.p)
    for k in (120, 200, 280):                  # plan.state[k] = z at tick k-1; transition[k + 1] steps it
        z = plan.state[k]
        v_des = short.joint_velocity[k - 1] @ S.T
        x0 = step(plain, z[:NX], z[NX:NZ], v_des, H)
        T = plan.transition[k + 1]
        for other, q in ((heavier, np.r_[np.zeros(8), 0.05]), (stiffer, np.r_[np.zeros(4), np.full(4, 0.02), 0.0])):
            moved = step(other, z[:NX], z[NX:NZ], v_des, H) - x0
            predicted = T[:, NZ:] @ q
            assert np.linalg.norm(moved) > 1e-7
            assert np.linalg.norm(predicted - moved) <= 0.1 * np.linalg.norm(moved), (k, predicted, moved)


def test_gains_in_the_file_and_back(config, paper, tmp_path):
    short = head(paper, 60)
    traj = with_belt_gains(config, short)
    n = short.n_intervals
    shapes = {k: traj.belt[k].shape for k in BELT_KEYS}
    # z = [theta, theta_dot, mu, mu_dot, pending, d (4), epsilon (4), m]; the observer's s = z without pending
    assert shapes == {"belt_state": (n + 1, 29), "belt_command": (n + 1, 4), "belt_gain": (n + 1, 4, 29),
                      "belt_transition": (n + 1, 16, 29), "belt_observer_gain": (n + 1, 25, 8)}
    assert traj.meta["belt"]["iterations"] >= 1
    path = save_trajectory(tmp_path / "short.npz", traj)
    back = load_trajectory(path, config)
    for k in BELT_KEYS:
        np.testing.assert_array_equal(back.belt[k], traj.belt[k])
    # a file without them (every file before them) loads as before
    old = load_trajectory(save_trajectory(tmp_path / "old.npz", short), config)
    assert old.belt is None
    # all or none, with the right shapes
    broken = dict(traj.belt)
    del broken["belt_gain"]
    with pytest.raises(TrajectoryFileError, match="lacks \\['belt_gain'\\]"):
        save_trajectory(tmp_path / "bad.npz", replace(traj, belt=broken))
    wrong = dict(traj.belt, belt_gain=traj.belt["belt_gain"][:, :, :16])
    with pytest.raises(TrajectoryFileError, match="'belt_gain' must have shape"):
        save_trajectory(tmp_path / "bad.npz", replace(traj, belt=wrong))
    # a file of the earlier layout (20 columns, no unknowns): refused with the command that rebuilds it, and
    # `beltarm belt-gains` reads it without them and rebuilds it in place
    earlier = {"belt_state": traj.belt["belt_state"][:, :20], "belt_command": traj.belt["belt_command"],
               "belt_gain": traj.belt["belt_gain"][:, :, :20], "belt_transition": traj.belt["belt_transition"][:, :, :20],
               "belt_observer_gain": traj.belt["belt_observer_gain"][:, :20]}
    path = tmp_path / "earlier.npz"
    save_trajectory(path, short)
    with np.load(path) as npz:
        np.savez(path, **{k: npz[k] for k in npz.files}, **earlier)
    with pytest.raises(TrajectoryFileError, match="rebuild the belt gains with `beltarm belt-gains`"):
        load_trajectory(path, config)
    assert load_trajectory(path, config, belt=False).belt is None
    proc = beltarm("belt-gains", path, "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert load_trajectory(path, config).belt["belt_state"].shape == (n + 1, 29)


def test_belt_gains_of_several_trajectories_on_two_workers(config, paper, tmp_path):
    """`beltarm belt-gains A B --workers 2`: each file's gains exactly those solved in this process."""
    pytest.importorskip("distributed")
    shorts = [head(paper, 30), head(paper, 40)]
    paths = [save_trajectory(tmp_path / f"short{i}.npz", s) for i, s in enumerate(shorts)]
    proc = beltarm("belt-gains", *paths, "--workers", 2, "--json", "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert [json.loads(line)["trajectory"] for line in proc.stdout.splitlines()] == list(map(str, paths))
    for path, short in zip(paths, shorts):
        here = with_belt_gains(config, short)
        for k in BELT_KEYS:
            np.testing.assert_array_equal(load_trajectory(path, config).belt[k], here.belt[k])


def _running_controller(arm, traj):
    """The law at the trajectory's start, enabled, and the supervisor its requests go to."""
    c = Controller(arm)
    motors = MotorState()
    motors.motor_angle[:] = arm.transmission.motor_angles(traj.joint_angle[0])
    c.control(c.estimate(motors, Timing()))
    c.enable()
    return c, GoalSupervisor(c)


def test_a_file_without_belt_gains_falls_back_to_pd_and_says_so(arm, paper):
    traj = head(paper, 40)
    c, supervisor = _running_controller(arm, traj)
    reply = supervisor.handle("run", {"trajectory": traj, "feedback": "belt_lqr"})
    assert reply["ok"] and "tracking with pd" in reply["feedback_note"]
    assert c.run.extra["feedback"] == "pd" and "belt-gains" in c.run.extra["feedback_note"]


def test_the_feedback_tick_allocates_nothing_and_uses_the_pending_command(arm, config, paper):
    import tracemalloc

    from beltarmd.control.tracking import BeltStateFeedback

    traj = with_belt_gains(config, head(paper, 30))
    fb = BeltStateFeedback(traj, arm.transmission)
    motors, estimate, pending = MotorState(), Estimate(), np.zeros(4)
    mu, mu_dot = motors.motor_angle, motors.motor_velocity
    theta, theta_dot = estimate.joint_angle_pred, estimate.joint_velocity     # the observer's start: predicted
    z = traj.belt["belt_state"]
    tau = np.zeros(4)

    def tick(k):
        mu[:], mu_dot[:], pending[:] = z[k, 8:12], z[k, 12:16], z[k, 16:20]
        theta[:], theta_dot[:] = z[k, 0:4], z[k, 4:8]
        return fb.torque(k * H + 1e-7, motors, estimate, pending, tau)

    for k in range(5):                                 # on the nominal: the nominal command
        assert not tick(k)
        np.testing.assert_allclose(tau, arm.transmission.joint_torques(traj.belt["belt_command"][k]), atol=1e-6)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for k in range(5, 25):
        tick(k)
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.size_diff for s in after.compare_to(before, "filename") if "tracking.py" in str(s.traceback))
    assert grown <= 0
    # another pending command changes the command by the gain's pending columns
    tick(25)
    u_nominal = tau.copy()
    fb._row = 24                                        # same tick again, pending +0.1 Nm on motor 1
    mu[:], mu_dot[:], pending[:] = z[25, 8:12], z[25, 12:16], z[25, 16:20] + [0.1, 0, 0, 0]
    fb._z[:] = z[24]
    fb._q[:] = 0.0
    fb.torque(25 * H + 1e-7, motors, estimate, pending, tau)
    expected = u_nominal - arm.transmission.joint_torques(traj.belt["belt_gain"][25][:, 16] * 0.1)
    np.testing.assert_allclose(tau, expected, atol=1e-6)


def beltarm(*args):
    return subprocess.run([sys.executable, "-m", "beltarmd.cli.beltarm", *map(str, args)], capture_output=True,
                          text=True, cwd=REPO)


def test_lockstep_figures_beat_pd(config, paper, tmp_path):
    """`beltarm cosim --feedback belt_lqr --json` on the paper trajectory against the plant's truth: the issue's
    targets, and better than feed-forward + PD on every figure."""
    path = save_trajectory(tmp_path / "paper_belt.npz", with_belt_gains(config, paper))
    figures = {}
    for feedback in ("belt_lqr", "pd"):
        proc = beltarm("cosim", "--trajectory", path, "--feedback", feedback, "--json")
        assert proc.returncode == 0, proc.stderr
        figures[feedback] = s = json.loads(proc.stdout.strip().splitlines()[-1])
        assert s["goal_state"] == "done" and s["faults"] == [] and s["truth"] is True
    belt, pd = figures["belt_lqr"], figures["pd"]
    assert belt["feedback"] == "belt_lqr"
    assert belt["rms_error_rad"] <= 0.7e-3 and belt["final_error_rad"] <= 0.5e-3
    assert belt["max_motor_torque_Nm"] <= 6.0
    assert belt["residual_vibration_rad"] <= 0.4e-3          # target 0.2 mrad: the encoder's quantum is 0.76
    for key in ("rms_error_rad", "final_error_rad", "max_error_rad", "residual_vibration_rad"):
        assert belt[key] < pd[key], key


def test_the_observer_learns_another_payload_and_softer_belts(config, tmp_path):
    """Robustness (the controller keeps the nominal model): on plants built with 1.2 kg payload and with
    every belt 20 % softer, `beltarm cosim --feedback belt_lqr --json` tracks the paper trajectory within
    twice the nominal targets, and its run report says what the observer learnt: the payload 0.2 kg
    heavier, the belts softer (epsilon < 0; motor 1's belt carries least torque on this task)."""
    sys.path.insert(0, str(REPO / "tools"))
    from bench_tracking import perturbed_fmu

    plants = {"payload": perturbed_fmu(config, "payload", 1.2, tmp_path),
              "K_mu": perturbed_fmu(config, "K_mu", 0.8, tmp_path)}
    figures = {}
    for what, fmu in plants.items():
        proc = beltarm("cosim", "--trajectory", "paper_actuation", "--feedback", "belt_lqr", "--fmu", fmu, "--json")
        assert proc.returncode == 0, proc.stderr
        figures[what] = s = json.loads(proc.stdout.strip().splitlines()[-1])
        assert s["goal_state"] == "done" and s["truth"] is True
        assert s["rms_error_rad"] <= 1.4e-3 and s["final_error_rad"] <= 1.0e-3, s
        assert s["residual_vibration_rad"] <= 0.4e-3, s
    learnt = figures["payload"]["estimates"]
    assert learnt["payload_error_kg"] == pytest.approx(0.2, abs=0.05)
    assert np.abs(learnt["belt_stiffness_error"][1:]).max() < 0.05
    learnt = figures["K_mu"]["estimates"]
    assert abs(learnt["payload_error_kg"]) < 0.05
    assert all(-0.3 < e < -0.1 for e in learnt["belt_stiffness_error"][1:]), learnt


def test_cosim_exits_nonzero_when_the_run_aborts(config, paper):
    """The rigid iLQR gains on the compliant plant abort the paper trajectory on the path tolerance."""
    proc = beltarm("cosim", "--trajectory", "paper_actuation", "--feedback", "ilqr", "--json")
    s = json.loads(proc.stdout.strip().splitlines()[-1])
    assert s["goal_state"] == "aborted" and proc.returncode == 1


def test_the_fast_trajectory_is_within_the_motors_ranges_and_has_belt_gains(arm, config):
    """fast_actuation_0p5s (the hard case) was refused at 221 rad/s on motor 2; replanned with the velocity
    penalty it stays inside the +-200 rad/s field and the controller accepts it."""
    from beltarmd.planning.velocity_limits import motor_velocity_ranges

    fast = TrajectoryLibrary(config=config).load("fast_actuation_0p5s")
    assert fast.duration_s == pytest.approx(0.5) and fast.belt is not None
    mu_dot = np.abs(fast.joint_velocity @ arm.transmission.S_T).max(axis=0)
    assert (mu_dot < motor_velocity_ranges(arm)).all(), mu_dot
    c, supervisor = _running_controller(arm, fast)
    reply = supervisor.handle("run", {"trajectory": fast, "feedback": "belt_lqr"})
    assert reply["ok"], reply
    assert "feedback_note" not in reply and c.run.extra["feedback"] == "belt_lqr"


def test_velocity_penalty_gradient_and_hessian(arm):
    from beltarmd.planning.velocity_limits import VelocityLimitedCost

    rng = np.random.default_rng(1)
    n = 5
    xs = rng.normal(size=(n + 1, 8)) * np.r_[np.full(4, 3.5), np.full(4, 60.0)]
    us = rng.normal(size=(n, 4))
    cost = VelocityLimitedCost(np.zeros(8), [0.1] * 8, [10.0] * 4, [1.0] * 8, 1e-3, S=arm.transmission.S,
                               v_soft=np.full(4, 100.0), lower=arm.joint_lower_rad + 0.05,
                               upper=arm.joint_upper_rad - 0.05)
    assert (cost._excess(xs[:-1]) != 0).any() and (cost._joint_excess(xs[:-1]) != 0).any()
    lx, _ = cost.running_gradients(xs, us)
    eps = 1e-3                                        # the penalties are piecewise quadratic: central differences exact
    for k, i in [(0, 0), (1, 5), (3, 7), (2, 2)]:
        d = np.zeros_like(xs)
        d[k, i] = eps
        numeric = (cost.total(xs + d, us) - cost.total(xs - d, us)) / (2 * eps)
        assert numeric == pytest.approx(lx[k, i], rel=1e-4, abs=1e-8)
    H = cost.running_hessians(xs, us)                 # [u, x] blocks: the penalties touch x only
    assert H.shape == (n, 12, 12) and np.allclose(H, H.transpose(0, 2, 1)) and not H[:, :4].any()


def test_lockstep_fast_trajectory_figures(config):
    proc = beltarm("cosim", "--trajectory", "fast_actuation_0p5s", "--feedback", "belt_lqr", "--json")
    assert proc.returncode == 0, proc.stderr
    s = json.loads(proc.stdout.strip().splitlines()[-1])
    assert s["goal_state"] == "done" and s["feedback"] == "belt_lqr"
    assert s["rms_error_rad"] <= 3e-3 and s["final_error_rad"] <= 1e-3 and s["max_motor_torque_Nm"] <= 6.0
