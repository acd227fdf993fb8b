"""beltarm view: the running arm in Foxglove (a live WebSocket server; ``--record`` the same channels into
MCAP) and, with ``--ros2``, ``/joint_states`` for ROS 2 over rmw_zenoh. A zenoh client of the daemon like
``beltarmctl``: it sends commands under its own identity (its certificate with TLS) and the daemon's
access control decides. The channels, services and formats: ``docs/viewer.md``.
"""
from __future__ import annotations

import argparse
import signal
import sys

from ..client import DEFAULT_ENDPOINT
from ..errors import BeltarmError


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def add_parser(p):
    p.add_argument("--connect", metavar="EP", action="append",
                   help=f"zenoh endpoint of the daemon (default {DEFAULT_ENDPOINT}; repeat for several)")
    p.add_argument("--arm", metavar="ID", default="arm1", help="arm id (default arm1)")
    p.add_argument("--port", type=int, default=8765, help="the Foxglove WebSocket port (default 8765; 0: any free)")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1)")
    p.add_argument("--rate-hz", type=_positive, default=100.0, metavar="HZ",
                   help="/joint_states rate, decimated from the state stream (default 100)")
    p.add_argument("--config", help="the arm's description YAML, for the URDF and joint names "
                                    "(default: config/beltarm.yaml)")
    p.add_argument("--urdf", help="serve and name joints from this URDF instead of the config's")
    p.add_argument("--record", metavar="F.mcap", help="also write the same channels into this new MCAP file")
    p.add_argument("--ros2", action="store_true", help="also publish /joint_states for ROS 2 over rmw_zenoh")
    p.add_argument("--ros-domain", type=int, default=0, metavar="D", help="ROS_DOMAIN_ID (default 0)")
    p.add_argument("--ros-distro", default="jazzy", choices=("humble", "jazzy", "kilted", "lyrical", "rolling"),
                   help="the ROS 2 distribution of the subscribers: its type hash in the key "
                        "(humble: TypeHashNotSupported; default jazzy)")
    p.add_argument("--ros-connect", metavar="EP", action="append",
                   help="the zenoh router of the ROS 2 network (default: the daemon's endpoint)")
    p.add_argument("--query-timeout", type=_positive, default=2.0, metavar="S",
                   help="seconds to wait for the daemon's reply (default 2)")
    for opt, what in (("--tls-ca", "the root CA certificate"), ("--tls-cert", "this viewer's certificate"),
                      ("--tls-key", "this viewer's private key")):
        p.add_argument(opt, metavar="PEM", help=f"mutual TLS (tls/... endpoints): {what}; give all three")


def run(args) -> int:
    from ..viewer.server import Viewer

    tls = [args.tls_ca, args.tls_cert, args.tls_key]
    if any(tls) and not all(tls):
        raise BeltarmError("mutual TLS needs all of --tls-ca, --tls-cert and --tls-key")

    def on_event(level: str, text: str) -> None:
        print(f"{level}: {text}", file=sys.stderr, flush=True)

    viewer = Viewer(args.connect or [DEFAULT_ENDPOINT], arm_id=args.arm, port=args.port, host=args.host,
                    rate_hz=args.rate_hz, config=args.config, urdf=args.urdf, tls=tuple(tls) if all(tls) else None,
                    ros2=args.ros2, ros_connect=args.ros_connect, ros_domain=args.ros_domain,
                    ros_distro=args.ros_distro, record=args.record, query_timeout_s=args.query_timeout,
                    on_event=on_event)

    stopping: list = []                     # the handler only says so (no lock): the main loop closes the viewer

    def stop(signum, frame):
        stopping.append(signum)
    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    try:
        print(f"Foxglove: ws://{args.host}:{viewer.port} (open a connection to it; layout: "
              f"config/foxglove-layout.json)", flush=True)
        if viewer.ros2 is not None:
            print(f"ROS 2: /joint_states on {viewer.ros2.key}", flush=True)
        if args.record:
            print(f"recording to {args.record}", flush=True)
        while not stopping and not viewer.wait(0.2):
            pass
    finally:
        viewer.close()
    return 0
