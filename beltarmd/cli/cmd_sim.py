"""beltarm sim: the four simulated motors on the configured CAN buses, with the plant FMU as physics.

The simulated arm as hardware (``beltarmd.sim.host``: compiled, one thread), in a process of its own, on
each bus's configured interface: ``unixcan``
(the embedded default: this process hosts each bus's emulated wire, ``beltarmd.io.can.unixcan``, and
``beltarmd`` starts it as its child) or socketcan (vcan in the HIL VM). Runs until SIGINT/SIGTERM,
``--seconds``, or (``--with-parent``) its parent's end; prints one JSON line of counters at the end
with ``--json``. ``--zenoh`` opens its own zenoh session (connecting to ``--connect``, default the
config's first listen endpoint: the daemon's) that publishes the truth on ``beltarm/<arm_id>/sim/truth``
and serves ``beltarm/<arm_id>/sim/faults`` (a JSON object payload sets faults at run time).
"""
from __future__ import annotations

import os
import select
import signal
import sys
import threading
import time

from ..errors import BeltarmError
from .common import print_json


def add_parser(p):
    p.add_argument("--config", help="arm description YAML (default: config/beltarm.yaml)")
    p.add_argument("--interface", choices=("socketcan", "unixcan"),
                   help="python-can interface (default: each bus's configured one)")
    p.add_argument("--channels", nargs="+", metavar="CH", help="one channel per configured bus, in order")
    p.add_argument("--fmu", metavar="FILE", help="plant FMU (default: built from the config)")
    p.add_argument("--rate", type=float, metavar="HZ",
                   help="the grid the plant's integration is split on (default: control.rate_hz)")
    p.add_argument("--initial", type=float, nargs=4, metavar="RAD", help="initial joint angles")
    p.add_argument("--seconds", type=float, help="stop after this long (default: until SIGINT/SIGTERM)")
    p.add_argument("--zenoh", action="store_true", help="publish the truth and serve run-time faults on zenoh")
    p.add_argument("--connect", metavar="EP", action="append",
                   help="zenoh endpoint to connect to (repeatable; default: the config's first listen endpoint)")
    p.add_argument("--adapter-latency-us", type=float, default=0.0, metavar="US",
                   help="unixcan: what the daemon's CAN adapter adds each way (a USB adapter: 250-1000 us)")
    p.add_argument("--with-parent", action="store_true",
                   help="end with the parent process (PR_SET_PDEATHSIG, and end of file on stdin)")
    p.add_argument("--ready-fd", type=int, metavar="FD", help="write one line to FD once the buses answer")
    p.add_argument("--realtime-priority", type=int, default=0, metavar="P",
                   help="SCHED_FIFO priority of the motors' and wires' threads where permitted (0: none)")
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
    from ..io.zenoh_interface import open_session, session_config
    z = config.zenoh
    endpoints = connect or (z.listen[:1] if z.listen else z.connect)
    # The truth is put from the motors' thread: under congestion (zenoh's transmit thread, normal priority,
    # slowed by other processes) a put waits up to wait_before_drop (zenoh's default 1 ms) before it drops
    # the sample, and the motors answer late for as long. A truth sample dropped at once costs nothing.
    tls, extra = config.security.tls, {"transport/link/tx/queue/congestion_control/drop/wait_before_drop": 1}
    if tls.certificate:                     # the daemon's endpoints are tls/...: the arm's certificate
        from pathlib import Path

        from ..io.zenoh_security import tls_link
        base = Path(config.path).parent
        extra["transport/link/tls"] = tls_link(*(str((base / getattr(tls, k)).resolve())
                                                 for k in ("root_ca_certificate", "certificate", "private_key")))
    conf = session_config(z, mode="peer", listen=[], connect=list(endpoints), extra=extra)
    return open_session(conf, "beltarm sim")


def _die_with_parent(stop: threading.Event) -> None:
    """SIGTERM when the parent ends (PR_SET_PDEATHSIG), and ``stop`` at end of file on stdin (the parent's
    pipe: closed by the kernel whenever the parent ends, SIGKILL included)."""
    import ctypes
    PR_SET_PDEATHSIG = 1
    parent = os.getppid()
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:                 # the parent ended before prctl
        stop.set()

    def watch():
        while not stop.is_set():
            ready, _, _ = select.select([0], [], [], 0.5)
            if ready and not os.read(0, 4096):
                stop.set()
                return
    threading.Thread(target=watch, name="beltarm-sim-parent", daemon=True).start()


