"""Benchmark of the plant FMU: real-time factor through fmpy's low-level FMU2Slave API, with the motor
torques set and every output read at each communication step, at 1 ms and 10 ms; and the modal
frequencies at that internal step against the modal analysis.

    .venv/bin/python tools/bench_fmu.py [--seconds 5] [--repeats 3] [--internal-step S] [--config FILE]

The machine is shared: the best of the repeats is the figure least disturbed by other load.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from fmpy.fmi2 import fmi2Real, fmi2True, fmi2ValueReference

from beltarmd.model.arm import load_arm
from beltarmd.plant import ensure_fmu
from beltarmd.plant.runner import PlantFMU
from beltarmd.plant.validation import free_vibration

OUTPUTS = ([f"{name}_{i}" for name in ("motor_angle", "motor_velocity", "joint_angle", "joint_velocity",
                                       "belt_torque") for i in range(1, 5)] + ["total_energy"])
POSES = np.array([[0.0, 0.0, 0.0, 0.0], [0.3, 0.8, -0.6, 0.4], [1.5, -1.2, 1.0, -2.0]])


def real_time_factor(path, dt: float, seconds: float, parameters: dict, preallocated: bool = False
                     ) -> tuple[float, float]:
    """(real-time factor, microseconds per step) for a swinging arm driven by a 2 Hz torque sine.

    FMU2Slave's setReal/doStep/getReal, or (``preallocated``) its ctypes-bound fmi2SetReal/fmi2DoStep/
    fmi2GetReal with the value-reference and value arrays allocated once.
    """
    with PlantFMU(path, {**parameters, "initial_joint_angle_1": 0.5}) as plant:
        fmu = plant.fmu  # fmpy's FMU2Slave: timed calls go straight to it
        torque_refs = plant.refs([f"motor_torque_{i}" for i in range(1, 5)])
        output_refs = plant.refs(OUTPUTS)
        n_in, n_out = len(torque_refs), len(output_refs)
        in_refs, in_values = (fmi2ValueReference * n_in)(*torque_refs), (fmi2Real * n_in)()
        out_refs, out_values = (fmi2ValueReference * n_out)(*output_refs), (fmi2Real * n_out)()
        steps = int(round(seconds / dt))
        t = 0.0
        start = time.perf_counter()
        for _ in range(steps):
            zeta = 0.5 * np.sin(2 * np.pi * 2.0 * t)
            values = [zeta, -zeta, 0.2 * zeta, 0.1 * zeta]
            if preallocated:
                in_values[:] = values
                fmu.fmi2SetReal(fmu.component, in_refs, n_in, in_values)
                fmu.fmi2DoStep(fmu.component, t, dt, fmi2True)
                fmu.fmi2GetReal(fmu.component, out_refs, n_out, out_values)
            else:
                fmu.setReal(torque_refs, values)
                fmu.doStep(t, dt)
                fmu.getReal(output_refs)
            t += dt
        wall = time.perf_counter() - start
    return seconds / wall, wall / steps * 1e6


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config")
    parser.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per step size")
    parser.add_argument("--internal-step", type=float, help="override the FMU's internal_step (s)")
    parser.add_argument("--repeats", type=int, default=3, help="runs per case; the best and the median are shown")
    args = parser.parse_args()
    path = ensure_fmu(args.config)
    params = {} if args.internal_step is None else {"internal_step": args.internal_step}
    with PlantFMU(path, params) as plant:
        internal_step = plant.get(["rk4_substep"])[0]
    print(f"FMU {path}")
    print(f"internal step {internal_step * 1e3:.3f} ms (RK4), {len(OUTPUTS)} outputs read and 4 inputs set per step")
    for preallocated in (False, True):
        how = ("fmi2SetReal/fmi2DoStep/fmi2GetReal, arrays allocated once" if preallocated
               else "FMU2Slave.setReal/doStep/getReal")
        print(f"through fmpy's {how}:")
        for dt in (1e-3, 1e-2):
            runs = [real_time_factor(path, dt, args.seconds, params, preallocated) for _ in range(args.repeats)]
            rtf = np.array([r[0] for r in runs])
            substeps = int(np.ceil(dt / internal_step - 1e-9))
            print(f"  communication step {dt * 1e3:5.1f} ms ({substeps:3d} sub-steps): "
                  f"{rtf.max():7.1f}x real time best, {np.median(rtf):7.1f}x median of {args.repeats}, "
                  f"{1e3 * dt / rtf.max() * 1e3:6.1f} us per step best")
    arm = load_arm(args.config)
    for pose in POSES:
        result = free_vibration(path, arm, pose, extra_parameters=params)
        print(f"pose {np.round(pose, 2)}: modes {np.round(result.measured_hz, 3)} Hz, "
              f"expected {np.round(result.expected_hz, 3)} Hz, "
              f"max |error| {100 * np.max(np.abs(result.relative_error)):.3f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
