"""``beltarmctl``: command a running beltarmd over zenoh.

    beltarmctl [--connect EP] [--arm ID] [--tls-ca PEM --tls-cert PEM --tls-key PEM] status [--json]
    beltarmctl enable | disable | estop | reset | list
    beltarmctl goto Q1 Q2 Q3 Q4 | --tool X Z PITCH ROLL [--profile smooth|energy|time] [--duration S] [--wait]
    beltarmctl run FILE_OR_NAME [--wait] [--timeout S] [--json]
    beltarmctl watch [--seconds S] [--json]

Exit status: 0 done; 1 refused, not reached, timed out, or a query the daemon did not answer in time (with
the daemon's own answer when it could be read afterwards); 2 bad input or no daemon answering.

``watch`` shows the newest state when it cannot keep up (the rest are counted, not queued) and ends with
what it saw: messages, their rate over the arm's stamps, gaps in their sequence numbers.
"""
from __future__ import annotations

import argparse
import sys
import time

from ..control import FEEDBACKS
from ..planning import PROFILES
from ..client import DEFAULT_ENDPOINT, Client, QueryTimedOut
from .common import print_json, user_errors

STATUS_LOOP_KEYS = ("rate_hz", "ticks", "overruns", "jitter_p99_us", "jitter_max_us", "compute_p50_us",
                    "compute_p99_us")
