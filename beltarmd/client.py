"""A Python client of beltarmd over zenoh (used by ``beltarmctl``; usable from user code)::

    from beltarmd.client import Client
    with Client("local") as arm:                       # the default daemon's socket (or "tcp/HOST:PORT")
        arm.enable()
        arm.goto([0.3, 0.5, 0.0, 0.0], wait=True)      # -> the goal's final record ("reached", ...)
        done = arm.run("paper_actuation", wait=True)   # -> its final record: "done" with its "report"
        for state in arm.states(seconds=1.0): ...      # decoded state messages, every one
        stream = arm.newest_states(seconds=1.0)        # the newest each time a slow reader asks ...
        for state in stream: ...
        stream.summary()                               # ... and what the stream did: rate, gaps, skipped

Every request returns the daemon's reply dict; a refused command (``{"ok": false, "reason": ...}``)
raises :class:`Refused` carrying the daemon's ``reason`` (``Client(..., raise_refused=False)`` returns
the refusal instead; :meth:`Client.request` always returns the reply). No daemon answering raises
:class:`NoReply` (a :class:`ClientError`); a daemon that did not answer within ``timeout_s`` raises
:class:`QueryTimedOut` (a :class:`ClientError`) unless its answer could be read afterwards: a command
carries the client's id, the daemon keeps its answer to that client's last command and ``status`` returns
it (``beltarmd.daemon.replies``), so a late refusal is still :class:`Refused` with the daemon's reason;
every query is asked once; the polls of ``wait=True`` wait for the goal through slow ones. An
answer from more than one replier raises :class:`ClientError` (queries are sent without
consolidation and every reply is looked at: a second queryable on the daemon's key is someone posing
as it). With ``wait=True`` a goal's final record is returned whatever its ``state`` ("reached",
"not_reached", "done", "aborted"): check it. The client opens a zenoh session in client mode (no
listening, multicast scouting off) and declares the liveliness token
``beltarm/<arm_id>/client/<token name>`` (``<CN>/<client_id>`` with TLS: the ACL lets an operator
declare tokens under its own certificate's common name only). A goal sent with ``deadman=True`` (the
default of ``wait=True``) is stopped when that token goes (``safety.client_liveliness``); a
fire-and-forget goal completes and holds.
"""
from __future__ import annotations

import json
import os
import queue
import secrets
import socket
import struct
import threading
import time
from pathlib import Path

import zenoh

from .description.sections import ENABLE_WAIT_MAX_S
from .errors import BeltarmError, ConfigError
from .queries import COMMANDS
from .io.zenoh_interface import JSON_ENCODING, STATE_DTYPE, decode_state, key, open_session, session_config
from .io.zenoh_security import certificate_common_name, check_endpoints, tls_link

DEFAULT_ENDPOINT = "local"    # the daemon's default listener: a socket only this user reaches (zenoh_interface.local_socket)
FINAL_GOAL_STATES = ("reached", "not_reached", "done", "aborted")
EARLY_POLL_S = 0.2                  # a wait polls its goal this often until shortly before its expected end
ZENOH_TIMEOUT = "Timeout"           # the error zenoh ends a query with when no reply came within its timeout


class ClientError(BeltarmError):
    """No daemon answered, or its answer was not understood."""


class NoReply(ClientError):
    """No daemon answered a query. ``waited_s``: how long the query ran; ``ended_early`` when that was well
    under ``timeout_s``: zenoh ended it at once because no daemon's queryable was reachable at that moment
    (the query was not delivered)."""

    def __init__(self, name: str, waited_s: float, timeout_s: float, endpoints):
        self.waited_s, self.timeout_s = waited_s, timeout_s
        self.ended_early = waited_s < 0.5 * timeout_s
        ended = (f"(the query ended after {waited_s:.1f} s of {timeout_s:g}: no daemon's queryable was reachable)"
                 if self.ended_early else f"within {timeout_s:g} s")
        super().__init__(f"no beltarmd answered {name} {ended} (connected to {', '.join(endpoints)}; is the "
                         f"daemon running, is the arm id right?)")


class QueryTimedOut(ClientError):
    """The daemon did not answer ``name`` within ``timeout_s`` (zenoh ended the query: a busy machine, a slow
    answer). For a command, whether it was applied is unknown unless the daemon's own answer could be read
    afterwards (then :meth:`Client.command` returns or raises that instead)."""

    def __init__(self, name: str, timeout_s: float, detail: str = ""):
        self.name, self.timeout_s = name, timeout_s
        super().__init__(f"{name}: the daemon did not answer within {timeout_s:g} s{detail}")


