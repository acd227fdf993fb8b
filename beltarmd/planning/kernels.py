"""The iLQR's compiled inner loops (``_kernels.cpp``), and when they apply.

The C++ extension (built by pip with the package: setup.py) holds the per-knot loops of a solve: the
forward pass (RK4 with zero-order hold over all knots, the feedback law and the motor box), the RK4 step's
derivatives, the Riccati backward pass with the box-constrained policy and the goal planner's cost with its
stage matrices, one call each per iteration (or line-search step).
Its dynamics are a serial chain of revolute joints written for it (RNEA, M by CRBA,
a = M^-1 (tau - b), derivatives by dual numbers through the RNEA), checked against Pinocchio's ABA and
its derivatives (tests/test_planning_kernels.py, the paper task's rollout within 1e-9). It is used when
the extension is importable and the model is such a chain (Pinocchio's RX / RY / RZ / RevoluteUnaligned,
each joint the child of the previous one, no damping or friction); else the Python loops of
:mod:`.integrator` and :mod:`.ilqr` run (``BELTARM_PYTHON_KERNELS=1`` forces them: the reference).

Called through ctypes with C-contiguous float64 arrays; no Python object crosses into C++.
"""
from __future__ import annotations

import ctypes
import os

import numpy as np

JOINT_TYPES = {"JointModelRX": 0, "JointModelRY": 1, "JointModelRZ": 2, "JointModelRevoluteUnaligned": 3}
JOINT_DOUBLES = 30
_P = ctypes.POINTER(ctypes.c_double)


def _load():
    if os.environ.get("BELTARM_PYTHON_KERNELS"):
        return None
    try:
        from . import _kernels
    except ImportError:
        return None
    lib = ctypes.CDLL(_kernels.__file__)
    if lib.bk_abi() != 1:
        return None
    i, d, p = ctypes.c_int, ctypes.c_double, ctypes.c_void_p
    lib.bk_aba.argtypes = [p, i, i, p, p, p, p, p, p]
    lib.bk_rollout.argtypes = [p, i, i, p, p, p, p, p, p, p, p, i, d, p, p]
    lib.bk_derivatives.argtypes = [p, i, i, p, p, p, d, p]
    lib.bk_backward.argtypes = [i, i, i, p, p, p, d, p, p, p, p, p, p]
    lib.bk_box_qp.argtypes = [p, p, p, p, i, p, p]
    lib.bk_loss_cost.argtypes = [i, i, p, p, p, p, p, p, d, p, p, d, p, d, d, p, p]
    for f in (lib.bk_aba, lib.bk_rollout, lib.bk_derivatives, lib.bk_backward, lib.bk_box_qp, lib.bk_loss_cost):
        f.restype = ctypes.c_int
    return lib


_LIB = _load()


def available() -> bool:
    return _LIB is not None


def _ptr(a):
    return None if a is None else a.ctypes.data


def _c(a):
    return None if a is None else np.ascontiguousarray(a, dtype=float)


def chain_of(model) -> np.ndarray | None:
    """The flat chain description of a Pinocchio model for the kernels, or None if it is not a serial
    chain of the supported revolute joints (then the Python loops run)."""
    n = model.njoints - 1
    if n < 1 or n > 8 or model.nq != n or model.nv != n:
        return None
    if np.any(np.asarray(model.damping)) or np.any(np.asarray(model.friction)):
        return None
    out = np.zeros(JOINT_DOUBLES * n + 3)
    for i in range(1, n + 1):
        joint = model.joints[i]
        kind = JOINT_TYPES.get(joint.shortname())
        if kind is None or model.parents[i] != i - 1:
            return None
        axis = {0: [1.0, 0, 0], 1: [0, 1.0, 0], 2: [0, 0, 1.0]}.get(kind)
        if axis is None:
            axis = np.asarray(joint.extract().axis, float)
        placement, inertia = model.jointPlacements[i], model.inertias[i]
        b = out[JOINT_DOUBLES * (i - 1):JOINT_DOUBLES * i]
        b[0] = kind
        b[1:4] = axis
        b[4:13] = np.asarray(placement.rotation).ravel()
        b[13:16] = placement.translation
        b[16] = inertia.mass
        b[17:20] = inertia.lever
        b[20:29] = np.asarray(inertia.inertia).ravel()
        b[29] = model.armature[i - 1]
    gravity = model.gravity
    if np.any(np.asarray(gravity.angular)):
        return None
    out[-3:] = gravity.linear
    return out


def _check(rc: int, what: str) -> None:
    if rc != 0:
        raise FloatingPointError(f"kernels: {what} failed ({rc}): the joint-space inertia was not positive definite")


def aba(chain: np.ndarray, q, v, tau, derivatives: bool = False):
    """a (M, n) at M points; with ``derivatives`` also (a_x (M, n, 2n), a_tau (M, n, n))."""
    q, v, tau = (np.ascontiguousarray(np.atleast_2d(x), dtype=float) for x in (q, v, tau))
    m, n = q.shape
    a = np.empty((m, n))
    a_x = np.empty((m, n, 2 * n)) if derivatives else None
    a_tau = np.empty((m, n, n)) if derivatives else None
    _check(_LIB.bk_aba(_ptr(chain), n, m, _ptr(q), _ptr(v), _ptr(tau), _ptr(a), _ptr(a_x), _ptr(a_tau)), "aba")
    return (a, a_x, a_tau) if derivatives else a


