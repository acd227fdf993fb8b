"""beltarm sim: the four simulated motors on the configured CAN buses, with the plant FMU as physics.

A separate process for the daemon to talk to over socketcan (vcan in the HIL VM) or, in one process,
python-can ``virtual``. Runs until SIGINT/SIGTERM or ``--seconds``; prints one JSON line of counters at
the end with ``--json``. ``--zenoh`` publishes the truth on ``beltarm/<arm_id>/sim/truth`` and serves
``beltarm/<arm_id>/sim/faults`` (a JSON object payload sets faults at run time).
"""
from __future__ import annotations

import signal
import sys
import threading
import time

from ..errors import BeltarmError
from .common import print_json


def add_parser(p):
    p.add_argument("--config", help="arm description YAML (default: config/beltarm.yaml)")
    p.add_argument("--interface", choices=("virtual", "socketcan"),
                   help="python-can interface (default: each bus's configured one)")
    p.add_argument("--channels", nargs="+", metavar="CH", help="one channel per configured bus, in order")
    p.add_argument("--fmu", metavar="FILE", help="plant FMU (default: built from the config)")
    p.add_argument("--rate", type=float, metavar="HZ", help="plant step rate (default: control.rate_hz)")
    p.add_argument("--initial", type=float, nargs=4, metavar="RAD", help="initial joint angles")
    p.add_argument("--seconds", type=float, help="stop after this long (default: until SIGINT/SIGTERM)")
    p.add_argument("--zenoh", action="store_true", help="publish the truth and serve run-time faults on zenoh")
    p.add_argument("--connect", metavar="EP", help="zenoh endpoint to connect to (default: the config's listen)")
    p.add_argument("--json", action="store_true", help="print the counters as one JSON line at the end")
    g = p.add_argument_group("faults (also settable at run time)")
    g.add_argument("--drop", type=float, metavar="F", help="fraction of replies dropped")
    g.add_argument("--delay", type=float, metavar="S", help="every reply this much later")
    g.add_argument("--silent", type=int, nargs="+", metavar="I", help="motor indices (0-3) that never answer")
    g.add_argument("--corrupt", type=float, metavar="F", help="fraction of replies corrupted")
    g.add_argument("--out-of-range", type=float, metavar="F", help="fraction of replies at the range rim")
    g.add_argument("--unknown-id", type=float, metavar="F", help="fraction of replies with an unknown id")
    g.add_argument("--bus-off", nargs="+", metavar="BUS", help="buses that are off")
    g.add_argument("--blocked-joint", type=int, metavar="J", help="joint index (0-3) the plant holds")
    g.add_argument("--seed", type=int, help="seed of the fault draws")


FAULT_OPTIONS = {"drop": "drop_fraction", "delay": "delay_s", "silent": "silent_motors",
                 "corrupt": "corrupt_fraction", "out_of_range": "out_of_range_fraction",
                 "unknown_id": "unknown_id_fraction", "bus_off": "bus_off", "blocked_joint": "blocked_joint",
                 "seed": "seed"}


def _zenoh_session(config, connect):
    from ..io.zenoh_link import open_session, session_config
    z = config["zenoh"]
    endpoint = connect or (z["listen"][0] if z["listen"] else None)
    conf = session_config(z, mode="peer", listen=[], connect=[endpoint] if endpoint else [])
    return open_session(conf, "beltarm sim")


def run(args) -> int:
    from ..description.config import load_config
    from ..sim import SimulatedArm

    config = load_config(args.config)
    if args.channels is not None and len(args.channels) != len(config["buses"]):
        raise BeltarmError(f"--channels: expected {len(config['buses'])} channels (buses "
                           f"{list(config['buses'])}), got {len(args.channels)}")
    if args.rate is not None and not 1.0 <= args.rate <= 10_000.0:
        raise BeltarmError(f"--rate: expected 1..10000 Hz, got {args.rate}")
    arm = SimulatedArm(config, fmu_path=args.fmu, interface=args.interface, channels=args.channels,
                       rate_hz=args.rate, initial_joint_angles=args.initial)
    session = None
    try:
        faults = {field: getattr(args, opt) for opt, field in FAULT_OPTIONS.items() if getattr(args, opt) is not None}
        try:
            arm.faults.update(**faults)
        except ValueError as exc:
            raise BeltarmError(str(exc)) from None
        unknown = sorted(set(arm.faults.bus_off) - set(config["buses"]))
        if unknown:
            raise BeltarmError(f"--bus-off: unknown bus(es) {unknown}; buses are {list(config['buses'])}")
        if args.zenoh:
            session = _zenoh_session(config, args.connect)
            arm.publish_truth(session)
            arm.serve_faults(session)
        stop = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        arm.start()
        buses = ", ".join(f"{name}={link.bus.channel_info}" for name, link in zip(config["buses"], arm._links))
        print(f"beltarm sim: {config.arm_id} on {buses}, {arm.rate_hz:g} Hz"
              + (" (truth on zenoh)" if session else ""), file=sys.stderr, flush=True)
        started = time.monotonic()
        while not stop.wait(0.1):
            if arm.error is not None:
                raise BeltarmError(f"the simulator stopped: {arm.error}")
            if args.seconds is not None and time.monotonic() - started >= args.seconds:
                break
        if args.json:
            print_json({"steps": arm.steps, "free_run_steps": arm.free_run_steps, "time": arm.truth()["time"],
                        "counters": arm.counters, "faults": arm.faults.as_dict()})
        return 0
    finally:
        arm.stop()
        if session is not None:
            session.close()