class Refused(BeltarmError):
    """The daemon refused a command; ``reason`` is its reason, ``reply`` its whole reply."""

    def __init__(self, request: str, reply: dict):
        self.request, self.reply = request, reply
        self.reason = str(reply.get("reason") or "no reason given")
        super().__init__(f"{request} refused: {self.reason}")


_SEQ_STAMP = struct.Struct("<4xIQ")   # a state message's seq (u32 at 4) and stamp_ns (u64 at 8)
assert STATE_DTYPE.fields["seq"][1] == 4 and STATE_DTYPE.fields["stamp_ns"][1] == 8


class StateStream:
    """The state stream for ``seconds`` (None: until closed), newest first: iterating yields the newest
    decoded state each time, skipping what came meanwhile, so a slow reader never falls behind the arm.
    Every message is still counted as it arrives (zenoh's thread: its stamp and seq only):

    ``messages`` received, ``gaps`` (a seq that is not the previous one + 1: messages lost on the way),
    ``skipped`` (received, not yielded: the reader was slower), ``span_s`` between the first and the last
    message's stamps (the arm's clock), ``rate_hz`` = (messages - 1) / span_s: the rate the stream ran
    at, whatever the reader's speed. :meth:`summary` has them all."""

    def __init__(self, client: "Client", seconds: float | None):
        self._lock = threading.Lock()
        self._arrived = threading.Condition(self._lock)
        self._newest: bytes | None = None
        self.messages = self.gaps = self.skipped = self.yielded = 0
        self._last_seq = None
        self._first_stamp_ns = self._last_stamp_ns = None
        self._end = None if seconds is None else time.monotonic() + seconds
        self._sub = client.subscribe_state(self._on_payload)

    def _on_payload(self, payload: bytes) -> None:
        if len(payload) != STATE_DTYPE.itemsize:
            return
        seq, stamp_ns = _SEQ_STAMP.unpack_from(payload)
        with self._lock:
            self.messages += 1
            if self._last_seq is not None and seq != (self._last_seq + 1) & 0xFFFFFFFF:
                self.gaps += 1
            self._last_seq = seq
            if self._first_stamp_ns is None:
                self._first_stamp_ns = stamp_ns
            self._last_stamp_ns = stamp_ns
            if self._newest is not None:
                self.skipped += 1
            self._newest = payload
            self._arrived.notify()

    def __iter__(self):
        try:
            while True:
                with self._lock:
                    while self._newest is None:
                        left = None if self._end is None else self._end - time.monotonic()
                        if left is not None and left <= 0:
                            return
                        self._arrived.wait(0.1 if left is None else min(0.1, left))
                    payload, self._newest = self._newest, None
                    self.yielded += 1
                if self._end is not None and time.monotonic() >= self._end:
                    return
                yield decode_state(payload)
        finally:
            self.close()

    @property
    def span_s(self) -> float:
        with self._lock:
            return 0.0 if self._first_stamp_ns is None else (self._last_stamp_ns - self._first_stamp_ns) * 1e-9

    @property
    def rate_hz(self) -> float:
        span = self.span_s
        return (self.messages - 1) / span if span > 0 else 0.0

    def summary(self) -> dict:
        return {"messages": self.messages, "rate_hz": self.rate_hz, "gaps": self.gaps, "skipped": self.skipped,
                "span_s": self.span_s}

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None