def run(args) -> int:
    from ..description.config import load_config

    config = load_config(args.config)
    if args.channels is not None and len(args.channels) != len(config.buses):
        raise BeltarmError(f"--channels: expected {len(config.buses)} channels (buses "
                           f"{list(config.buses)}), got {len(args.channels)}")
    if args.rate is not None and not 1.0 <= args.rate <= 10_000.0:
        raise BeltarmError(f"--rate: expected 1..10000 Hz, got {args.rate}")
    if not 0.0 <= args.adapter_latency_us <= 100_000.0:
        raise BeltarmError(f"--adapter-latency-us: expected 0..100000, got {args.adapter_latency_us}")
    stop = threading.Event()          # set by the parent's watch (a thread)
    signalled: list = []              # what a signal handler does: no lock (a handler runs in the main thread,
    for sig in (signal.SIGINT, signal.SIGTERM):   # maybe inside stop.wait's own lock: stop.set() there hangs)
        signal.signal(sig, lambda signum, _frame: signalled.append(signum))
    if args.with_parent:
        _die_with_parent(stop)
    arm = _simulated_arm(config, args)
    session = None
    try:
        faults = {field: getattr(args, opt) for opt, field in FAULT_OPTIONS.items() if getattr(args, opt) is not None}
        try:
            arm.set_faults(faults)
        except ValueError as exc:
            raise BeltarmError(f"--{str(exc).split(':')[0].replace('_', '-')}: {exc}" if "bus" in str(exc)
                               else str(exc)) from None
        realtime = _realtime(args.realtime_priority)     # inherited by the thread started now
        arm.start()
        if realtime:                               # zenoh's threads: normal scheduling
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        buses = ", ".join(f"{name}={info}" for name, info in arm.channel_info.items())
        if args.zenoh:
            session = _zenoh_session(config, args.connect)
            arm.publish_truth(session)
            arm.serve_faults(session)
        from ..daemon.privileges import drop_privileges
        for step in drop_privileges():             # set up (wires bound, thread scheduled): nothing more to ask for
            print(f"beltarm sim: could not give up {step}", file=sys.stderr)
        if args.ready_fd is not None:              # the buses answer from now on: the daemon may open its side
            with os.fdopen(args.ready_fd, "w") as ready:
                ready.write(f"ready {os.getpid()}\n")
        print(f"beltarm sim: {config.arm_id} on {buses}, plant on the wire's clock"
              + (" (truth on zenoh)" if session else ""), file=sys.stderr, flush=True)
        started = time.monotonic()
        while not signalled and not stop.is_set():
            time.sleep(0.1)
            if args.seconds is not None and time.monotonic() - started >= args.seconds:
                break
        if args.json:
            clock = arm.plant_clock()
            print_json({"time": clock["time"], "counters": arm.counters, "faults": arm.faults.as_dict(),
                        "busy_s": arm.busy_s(), "wall_s": time.monotonic() - started})
        return 0
    finally:
        arm.stop()
        if session is not None:            # bounded: with the daemon gone its peer is gone, and zenoh's
            closing = threading.Thread(target=session.close, daemon=True)   # close can wait seconds for it
            closing.start()
            closing.join(SESSION_CLOSE_S)
            if closing.is_alive():         # the interpreter's exit would wait for it again: end here
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(0 if sys.exc_info()[0] is None else 1)   # (an error on the way out: 1)


def _simulated_arm(config, args):
    """The simulated arm (``beltarmd.sim.host``) on each bus's unixcan wire or socketcan interface."""
    from ..sim.host import SimHost
    interfaces = {args.interface or bus.interface for bus in config.buses.values()}
    if not interfaces <= {"unixcan", "socketcan"}:
        raise BeltarmError(f"beltarm sim runs the arm on unixcan or socketcan buses, not {sorted(interfaces)} "
                           "(python-can 'virtual' buses have no wire for compiled motors to answer on)")
    try:
        return SimHost(config, fmu_path=args.fmu, interface=args.interface, channels=args.channels,
                       rate_hz=args.rate, initial_joint_angles=args.initial,
                       adapter_latency_s=args.adapter_latency_us * 1e-6)
    except OSError as exc:
        raise BeltarmError(f"cannot host the simulated arm's CAN wires: {exc}") from None


SESSION_CLOSE_S = 2.0   # the longest the simulator waits for its zenoh session to close when it ends


def _realtime(priority: int) -> bool:
    if priority <= 0:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(min(priority, 99)))
        return True
    except OSError as exc:
        print(f"beltarm sim: SCHED_FIFO {priority} not permitted ({exc})", file=sys.stderr)
        return False
