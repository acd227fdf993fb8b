#!/usr/bin/env python3
"""Benchmark of the CAN motor layer: per-tick I/O cost of 4 motors on 2 buses.

Prints (µs, median / p99 / max over --ticks ticks):
  * the codec: encode one command, decode one reply;
  * MotorBus alone on python-can `virtual` buses: send_commands (encode + write 4 frames), collect (read + check 4 replies already
    waiting) — the daemon's own cost per tick;
  * a whole tick against the compiled simulated arm hosted in the same process (``beltarmd.sim.host``, its
    own thread, on unixcan wires in real time): send_commands + collect until all 4 replies are in, the
    wire's arbitration, the motors' firmware and the plant FMU's integration to each command's end included;
and the bus loads of the configured layout and the quantisation of the codec (motor and joint space).

    .venv/bin/python tools/bench_can.py [--config FILE] [--ticks N] [--json]
"""
from __future__ import annotations

import argparse
import gc
import json
import shutil
import tempfile
import time
import uuid

import can
import numpy as np

from beltarmd.description.config import load_config
from beltarmd.io.can.busload import bus_loads
from beltarmd.io.can.mit import MitCodec
from beltarmd.io.can.motors import MotorBus, open_buses
from beltarmd.io.can.unixcan import UnixCanBus
from beltarmd.model.arm import load_arm
from beltarmd.sim.firmware import pack_reply
from beltarmd.sim.host import SimHost