def rollout(chain, x0, offset, gain, control_map, limit, motor_map, motor_inv, H, h: float):
    """The forward pass (``integrator.rollout``'s law, ``offset`` = u_ff - K x_ref): (xs, us)."""
    offset = _c(offset)
    n, nu = offset.shape
    nx = len(x0)
    xs = np.empty((n + 1, nx))
    us = np.empty((n, nu))
    gain, H = _c(gain), _c(H)
    rc = _LIB.bk_rollout(_ptr(chain), nu, n, _ptr(_c(x0)), _ptr(offset), _ptr(gain), _ptr(_c(control_map)),
                         _ptr(_c(limit)), _ptr(_c(motor_map)), _ptr(_c(motor_inv)), _ptr(H),
                         0 if H is None else H.shape[-1], float(h), _ptr(xs), _ptr(us))
    if rc != 1:          # 1: diverged, the states from there on NaN (the cost says so)
        _check(rc, "rollout")
    return xs, us


def derivatives(chain, xs, us, control_map, h: float) -> np.ndarray:
    """[A B] (N, nx, nx + nu) of the RK4 steps (``integrator.rk4_derivatives``)."""
    xs, us = _c(xs), _c(us)
    n, nu = us.shape
    nx = xs.shape[1]
    AB = np.empty((n, nx, nx + nu))
    _check(_LIB.bk_derivatives(_ptr(chain), nu, n, _ptr(xs), _ptr(us), _ptr(_c(control_map)), float(h), _ptr(AB)),
           "derivatives")
    return AB


def backward(F, L, V, reg: float, limit, z_nom, motor_map, motor_inv):
    """(G (N, nu, nx+1), Hs (N, hz, hz)) or None if a Q_uu was not positive definite (``ILQR.backward``)."""
    F, L, V = _c(F), _c(L), _c(V)
    n, nv, hz = F.shape
    nx = nv - 1
    nu = hz - nv
    G = np.empty((n, nu, nv))
    Hs = np.empty((n, hz, hz))
    rc = _LIB.bk_backward(n, nx, nu, _ptr(F), _ptr(L), _ptr(V), float(reg), _ptr(_c(limit)), _ptr(_c(z_nom)),
                          _ptr(_c(motor_map)), _ptr(_c(motor_inv)), _ptr(G), _ptr(Hs))
    if rc < 0:
        raise ValueError(f"kernels: backward pass refused its sizes (nu = {nu})")
    return None if rc else (G, Hs)


def box_qp(P, q, lo, hi):
    """(w, clamped): the exact minimiser of 1/2 w^T P w + q^T w on lo <= w <= hi (active set by enumeration)."""
    P, q, lo, hi = (_c(x) for x in (P, q, lo, hi))
    n = len(q)
    w = np.empty(n)
    clamped = np.zeros(n, dtype=np.intc)
    rc = _LIB.bk_box_qp(_ptr(P), _ptr(q), _ptr(lo), _ptr(hi), n, _ptr(w), _ptr(clamped))
    if rc:
        raise ValueError("kernels: box QP without a KKT point (P not positive definite?)")
    return w, clamped.astype(bool)


def loss_cost(cost, xs, us, matrices: bool = False):
    """(J, L (N, 3n+1, 3n+1) or None) of a :class:`.cost.MotorLossCost` (its ``total`` and
    ``stage_matrices``, the Python reference)."""
    xs, us = _c(xs), _c(us)
    n, nu = us.shape
    nx = xs.shape[1]
    limits = cost._limits
    sizes = {"xs": (xs.shape, (n + 1, 2 * nu)), "x_goal": (cost.x_goal.shape, (nx,)), "Q": (cost.Q.shape, (nx,)),
             "Qf": (cost.Qf.shape, (nx,)), "R": (cost.R.shape, (nu,)), "S": (np.shape(cost.S), (nu, nu))}
    if limits:
        sizes.update(joint_lower=(cost.joint_lower.shape, (nu,)), joint_upper=(cost.joint_upper.shape, (nu,)))
    wrong = [f"{k} {got} (not {want})" for k, (got, want) in sizes.items() if got != want]
    if wrong:            # the kernel reads these sizes: refused here, never read past an array
        raise ValueError("kernels: the loss cost's sizes do not fit: " + ", ".join(wrong))
    hz = nu + nx + 1
    L = np.empty((n, hz, hz)) if matrices else None
    J = np.empty(1)
    rc = _LIB.bk_loss_cost(nu, n, _ptr(xs), _ptr(us), _ptr(cost.x_goal), _ptr(cost.Q), _ptr(cost.R), _ptr(cost.Qf),
                           float(cost.dt), _ptr(cost.joint_lower if limits else None),
                           _ptr(cost.joint_upper if limits else None), float(cost.limit_weight if limits else 0.0),
                           _ptr(cost.S), float(cost.loss_weight), float(cost.loss_epsilon_W), _ptr(J), _ptr(L))
    if rc:
        raise ValueError(f"kernels: the loss cost refused its sizes ({nu} joints)")
    return float(J[0]), L