RUN_KEYS = ("rms_error_rad", "final_error_rad", "max_motor_torque_Nm", "qp_active_ticks", "duration_s", "truth")


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--connect", metavar="EP", default=argparse.SUPPRESS,
                        help=f"zenoh endpoint of the daemon (default {DEFAULT_ENDPOINT}: the socket of this user's daemon)")
    common.add_argument("--arm", metavar="ID", default=argparse.SUPPRESS, help="arm id (default arm1)")
    common.add_argument("--query-timeout", type=float, metavar="S", default=argparse.SUPPRESS,
                        help="seconds to wait for a reply (default 2)")
    for opt, what in (("--tls-ca", "the root CA certificate"), ("--tls-cert", "this client's certificate"),
                      ("--tls-key", "this client's private key")):
        common.add_argument(opt, metavar="PEM", default=argparse.SUPPRESS,
                            help=f"mutual TLS (tls/... endpoints): {what}; give all three")
    p = argparse.ArgumentParser(prog="beltarmctl", description="command a running beltarmd over zenoh",
                                parents=[common])
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    s = sub.add_parser("status", parents=[common], help="mode, state, faults, loop figures")
    s.add_argument("--json", action="store_true")
    for name, text in (("enable", "DISABLED -> HOLD"), ("disable", "motors off"),
                       ("estop", "FAULT: damp, then motors off (reset to clear)"), ("reset", "FAULT -> DISABLED"),
                       ("list", "the daemon's trajectory library")):
        sub.add_parser(name, parents=[common], help=text).add_argument("--json", action="store_true")
    g = sub.add_parser("goto", parents=[common], help="jerk-limited move to joint angles (rad)")
    g.add_argument("joint_angle", nargs="*", metavar="Q", help="4 joint angles (rad)")
    g.add_argument("--tool", nargs=4, metavar=("X", "Z", "PITCH", "ROLL"),
                   help="instead of joint angles: the pose of robot.tool_frame in the URDF's base frame (origin on "
                        "joint 1's axis, z up): X, Z (m), pitch about y and roll about the tool's axis (rad); "
                        "refused with the reason beyond the arm's reach (the links stretched out) or the joint "
                        "ranges")
    g.add_argument("--wait", action="store_true", help="wait until reached (exit 1 if not)")
    g.add_argument("--timeout", type=float, metavar="S", help="with --wait: give up after S seconds")
    g.add_argument("--json", action="store_true")
    g.add_argument("--profile", choices=PROFILES,
                   help="smooth (ruckig), energy or time (planned; default: the daemon's planning.default_profile)")
    g.add_argument("--duration", type=float, metavar="S", help="smooth/energy: the move's duration (s)")
    r = sub.add_parser("run", parents=[common], help="track a trajectory of the library (name) or a file")
    r.add_argument("trajectory", metavar="FILE_OR_NAME")
    r.add_argument("--wait", action="store_true", help="wait for the end and print the tracking figures")
    r.add_argument("--timeout", type=float, metavar="S")
    r.add_argument("--json", action="store_true")
    r.add_argument("--feedback", choices=FEEDBACKS,
                   help="feedback law (default: the daemon's control.tracking_feedback)")
    r.add_argument("--no-feedforward", action="store_true", help="drop u_ff (a baseline)")
    w = sub.add_parser("watch", parents=[common], help="stream the state")
    w.add_argument("--seconds", type=_positive, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    w.add_argument("--json", action="store_true", help="JSON lines; the last line is a summary")
    w.add_argument("--print-rate", type=_not_negative, default=10.0, metavar="HZ",
                   help="print at most this many states per second, the newest each time (all are counted; "
                        "default 10, 0: none)")
    return p


def _positive(text: str) -> float:
    value = _number(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _not_negative(text: str) -> float:
    value = _number(text)
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def _joints(values) -> str:
    return " ".join(f"{v:+.4f}" for v in values)


def _print_reply(args, reply: dict) -> int:
    if args.json:
        print_json(reply)
    elif reply.get("ok"):
        print("ok" + "".join(f" {k}={v}" for k, v in reply.items() if k != "ok" and not isinstance(v, (list, dict))))
    else:
        print(f"refused: {reply.get('reason')}", file=sys.stderr)
    return 0 if reply.get("ok") else 1


def cmd_status(client: Client, args) -> int:
    s = client.status()
    if args.json:
        print_json({k: v for k, v in s.items() if k != "ok"})     # every key the daemon gives (README)
        return 0
    loop = s["loop"]
    answering = "" if s.get("motors", "answering") == "answering" else ", not all answering yet"
    print(f"arm {s['arm_id']}: {s['mode']}  motors {'on' if s['motors_on'] else 'off'}{answering}"
          f"{'  (simulated)' if s['simulated'] else ''}")
    print(f"  joint angle    (rad)   {_joints(s['joint_angle'])}")
    print(f"  joint velocity (rad/s) {_joints(s['joint_velocity'])}")
    print(f"  motor angle    (rad)   {_joints(s['motor_angle'])}")
    print(f"  motor torque   (Nm)    {_joints(s['motor_torque'])}")
    print(f"  faults: {'; '.join(s['faults']) or 'none'}   buses: {s['bus']}")
    if s["goal"]:
        g = s["goal"]
        print(f"  goal {g['id']} ({g['kind']}{' ' + g['name'] if g.get('name') else ''}): {g['state']}"
              f"{' - ' + g['reason'] if g.get('reason') else ''}")
    executed = f" ({loop['tick_rate_hz']:.0f} Hz executed)" if loop.get("tick_rate_hz") else ""
    print(f"  loop {loop['rate_hz']:g} Hz{executed}, {loop['ticks']} ticks, {loop['overruns']} overruns; jitter p99 "
          f"{loop['jitter_p99_us']:.0f} us max {loop['jitter_max_us']:.0f} us; compute p50 {loop['compute_p50_us']:.0f}"
          f" us p99 {loop['compute_p99_us']:.0f} us")
    return 0


def _print_plan(plan: dict) -> None:
    loss = plan.get("predicted_motor_loss_J")
    print(f"plan: {plan['profile']} -> {plan['used']}, {plan['planned_duration_s']:.3f} s, planned in "
          f"{plan['planning_ms']:.0f} ms" + ("" if loss is None else f", predicted motor loss {loss:.2f} J, peak "
                                             f"motor power {plan['predicted_peak_motor_power_W']:.0f} W")
          + (f"; fallback: {plan['fallback']}" if plan.get("fallback") else ""), file=sys.stderr)


def cmd_goto(client: Client, args) -> int:
    if bool(args.tool) == bool(args.joint_angle) or (args.joint_angle and len(args.joint_angle) != 4):
        print("error: give 4 joint angles Q1 Q2 Q3 Q4 (rad) or --tool X Z PITCH ROLL", file=sys.stderr)
        return 2
    try:
        q = [float(v) for v in args.joint_angle] if args.joint_angle else None
        tool = [float(v) for v in args.tool] if args.tool else None
    except ValueError:
        print(f"error: joint angles and tool poses must be numbers, got {args.joint_angle or args.tool}", file=sys.stderr)
        return 2
    reply = client.goto(q, wait=args.wait, timeout_s=args.timeout, profile=args.profile, duration_s=args.duration,
                        tool=tool)
    plan = reply.get("plan")
    if plan and not args.json:
        _print_plan(plan)
    if not args.wait or "state" not in reply:
        return _print_reply(args, reply)
    reached = reply["state"] == "reached" and not reply["timed_out"]
    if args.json:
        print_json(reply)
    elif reached:
        print(f"reached goal {reply['id']}: {_joints(reply['target'])}")
    else:
        why = "timed out" if reply["timed_out"] else reply["state"]
        print(f"goal {reply['id']} not reached ({why}){': ' + reply['reason'] if reply.get('reason') else ''}",
              file=sys.stderr)
    return 0 if reached else 1


def cmd_run(client: Client, args) -> int:
    reply = client.run(args.trajectory, wait=args.wait, timeout_s=args.timeout, feedback=args.feedback,
                       feedforward=False if args.no_feedforward else None)
    if not args.wait or "state" not in reply:
        return _print_reply(args, reply)
    report = reply.get("report")
    done = reply["state"] == "done" and report is not None and not reply["timed_out"]
    if not done:
        why = "timed out" if reply["timed_out"] else reply["state"]
        print(f"run {reply['id']} did not finish ({why}){': ' + reply['reason'] if reply.get('reason') else ''}",
              file=sys.stderr)
        if args.json:
            print_json({"state": reply["state"], "reason": reply.get("reason"), "timed_out": reply["timed_out"]})
        return 1
    if args.json:
        print_json({k: report[k] for k in RUN_KEYS} | {k: v for k, v in report.items() if k not in RUN_KEYS})
    else:
        print(f"run {reply['id']} ({reply.get('name')}): rms error {report['rms_error_rad'] * 1e3:.2f} mrad, final "
              f"{report['final_error_rad'] * 1e3:.2f} mrad, max |zeta| {report['max_motor_torque_Nm']:.2f} Nm, "
              f"limit active {report['qp_active_ticks']} ticks, {report['duration_s']:.3f} s "
              f"({'simulator truth' if report['truth'] else 'estimated joint angles'})")
        learnt = report.get("estimates")               # a belt_lqr run's observer
        if learnt:
            print(f"  learnt: payload {learnt['payload_error_kg']:+.3f} kg against the config's, belt stiffness "
                  + " ".join(f"{e:+.0%}" for e in learnt["belt_stiffness_error"]) + " against K_mu")
    return 0


def cmd_watch(client: Client, args) -> int:
    """The newest state at most ``--print-rate`` times a second; every message counted in zenoh's thread
    (:class:`beltarmd.client.StateStream`), so a slow terminal shows the arm now, not a backlog."""
    min_interval = 1.0 / args.print_rate if args.print_rate > 0 else None
    stream = client.newest_states(args.seconds)
    last_print = -float("inf")
    try:
        for state in stream:
            now = time.monotonic()
            if min_interval is None or now - last_print < min_interval:
                time.sleep(min(0.05, min_interval or 0.05))   # let newer states replace this one meanwhile
                continue
            last_print = now
            if args.json:
                print_json(state)
            else:
                print(f"{state['seq']:>8} {state['mode']:<8} theta {_joints(state['joint_angle'])}  "
                      f"zeta {_joints(state['motor_torque_cmd'])}", flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        stream.close()
    summary = stream.summary()
    if args.json:
        print_json(summary)
    else:
        print(f"{summary['messages']} messages, {summary['rate_hz']:.1f} Hz over {summary['span_s']:.3f} s of the "
              f"arm's stamps, {summary['gaps']} gaps ({summary['skipped']} not shown)")
    return 0 if summary["messages"] else 1


@user_errors
def main(argv=None) -> int:
    try:
        return _main(argv)
    except QueryTimedOut as exc:          # the daemon is there, just late: not a usage error (exit 1)
        print(f"error: {exc}", file=sys.stderr)
        return 1


def _main(argv) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    tls = [getattr(args, name, None) for name in ("tls_ca", "tls_cert", "tls_key")]
    if any(tls) and not all(tls):
        print("error: mutual TLS needs all of --tls-ca, --tls-cert and --tls-key", file=sys.stderr)
        return 2
    with Client(getattr(args, "connect", DEFAULT_ENDPOINT), getattr(args, "arm", "arm1"),
                timeout_s=getattr(args, "query_timeout", 2.0), tls=tuple(tls) if all(tls) else None,
                raise_refused=False) as client:
        if args.command == "status":
            return cmd_status(client, args)
        if args.command == "goto":
            return cmd_goto(client, args)
        if args.command == "run":
            return cmd_run(client, args)
        if args.command == "watch":
            return cmd_watch(client, args)
        reply = client.enable() if args.command == "enable" else client.command(args.command)
        if args.command == "list" and reply.get("ok") and not args.json:
            print("\n".join(reply["trajectories"]) or f"(no trajectories in {reply.get('directory')})")
            return 0
        return _print_reply(args, reply)


if __name__ == "__main__":
    sys.exit(main())