def figures(samples_s) -> dict:
    us = np.asarray(samples_s) * 1e6
    return {"p50_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)), "max_us": float(us.max())}


def bench_codec(codec: MitCodec, n: int) -> dict:
    out = bytearray(8)
    t0 = time.perf_counter()
    for k in range(n):
        codec.encode_command(out, 0.1 * (k % 7), 1.0, 20.0, 0.05, 0.5)
    t1 = time.perf_counter()
    codec.encode_reply(out, 1, 0.3, 1.0, 0.5)
    for _ in range(n):
        codec.decode_reply(out)
    t2 = time.perf_counter()
    return {"encode_command_us": (t1 - t0) / n * 1e6, "decode_reply_us": (t2 - t1) / n * 1e6}


def bench_motorbus_alone(config, ticks: int) -> dict:
    """MotorBus with the replies already queued by a peer that plays the motors."""
    channels = {name: f"bench-{name}-{uuid.uuid4().hex[:6]}" for name in config.buses}
    buses = open_buses(config, channels, "virtual")
    peers = {name: can.Bus(interface="virtual", channel=ch) for name, ch in channels.items()}
    mb = MotorBus(config, buses)
    codecs = mb.codecs
    replies = []
    for i, m in enumerate(config.motors):   # in the reply length of each motor's firmware
        data = bytearray(8)
        pack_reply(data, m.can_id, 0.1, 0.0, 0.2, codecs[i], mb.reply_bytes[i], 24.0)
        replies.append((peers[m.bus], can.Message(arbitration_id=0, is_extended_id=False,
                                                     data=data[:mb.reply_bytes[i]])))
    p = np.full(4, 0.1)
    z = np.zeros(4)
    send_s, collect_s = [], []
    for _ in range(ticks):
        t0 = time.perf_counter()
        mb.send_commands(p, z, z + 20.0, z + 0.05, z + 0.2)
        t1 = time.perf_counter()
        send_s.append(t1 - t0)
        for peer in peers.values():          # the motors read their commands (not timed)
            while peer.recv(0.0) is not None:
                pass
        for peer, msg in replies:
            peer.send(msg)
        t2 = time.perf_counter()
        state = mb.read(time.monotonic() + 0.1)
        collect_s.append(time.perf_counter() - t2)
        assert state.fresh.all()
    mb.close()
    for bus in list(buses.values()) + list(peers.values()):
        bus.shutdown()
    return {"send_commands": figures(send_s), "collect": figures(collect_s),
            "tick": figures(np.add(send_s, collect_s))}


def bench_with_sim(config, ticks: int) -> dict:
    """Whole ticks against the simulated arm in this process, holding a pose with motor PD."""
    import pinocchio as pin

    arm = load_arm(config)
    q = np.array([0.5, 0.6, 0.3, 0.2])
    g = pin.computeGeneralizedGravity(arm.model, arm.model.createData(), q)
    zeta_ff = arm.transmission.motor_torques(g)
    mu_des = arm.transmission.motor_angles(q) + zeta_ff / arm.K_mu
    kp, kd, zero = np.array([20.0, 20.0, 10.0, 10.0]), np.array([0.05, 0.05, 0.03, 0.03]), np.zeros(4)
    runtime_dir = tempfile.mkdtemp(prefix="beltarm-bench-")
    sim = SimHost(config, interface="unixcan", initial_joint_angles=list(q), runtime_dir=runtime_dir).start()
    buses = {name: UnixCanBus(bus.channel, bus.bitrate, runtime_dir=runtime_dir)
             for name, bus in config.buses.items()}
    mb = MotorBus(config, buses)
    period = 1.0 / config.control.rate_hz
    mb.enable()
    mb.read(time.monotonic() + 0.5)
    tick_s = []
    before = sim.counters
    gc.disable()
    try:
        next_tick = time.monotonic()
        for _ in range(ticks):
            next_tick += period
            t0 = time.perf_counter()
            mb.send_commands(mu_des, zero, kp, kd, zeta_ff)
            mb.read(time.monotonic() + 0.5 * period)
            tick_s.append(time.perf_counter() - t0)
            delay = next_tick - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    finally:
        gc.enable()
    stats = mb.stats
    counters = {k: v - before[k] for k, v in sim.counters.items()}
    sim.read_truth()
    truth = sim.truth()
    mb.disable()
    mb.close()
    for bus in buses.values():
        bus.shutdown()
    sim.stop()
    shutil.rmtree(runtime_dir, ignore_errors=True)
    return {"tick": figures(tick_s), "missing": int(stats.missing.sum()), "late": int(stats.late.sum()),
            "replies_in_time_fraction": 1.0 - stats.missing.sum() / (4 * ticks), "plant_segments": counters["segments"],
            "late_commands": counters["late_commands"], "idle_steps": counters["idle_steps"],
            "sim_work_per_tick_us": counters["busy_ns"] * 1e-3 / ticks,
            "joint_error_rad": np.abs(truth["joint_angle"] - q).tolist()}


def quantisation(config) -> dict:
    """One quantum per field and motor: commands round (error <= half of it), replies are truncated as
    the firmware does (error < one); and what a reply's position quantum is in joint angles (theta = S^-1 mu)."""
    arm = load_arm(config)
    S_inv = arm.transmission.S_inv
    out = {}
    for m in config.motors:
        out[m.name] = MitCodec.from_config(config.motor_types[m.type]).quanta()
    q_p = np.array([out[m.name]["position"] for m in config.motors])
    out["joint_angle_per_reply_quantum_rad"] = (np.abs(S_inv) @ q_p).tolist()      # worst case
    out["joint_angle_per_command_half_quantum_rad"] = (np.abs(S_inv) @ (q_p / 2)).tolist()
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config")
    parser.add_argument("--ticks", type=int, default=3000)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    config = load_config(args.config)
    result = {
        "codec": bench_codec(MitCodec.from_config(config.motor_types[config.motors[0].type]), 20000),
        "motorbus_alone": bench_motorbus_alone(config, args.ticks),
        "with_simulated_arm": bench_with_sim(config, args.ticks),
        "bus_loads": [b.as_dict() for b in bus_loads(config)],
        "quantisation": quantisation(config),
    }
    if args.json:
        print(json.dumps(result))
        return 0
    c = result["codec"]
    print(f"codec: encode command {c['encode_command_us']:.2f} us, decode reply {c['decode_reply_us']:.2f} us")
    for name, part in (("MotorBus alone (replies waiting)", result["motorbus_alone"]),
                       ("tick against the simulated arm", result["with_simulated_arm"])):
        print(f"{name}, {args.ticks} ticks, 4 motors on 2 buses:")
        for key, f in part.items():
            if isinstance(f, dict):
                print(f"  {key:14s} p50 {f['p50_us']:7.1f} us  p99 {f['p99_us']:7.1f} us  max {f['max_us']:8.1f} us")
    s = result["with_simulated_arm"]
    print(f"  replies in time {100 * s['replies_in_time_fraction']:.2f} % (missing {s['missing']}, late {s['late']}), "
          f"plant segments {s['plant_segments']} (late commands {s['late_commands']}, idle steps {s['idle_steps']}), "
          f"joint error {max(s['joint_error_rad']) * 1e3:.3f} mrad")
    print(f"  the simulated arm's own work (4 frames in, 4 replies out, the plant's integration): "
          f"{s['sim_work_per_tick_us']:.1f} us per tick (mean)")
    for b in result["bus_loads"]:
        print(f"bus {b['name']}: {b['frames_per_tick']} frames per tick at {b['rate_hz']:g} Hz, "
              f"{b['bitrate'] / 1e6:g} Mbit/s: load {100 * b['load_nominal']:.1f} % .. {100 * b['load']:.1f} % worst case")
    q = result["quantisation"]
    m1 = q[config.motors[0].name]
    print(f"quantum ({config.motors[0].type}): position {m1['position']:.3g} rad, "
          f"velocity {m1['velocity']:.3g} rad/s, kp {m1['kp']:.3g} Nm/rad, kd {m1['kd']:.3g} Nms/rad, "
          f"torque {m1['torque']:.3g} Nm; commands round (error <= 1/2 quantum), replies truncate like the "
          f"firmware (< 1 quantum)")
    print("  in joint angles (S^-1, worst case): reply quantum "
          f"{np.round(np.array(q['joint_angle_per_reply_quantum_rad']) * 1e3, 4)} mrad, command half quantum "
          f"{np.round(np.array(q['joint_angle_per_command_half_quantum_rad']) * 1e3, 4)} mrad")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