class Client:
    def __init__(self, connect: str | list[str] | None = DEFAULT_ENDPOINT, arm_id: str = "arm1",
                 timeout_s: float = 2.0, client_id: str | None = None, liveliness: bool = True,
                 zenoh_section: dict | None = None, tls: tuple[str, str, str] | None = None,
                 raise_refused: bool = True):
        """``tls``: (root CA certificate, certificate, private key) paths for mutual TLS (``tls/...``
        endpoints; ``beltarmd.io.zenoh_security``). ``raise_refused``: a refused command raises
        :class:`Refused` (False: returns the refusal)."""
        self.raise_refused = raise_refused
        self.arm_id = arm_id
        self.timeout_s = timeout_s
        self.client_id = client_id or f"{socket.gethostname()}-{os.getpid()}-{secrets.token_hex(3)}"
        section = zenoh_section or {"mode": "client", "listen": [], "connect": [], "multicast_scouting": False}
        connect = [connect] if isinstance(connect, str) else list(connect or section["connect"] or [DEFAULT_ENDPOINT])
        self.endpoints = connect
        check_endpoints(connect, tls is not None, "beltarmctl")
        extra = {"transport/link/tls": tls_link(*tls)} if tls is not None else None
        try:
            self.session = open_session(session_config(section, mode="client", listen=[], connect=connect,
                                                       extra=extra), "beltarmctl")
        except ConfigError as exc:   # client mode: opening fails when no daemon listens there
            detail = "" if "Unable to connect" in str(exc) else f": {exc}"
            raise ClientError(f"cannot reach a beltarmd at {', '.join(connect)} (is it running, listening "
                              f"there?){detail}") from None
        common_name = certificate_common_name(tls[1]) if tls is not None else None
        self.token_name = f"{common_name}/{self.client_id}" if common_name else self.client_id
        self._token = (self.session.liveliness().declare_token(key(arm_id, f"client/{self.token_name}"))
                       if liveliness else None)
        self._last_command_n = 0    # this client's commands the daemon has answered, as far as it knows

    # ------------------------------------------------------------------ requests
    def request(self, name: str, timeout_s: float | None = None, **args) -> dict:
        """Query ``beltarm/<arm_id>/<name>`` with ``args`` as JSON; the reply dict. :class:`QueryTimedOut`
        when the daemon did not answer in time (asked once: a slow answer is the daemon's to explain)."""
        return self._query(name, timeout_s, args)

    def _query(self, name: str, timeout_s: float | None, args: dict) -> dict:
        timeout = timeout_s or self.timeout_s
        t0 = time.monotonic()
        # every reply, not zenoh's consolidated newest: the query ends when each queryable has answered
        replies = list(self.session.get(key(self.arm_id, name), payload=json.dumps(args), encoding=JSON_ENCODING,
                                        timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE))
        # zenoh's own end of a query (an error "Timeout", from no replier or the router's id) is no one's
        # answer: not counted as a replier, and no daemon's reply is taken from it
        timed_out = [r for r in replies if r.ok is None and r.err.payload.to_string() == ZENOH_TIMEOUT]
        replies = [r for r in replies if not any(r is t for t in timed_out)]
        repliers = {str(r.replier_id.zid) if r.replier_id is not None else f"unknown-{i}"
                    for i, r in enumerate(replies)}
        if len(repliers) > 1:
            raise ClientError(f"{name}: {len(repliers)} repliers answered {key(self.arm_id, name)} (zenoh ids "
                              f"{', '.join(sorted(repliers))}): only the daemon may; something poses as it "
                              f"(check the daemon's access control); no reply trusted")
        for reply in replies:
            if reply.ok is None:
                raise ClientError(f"{name}: the daemon answered with an error: {reply.err.payload.to_string()}")
            try:
                answer = json.loads(reply.ok.payload.to_string())
            except ValueError as exc:
                raise ClientError(f"{name}: reply is not JSON ({exc})") from None
            if name == "status" and isinstance(answer, dict) and isinstance(answer.get("last_command"), dict):
                self._last_command_n = int(answer["last_command"].get("n", 0))   # the daemon's count: in sync
            return answer
        if timed_out:
            raise QueryTimedOut(name, timeout)
        raise NoReply(key(self.arm_id, name), time.monotonic() - t0, timeout, self.endpoints)

    def command(self, name: str, timeout_s: float | None = None, **args) -> dict:
        """:meth:`request`, with a refusal raised as :class:`Refused` (unless ``raise_refused`` is off).

        A command carries this client's id; when the daemon did not answer it in time, ``status`` is asked
        (for up to ``timeout_s`` more) for the daemon's answer to it, which the daemon keeps per client
        (``beltarmd.daemon.replies``): that answer is returned (or raised as :class:`Refused`) as if it had
        come in time, with ``"late": true``; so, too, when the gateway answered that the control process did not
        answer in time (``"outcome": "unknown"``). Without it, :class:`QueryTimedOut` says the outcome is unknown
        (the gateway's reply is returned as it is)."""
        if name in COMMANDS:
            args = {"client": self.token_name, **args}
        try:
            reply = self.request(name, timeout_s, **args)
            if name in COMMANDS and reply.get("outcome") == "unknown":
                # the gateway's answer that the control process did not answer in time: its own answer, when
                # it comes, is kept for this client like any late one
                reply = self._late_answer(name, timeout_s or self.timeout_s) or reply
            elif name in COMMANDS:
                # answered in time: the daemon counted it (one the gateway refused, it did not: then this count
                # runs ahead until the next status, and a late answer is missed, never mistaken)
                self._last_command_n += 1
        except QueryTimedOut as exc:
            if name not in COMMANDS:
                raise
            reply = self._late_answer(name, timeout_s or self.timeout_s)
            if reply is None:
                raise QueryTimedOut(name, exc.timeout_s, "; whether it was applied is unknown (and no later "
                                    "answer could be read): see `beltarmctl status`") from None
        if self.raise_refused and reply.get("ok") is False:
            raise Refused(name, reply)
        return reply

    def _late_answer(self, name: str, within_s: float) -> dict | None:
        """The daemon's answer to this client's command ``name`` that came after the query ended, read from
        ``status`` (its ``last_command``) for up to ``within_s``; None if none came."""
        seen, end = self._last_command_n, time.monotonic() + within_s
        while True:
            try:
                status = self._query("status", max(0.1, end - time.monotonic()), {"client": self.token_name})
            except QueryTimedOut:
                status = {}
            last = status.get("last_command")
            if isinstance(last, dict) and last.get("name") == name and int(last.get("n", 0)) > seen:
                return {**last["reply"], "late": True}
            if time.monotonic() >= end:
                return None
            time.sleep(0.05)

    def status(self, fresh: bool = False) -> dict:
        """The daemon's status. It carries this client's id: the daemon's per-client query rate
        (``safety.client_query_rate_limit_hz``) is then this client's own, not one shared by every client
        that sends none. Polled, it is the gateway's snapshot (``snapshot_age_s``: how old its counters are;
        mode and state are the latest tick's); ``fresh`` asks the control process itself."""
        return self.command("status", client=self.token_name, **({"fresh": True} if fresh else {}))

    def enable(self) -> dict:
        """DISABLED -> HOLD. The daemon waits up to ``safety.enable_wait_s`` for every motor's valid replies
        before it refuses: the query waits that much longer than others."""
        return self.command("enable", timeout_s=self.timeout_s + ENABLE_WAIT_MAX_S)

    def disable(self) -> dict:
        return self.command("disable")

    def estop(self) -> dict:
        return self.command("estop")

    def reset(self) -> dict:
        return self.command("reset")

    def list(self) -> dict:
        return self.command("list")

    def _deadman(self, wait: bool, deadman: bool | None) -> dict:
        """The goal's dead-man fields: stopped when this client goes only if asked (default: when waiting)."""
        return {"client": self.token_name, "deadman": True} if (wait if deadman is None else deadman) else {}

    def goto(self, joint_angle=None, wait: bool = False, timeout_s: float | None = None,
             profile: str | None = None, duration_s: float | None = None, tool=None,
             deadman: bool | None = None) -> dict:
        """Move to ``joint_angle`` (4 rad). ``profile``: "smooth" (ruckig), "energy" or "time" (planned;
        default: the daemon's ``planning.default_profile``); ``duration_s``: smooth/energy only. The reply's
        ``plan`` has the planned duration, predicted motor loss and peak power, planning time, fallback.
        ``tool`` = (x m, z m, pitch rad, roll rad) instead of ``joint_angle``: the tool frame's pose in the
        arm's plane, solved by inverse kinematics within the joint ranges (refused with the reason if none).
        With ``wait``: the goal record once over (``timed_out``: True if ``timeout_s`` passed first).
        ``deadman`` (default: ``wait``): the daemon stops the move if this client disappears (its liveliness
        token goes) before the end."""
        extra = ({"profile": profile} if profile else {}) | ({} if duration_s is None else {"duration": float(duration_s)})
        if tool is not None:
            extra["tool"] = [float(v) for v in tool]
        else:
            extra["joint_angle"] = [float(v) for v in joint_angle]
        reply = self.command("goto", **self._deadman(wait, deadman), **extra)
        if not wait or not reply.get("ok"):
            return reply
        return self.wait_goal(reply["goal_id"], timeout_s or reply["duration_s"] + 5.0,
                              expected_s=reply.get("duration_s"))

    def run(self, trajectory: str | Path, wait: bool = False, timeout_s: float | None = None,
            feedback: str | None = None, feedforward: bool | None = None, deadman: bool | None = None) -> dict:
        """Track a library trajectory (name) or file (a path the daemon can read). ``feedback``: one of
        ``beltarmd.control.FEEDBACKS`` (default: the daemon's ``control.tracking_feedback``); ``feedforward=False``
        drops u_ff (baselines; default: ``control.tracking_feedforward``); ``deadman`` as for :meth:`goto`."""
        p = Path(trajectory)
        which = str(p.resolve()) if p.suffix == ".npz" and p.exists() else str(trajectory)
        extra = ({"feedback": feedback} if feedback else {}) | ({} if feedforward is None else
                                                                 {"feedforward": bool(feedforward)})
        reply = self.command("run", trajectory=which, **self._deadman(wait, deadman), **extra)
        if not wait or not reply.get("ok"):
            return reply
        return self.wait_goal(reply["goal_id"], timeout_s or reply["approach_s"] + reply["duration_s"] + 5.0,
                              expected_s=reply["approach_s"] + reply["duration_s"])

    def wait_goal(self, goal_id: int, timeout_s: float, poll_s: float = 0.02,
                  expected_s: float | None = None) -> dict:
        """Poll ``goal`` until goal ``goal_id`` is over; its record (with ``timed_out``). A poll the daemon
        did not answer in time is polled again (a busy machine); :class:`QueryTimedOut` only when none answered
        until ``timeout_s`` had passed. ``expected_s``: how long the goal should take from now (its reply's
        durations): until shortly before then it is polled every :data:`EARLY_POLL_S` only, every
        ``poll_s`` after (each poll is Python in the daemon's control process, beside its loop)."""
        start = time.monotonic()
        end = start + timeout_s
        early_until = start + expected_s - EARLY_POLL_S if expected_s else start
        goal = None
        while True:
            try:
                answer = self.request("goal", client=self.token_name, goal_id=int(goal_id))
            except QueryTimedOut:
                if time.monotonic() > end:
                    raise
                continue
            if answer.get("ok") is False:        # e.g. too many requests just now: a poll that did not count
                if time.monotonic() > end:
                    return {"id": goal_id, "state": "unknown", "reason": f"goal refused: {answer.get('reason')}",
                            "timed_out": True}
                time.sleep(max(poll_s, 0.1))
                continue
            goal = answer.get("goal")
            if goal is None or goal["id"] != goal_id:
                return {"id": goal_id, "state": "aborted", "reason": "replaced by another goal", "timed_out": False}
            if goal["state"] in FINAL_GOAL_STATES:
                return {**goal, "timed_out": False}
            now = time.monotonic()
            if now > end:
                return {**goal, "timed_out": True}
            time.sleep(min(EARLY_POLL_S, early_until - now) if now < early_until else poll_s)

    # ------------------------------------------------------------------ state
    def subscribe_state(self, callback):
        """``callback(payload_bytes)`` for every state message (zenoh's thread); returns the subscriber."""
        return self.session.declare_subscriber(key(self.arm_id, "state"),
                                               lambda sample: callback(sample.payload.to_bytes()))

    def newest_states(self, seconds: float | None = None) -> StateStream:
        """The newest state each time a slow reader asks, with the whole stream's counts (:class:`StateStream`)."""
        return StateStream(self, seconds)

    def states(self, seconds: float | None = None):
        """Decoded state messages (dicts, see ``beltarmd.io.zenoh_interface``) for ``seconds`` (None: forever),
        every one of them, in order: a reader slower than the stream falls behind it (see :meth:`newest_states`)."""
        inbox: queue.SimpleQueue = queue.SimpleQueue()
        sub = self.subscribe_state(inbox.put)
        end = None if seconds is None else time.monotonic() + seconds
        try:
            while end is None or time.monotonic() < end:
                try:
                    payload = inbox.get(timeout=0.1 if end is None else max(0.0, min(0.1, end - time.monotonic())))
                except queue.Empty:
                    continue
                yield decode_state(payload)
        finally:
            sub.undeclare()

    # ------------------------------------------------------------------ life cycle
    def close(self) -> None:
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        self.session.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
