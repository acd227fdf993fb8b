"""The daemon's zenoh side in a process of its own: the *gateway process*.

Why a process: every zenoh query runs Python in a zenoh thread, and in the loop's process that Python
takes the GIL from the 1 kHz loop. Measured with the queryables in the loop's process (fault campaign,
2-core machine): 10 000 fuzzed payloads raised the loop's jitter p99 from 78 to 226 us and its compute
p99 from 252 to 882 us; a flood of goals from 78 to 181 us. In its own process the gateway's Python has its
own interpreter; the loop's process sees only the queries that passed admission (JSON object, known fields
of the right types, ``safety.query_rate_limit_hz``), a datagram each: then 154 vs 107 us (fuzzed) and
140 vs 123 us (flood). The gateway process keeps off the loop's core (``GatewayProcess(loop_cpu=...)``).

``beltarmd`` (the *control process*: loop, CAN) starts ``python -m beltarmd.daemon.gateway``
and shares one AF_UNIX SOCK_SEQPACKET socket pair with it. Every message is one datagram; its first byte
says what it is:

=====  ======================================================  ==================  =======================
tag    body                                                    direction           when
=====  ======================================================  ==================  =======================
``!``  JSON ``{"ready": true}`` or ``{"error": "..."}``        gateway -> control    once, session open
``S``  the state message (``zenoh_interface.STATE_DTYPE``)     control -> gateway    each published tick
``Q``  JSON ``{"id", "name", "args", "received_s"}``            gateway -> control    an admitted query
``R``  JSON ``{"id", "reply", "err"}``                          control -> gateway    its answer
``G``  JSON: the latest goal's record (``Goal.as_dict``)         control -> gateway    whenever it changed
``P``  (empty): a status snapshot is wanted                        gateway -> control    see below
``T``  JSON: a status snapshot (``status`` as the control process  control -> gateway    after a ``P``,
       answers it)                                                                   after a command's ``R``
=====  ======================================================  ==================  =======================

``status`` is answered by the gateway process from the control process's last snapshot when that is at
most ``STATUS_MAX_AGE_S`` old and no fault was latched or cleared since (the operating mode in the latest
state message is FAULT on neither side or on both); the tick's own fields (mode, joint and motor state,
reference) are then the latest state message's, the goal the latest ``G``'s if that came later. The
control process sends a snapshot (``T``) after an accepted command's reply (at most one per
``STATUS_REFRESH_S``), so the status after a command shows its effect (an accepted command's reply makes the
statuses until a newer snapshot forwarded; a refusal changes nothing). Each status answered so asks
(``P``) for the next snapshot when this one is older than ``STATUS_REFRESH_S``: a client polling a few
times a second gets counters at most that old (``"fresh": true`` for exact ones) and never waits for the
control process's Python. Any other ``status``, and one with ``"fresh": true``, is forwarded; its reply is
the next snapshot.

The gateway keeps what the control process answered each client's last command (``daemon.replies``),
a late answer (one after ``REPLY_TIMEOUT_S``) included, for ``status``'s ``last_command``.

The ``goal`` query (what a client waiting for its goal polls) is answered by the gateway process from the
last ``G`` when that goal is the one asked for, or a later one: the polls cost the control process
nothing (each one answered there took 0.1–0.4 ms of Python beside the loop, and the loop missed
deadlines at the polls' rate).

``S`` is sent without blocking: when the gateway process falls behind they are dropped and
counted (the state publisher drops under congestion anyway), the loop never waits. A ``Q`` with id 0
(a client's liveliness token gone) gets no ``R``.

No datagram is cut off: a query's payload is at most ``beltarmd.bounds.MAX_QUERY_PAYLOAD`` (64 kB) before it
is forwarded, a reply larger than :data:`MAX_MESSAGE` is sent as an error reply instead (``"reason"``: too
large), and a datagram that arrives truncated anyway (``MSG_TRUNC``) or is not JSON is counted and dropped,
never parsed: neither process ends on what the other sent.

The gateway process ignores SIGINT and SIGTERM (the control process stops the arm first) and ends when the
socket closes. When it ends unasked the control process estops the arm: nobody could stop it remotely.
"""
from __future__ import annotations

import json
import logging
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor

from ..description.sections import GATEWAY_REPLY_TIMEOUT_S
from ..errors import BeltarmError, ConfigError
from ..control.record import FLAG_MOTORS_ON, decode
from ..queries import COMMANDS
from .frames import pack, unpack
from .replies import LastCommands

log = logging.getLogger("beltarmd")

MAX_MESSAGE = 1 << 20          # bytes; also the sockets' send buffers (a status reply is ~3 kB)
STARTUP_TIMEOUT_S = 120.0      # the gateway process imports zenoh and numpy: seconds under emulation (HIL VM)
REPLY_TIMEOUT_S = GATEWAY_REPLY_TIMEOUT_S   # a query the control process did not answer in this time: 'unknown'
EXPIRE_EVERY_S = 0.5           # gateway process: unanswered queries are looked for this often
SNAPSHOT_TICK_FIELDS = ("mode", "joint_angle", "joint_velocity", "motor_angle", "motor_velocity", "motor_torque",
                        "motor_torque_cmd", "reference_joint_angle", "tick")   # status's, from the state message
# a snapshot-served status: the fields each answer sets (the rest is the snapshot's JSON, made once)
STATUS_ANSWER_FIELDS = SNAPSHOT_TICK_FIELDS + ("motors_on", "goal", "snapshot_age_s", "queries_refused",
                                              "estops_coalesced", "last_command")
STATUS_MAX_AGE_S = 0.25        # gateway process: a status snapshot older than this is not answered from
STATUS_REFRESH_S = 0.1         # ... and one older than this asks for the next
EXPIRED_KEPT = 256             # commands answered as unknown whose late answer is still kept for the client
SLOW_QUERIES = ("record",)     # control process: answered in a pool (opening a file), the others by the reader
REQUEST_WORKERS = 1            # itself (a tick at most); runs come prepared by the gateway process (daemon.prepare)


class ReplyError(BeltarmError):
    """Raised by the control process's ``answer`` for a zenoh error reply (``query.reply_err``)."""


class Receiver:
    """Datagrams from ``sock`` into one preallocated buffer (``sock.recv(MAX_MESSAGE)`` would allocate
    MAX_MESSAGE bytes per message, and under ``mlockall`` fault them all in): ``next()`` -> (tag, body
    bytes), (b"", b"") at the end."""

    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.buffer = bytearray(MAX_MESSAGE)
        self.view = memoryview(self.buffer)
        self.truncated = 0             # datagrams larger than the buffer: dropped

    def next(self) -> tuple[bytes | None, bytes]:
        """(tag, body); (None, b"") when the socket's timeout passed with nothing (or a truncated datagram
        was dropped); (b"", b"") at the end."""
        try:
            n, _, flags, _ = self.sock.recvmsg_into([self.buffer])
        except TimeoutError:
            return None, b""
        except OSError:
            n, flags = 0, 0
        if n == 0:
            return b"", b""
        if flags & socket.MSG_TRUNC:
            self.truncated += 1
            log.error("gateway: a %r message over %d bytes was cut off: dropped", bytes(self.view[:1]), MAX_MESSAGE)
            return None, b""
        return bytes(self.view[:1]), bytes(self.view[1:n])


def parse(body: bytes, what: str):
    """A datagram's JSON body as a dict, or None (logged) when it is not one."""
    try:
        message = json.loads(body)
    except (ValueError, RecursionError) as exc:
        log.error("gateway: %s is not JSON (%s): dropped", what, str(exc)[:80])
        return None
    if not isinstance(message, dict):
        log.error("gateway: %s is not a JSON object: dropped", what)
        return None
    return message


def _socket_pair() -> tuple[socket.socket, socket.socket]:
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    for s in (a, b):
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, MAX_MESSAGE)
    return a, b


# ---------------------------------------------------------------------------------------- control process
class GatewayProcess:
    """The control process's handle on the gateway process: starts it, streams the state to it,
    answers the queries it forwards (:meth:`serve`), starts a new one (:meth:`restart`), stops it
    (:meth:`close`)."""

    def __init__(self, config, listen=None, connect=None, loop_cpu: int | None = None):
        """``loop_cpu``: the loop's core, which the gateway process then keeps off (where there is another)."""
        self.prepared_dir = tempfile.mkdtemp(prefix="beltarmd-runs-")   # 0700: prepared runs (daemon.prepare)
        self._spec = {"config": config, "listen": listen, "connect": connect, "prepared_dir": self.prepared_dir,
                      "log_level": logging.getLogger().getEffectiveLevel()}
        self._loop_cpu = loop_cpu
        self.dropped = 0               # state messages the gateway process was too far behind for
        self.last_state = None         # the newest state message sent (bytes), None before the first
        self._next_command_snapshot_s = 0.0   # monotonic s: the next command answered may send a snapshot
        self.restarts = 0              # gateway processes started after the first one ended
        self._closing = False
        self._reader: threading.Thread | None = None
        self._pool: ThreadPoolExecutor | None = None        # planned gotos, SLOW_QUERIES
        self._snapshots: ThreadPoolExecutor | None = None   # status snapshots the gateway asked for
        self._send_lock = threading.Lock()
        self._default_profile = config.planning.default_profile
        self._start()

    def _start(self) -> None:
        from .realtime import keep_off_core  # not the loop: the gateway process must not import it
        sock, child = _socket_pair()
        self.proc = subprocess.Popen([sys.executable, "-m", "beltarmd.daemon.gateway", str(child.fileno())],
                                     pass_fds=[child.fileno()], stdin=subprocess.PIPE)
        child.close()
        try:                # before the gateway process starts a thread (it waits for the spec below)
            keep_off_core(self.proc.pid, self._loop_cpu)
        except OSError as exc:
            log.warning("cannot keep the gateway process off cpu %s (%s)", self._loop_cpu, exc)
        self.proc.stdin.write(pack(self._spec))
        self.proc.stdin.close()
        self.sock = sock               # one assignment: the loop's publish_state sends on the old or the new

    def restart(self) -> None:
        """After the gateway process ended unasked (``lost``): a new one, its session open, serving the same
        callbacks (ConfigError when it cannot start)."""
        old = self.sock
        self._start()
        old.close()
        self.restarts += 1
        self.wait_ready()
        if self._closing:
            return
        self._reader = threading.Thread(target=self._read, name="beltarm-gateway", daemon=True)
        self._reader.start()

    def wait_ready(self, timeout_s: float = STARTUP_TIMEOUT_S) -> None:
        """Block until the gateway process opened its session; its reason as a ConfigError when it could not."""
        try:
            self.sock.settimeout(timeout_s)
            try:
                data = self.sock.recv(MAX_MESSAGE)
            except socket.timeout:
                data = None
            finally:
                self.sock.settimeout(None)
        except OSError:
            if self._closing:              # the daemon stops meanwhile (end): nothing to wait for
                return
            raise
        if data is None or not data.startswith(b"!"):
            code = self.proc.poll()
            self.close()
            raise ConfigError(f"the zenoh gateway process did not start within {timeout_s:g} s (exit code {code}"
                              f"{'' if data is None else ', its first message ' + repr(data[:40])})")
        message = parse(data[1:], "the ready message")
        if message is None or "error" in message:
            self.close()
            raise ConfigError(str(message["error"]) if message else "the zenoh gateway process sent a malformed "
                              "ready message")

    # ------------------------------------------------------------------ the state stream (loop thread)
    def publish_state(self, payload: bytes) -> None:
        """The loop's state record (never blocks)."""
        if self._stream(b"S", payload):
            self.last_state = payload   # the newest state message the stream has (status reads it)

    def publish_goal(self, record: dict | None) -> None:
        """The latest goal's record, when it changed (never blocks)."""
        if record is not None:
            self._stream(b"G", json.dumps(record).encode())

    def _stream(self, tag: bytes, payload: bytes) -> bool:
        """Whether it was sent (a full socket, the gateway behind, or a gone one: dropped, counted)."""
        try:
            self.sock.sendmsg((tag, payload), (), socket.MSG_DONTWAIT)
        except OSError:
            self.dropped += 1
            return False
        return True

    # ------------------------------------------------------------------ queries
    def serve(self, answer, client_gone, lost, snapshot) -> None:
        """Answer forwarded queries: ``answer(name, args, received_s) -> dict`` (``received_s``: CLOCK_MONOTONIC
        when the gateway process took the query; may raise :class:`ReplyError`) in the
        reader thread (:data:`SLOW_QUERIES` and planned gotos in the request worker), ``client_gone(id)``;
        ``lost(exit_code)`` once if the gateway process ends unasked; ``snapshot() -> dict``: the status,
        built in the snapshot worker when the gateway asks and after an accepted command's reply. Both
        workers are started now: the daemon's priority and core apply to them (``realtime``), the reader's
        (:attr:`reader_id`) is its own."""
        from .realtime import name_this_thread
        self._answer, self._client_gone, self._lost, self._snapshot = answer, client_gone, lost, snapshot
        self._pool = ThreadPoolExecutor(REQUEST_WORKERS, "beltarm-request", name_this_thread, ("beltarm-request",))
        self._snapshots = ThreadPoolExecutor(1, "beltarm-snapshot", name_this_thread, ("beltarm-snapshot",))
        for pool in (self._pool, self._snapshots):
            pool.submit(int).result()
        self._reader = threading.Thread(target=self._read, name="beltarm-gateway", daemon=True)
        self._reader.start()

    @property
    def reader_id(self) -> int | None:
        """The reader thread's native id (it answers ``estop``: kept off the loop's busy core)."""
        return self._reader.native_id if self._reader is not None else None

    def _read(self) -> None:
        proc, receiver = self.proc, Receiver(self.sock)
        while True:
            tag, body = receiver.next()
            if tag is None:             # a datagram cut off: dropped (logged)
                continue
            if not tag:
                break
            if tag == b"P":             # a snapshot for the gateway's status answers (one P until it is sent)
                self._snapshots.submit(self._send_snapshot)
                continue
            if tag != b"Q":
                log.warning("gateway process: unexpected message %r (ignored)", tag + body[:16])
                continue
            try:
                message = json.loads(body)
                if message["id"] == 0:
                    self._client_gone(message["args"]["client"])
                elif message["name"] in SLOW_QUERIES or self._planned(message):
                    self._pool.submit(self._handle, message)
                else:                   # answered here, in order: one thread handing over the GIL, not two
                    self._handle(message)
            except Exception:           # the reader must outlive any one message
                log.exception("gateway process: message %r not handled", body[:80])
        if not self._closing:
            self._lost(proc.wait())

    def _send_snapshot(self) -> None:
        try:
            data = b"T" + json.dumps(self._snapshot()).encode()
        except Exception:               # the reader must outlive it; the gateway forwards status meanwhile
            log.exception("status snapshot failed")
            return
        try:
            with self._send_lock:
                self.sock.send(data)
        except OSError:
            pass

    def _planned(self, message: dict) -> bool:
        """A goto that waits for the planner process (beltarmd.daemon.planner): answered in the pool too."""
        if message["name"] != "goto":
            return False
        args = message["args"]
        return "tool" in args or (args.get("profile") or self._default_profile) != "smooth"

    def _handle(self, message: dict) -> None:
        name = message["name"]
        err = False
        try:
            reply = self._answer(name, message["args"], message["received_s"])
        except ReplyError as exc:
            reply, err = {"error": str(exc)}, True
        except Exception as exc:        # nothing may escape: the query gets a reason
            log.exception("query %s failed", name)
            reply = {"ok": False, "reason": f"{name}: internal error ({exc!r}); nothing applied"}
        snapshot = name in COMMANDS and not err and reply.get("ok") and time.monotonic() >= self._next_command_snapshot_s
        data = b"R" + json.dumps({"id": message["id"], "reply": reply, "err": err}).encode()
        if len(data) > MAX_MESSAGE:
            log.error("query %s: reply of %d bytes over the gateway's %d: answered with an error", name, len(data),
                      MAX_MESSAGE)
            data = b"R" + json.dumps({"id": message["id"], "err": False, "reply": {
                "ok": False, "reason": f"{name}: the reply ({len(data)} bytes) is larger than the gateway carries "
                                       f"({MAX_MESSAGE} bytes)"}}).encode()
        try:
            with self._send_lock:
                self.sock.send(data)
        except OSError:
            pass                        # the gateway process is gone: nobody is waiting
        if snapshot:
            # the status with the command's effect, after its reply (the gateway forwards the statuses
            # asked before it comes); at most one per STATUS_REFRESH_S (a flood of goals must not build
            # statuses beside the loop)
            self._next_command_snapshot_s = time.monotonic() + STATUS_REFRESH_S
            self._snapshots.submit(self._send_snapshot)

    def end(self) -> None:
        """Close the socket: the gateway process withdraws its liveliness token and ends (:meth:`close` then
        waits for it); once."""
        if self._closing:
            return
        self._closing = True
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()

    def close(self, timeout_s: float = 5.0) -> None:
        """:meth:`end` and wait for the gateway process to end (killed after ``timeout_s``)."""
        self.end()
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            log.warning("the zenoh gateway process did not end within %g s: killed", timeout_s)
            self.proc.kill()
            self.proc.wait()
        if self._reader is not None:
            self._reader.join(timeout_s)
        for pool in (self._pool, self._snapshots):
            if pool is not None:
                pool.shutdown(wait=False, cancel_futures=True)
        shutil.rmtree(self.prepared_dir, ignore_errors=True)


# ---------------------------------------------------------------------------------------- gateway process
class Forwarder:
    """The gateway process's ``answer``: each admitted query becomes a ``Q`` datagram, and its ``R`` (read by
    the gateway process's main thread) is the reply. Nothing waits in zenoh's threads: a query is answered
    when its ``R`` comes, or as unknown after ``REPLY_TIMEOUT_S`` (:meth:`expire`)."""

    def __init__(self, sock: socket.socket, hold: bool = False, preparer=None):
        """``hold``: keep the queries until :meth:`release` (the gateway process, until its ready message);
        ``preparer``: a RunPreparer (runs are prepared here, then forwarded)."""
        self.sock = sock
        self._lock = threading.Lock()
        self._next_id = 0
        self._pending: dict[int, tuple] = {}     # id -> (done(reply, err), name, deadline)
        self.admission = None                    # the DaemonServer's, for the status reply
        self._held: list[bytes] | None = [] if hold else None   # queries before the ready message
        self.preparer = preparer
        self.goal = None                         # the latest goal record the control process sent (G)
        self._goal_s = 0.0                       # ... when it came
        self.last_commands = LastCommands()      # each client's last command's answer, for status
        self._expired: OrderedDict[int, tuple] = OrderedDict()   # id -> (client, name) answered as unknown
        self.state = None                        # the latest state message (S), bytes
        self._snapshot = None                    # (monotonic s when it came, status dict) or None: forward
        self._snapshot_asked = False             # a P is out

    def _send(self, message: dict) -> None:
        data = b"Q" + json.dumps(message).encode()
        with self._lock:
            if self._held is not None:           # the control process waits for "!" first
                self._held.append(data)
            else:
                self.sock.send(data)

    def release(self) -> None:
        """After the ready message: send the queries held until then, in order, and the rest directly."""
        with self._lock:
            held, self._held = self._held or [], None
            for data in held:
                self.sock.send(data)

    def forward(self, name: str, args: dict, done, received_s: float | None = None) -> None:
        """Send the query; ``done(reply: dict, err: bool)`` once, from the gateway process's main thread.
        ``received_s``: when the query came (default: now)."""
        with self._lock:
            self._next_id += 1
            request_id = self._next_id
            self._pending[request_id] = (done, name, time.monotonic() + REPLY_TIMEOUT_S, args.get("client"))
        message = {"id": request_id, "name": name, "args": args,
                   "received_s": time.monotonic() if received_s is None else received_s}
        try:
            try:
                self._send(message)
            except OSError:
                if name != "estop":
                    raise
                self._send({**message, "args": {}})     # an estop the gateway cannot carry: applied without reason
        except OSError as exc:
            with self._lock:
                self._pending.pop(request_id, None)
            done({"ok": False, "reason": f"{name}: the control process is gone ({exc.strerror}); not applied"}, False)

    def answer(self, name: str, args: dict, respond) -> None:
        """``DaemonServer``'s ``answer``: forwarded; ``status`` replies get the gateway's own counters; ``run``
        is prepared first (:class:`RunPreparer`), then forwarded with the prepared file's name; ``goal``
        answered here from the last goal record when it is the goal asked for or a later one."""
        client = args.get("client") if isinstance(args.get("client"), str) and args.get("client") else None
        asked_s = time.monotonic()

        def done(reply: dict, err: bool) -> None:
            if name == "status" and reply.get("ok"):
                if not err and "snapshot_age_s" not in reply:
                    self.snapshot(reply)             # a forwarded one: the next snapshot
                reply = dict(reply)
                if self.admission is not None:
                    reply["queries_refused"] = self.admission.refused
                    reply["estops_coalesced"] = self.admission.coalesced
                reply = self.last_commands.answered(client, name, reply)
            elif name in COMMANDS and not err:
                snap = self._snapshot                # its effect: in the snapshot sent after its reply; till then
                if reply.get("ok") and (snap is None or snap[0] < asked_s):   # the next status is the control
                    self._snapshot = None                                       # process's (a refusal: no effect)
                if reply.get("outcome") != "unknown":
                    self.last_commands.answered(client, name, reply)
            respond(reply)
        if name == "status" and not args.get("fresh"):
            text = self.status_from_snapshot(client)
            if text is not None:
                respond(text)
                self.refresh_snapshot()
                return
        goal, asked = self.goal, args.get("goal_id")
        if name == "goal" and goal is not None and isinstance(asked, int) and goal["id"] >= asked:
            respond({"ok": True, "goal": goal})
            return
        if name == "run" and self.preparer is not None:
            received_s = time.monotonic()
            self.preparer.prepare(args, lambda prepared: self.forward(name, prepared, done, received_s),
                                  lambda reply: done(reply, False))
            return
        self.forward(name, args, done)

    def client_gone(self, client: str) -> None:
        try:
            self._send({"id": 0, "name": "client_gone", "args": {"client": client}, "received_s": time.monotonic()})
        except OSError:
            pass

    def replied(self, message: dict) -> None:
        with self._lock:
            pending = self._pending.pop(message["id"], None)
            late = self._expired.pop(message["id"], None) if pending is None else None
        if pending is not None:
            pending[0](message["reply"], message["err"])
        elif late is not None and late[0] and not message["err"]:   # answered after expire: kept for its client
            self.last_commands.keep(late[0], late[1], message["reply"])

    # ------------------------------------------------------------------ status snapshots
    def snapshot(self, status: dict) -> None:
        """A status from the control process (``T``, or a forwarded one's reply): the next snapshot, its
        JSON made once here (all but the fields each answer sets: :data:`STATUS_ANSWER_FIELDS`)."""
        if status.get("ok") and isinstance(status.get("tick"), int):
            head = json.dumps({k: v for k, v in status.items() if k not in STATUS_ANSWER_FIELDS})
            self._snapshot, self._snapshot_asked = (time.monotonic(), status, head[:-1]), False

    def status_from_snapshot(self, client: str | None = None) -> str | None:
        """``client``'s status (JSON text) from the last snapshot and the latest state message, or None
        (forward it): the snapshot's JSON made once, then the fields of this answer (the newest tick's
        state, the snapshot's age, the gateway's counters, the client's last command)."""
        from ..io.zenoh_interface import MODE_NAMES      # the gateway process's (zenoh's) module
        snap, state = self._snapshot, self.state
        if snap is None or state is None:
            return None
        age = time.monotonic() - snap[0]
        try:
            tick = decode(state)
        except ValueError:
            return None
        status, head = snap[1], snap[2]
        mode = int(tick["mode"])
        if mode >= len(MODE_NAMES):
            return None
        if age > STATUS_MAX_AGE_S or (MODE_NAMES[mode] != status["mode"] and "FAULT" in (MODE_NAMES[mode], status["mode"])):
            return None                                  # a fault latched or cleared since: its faults are the control process's
        answer = {k: status[k] for k in STATUS_ANSWER_FIELDS if k in status}
        if self.goal is not None and self._goal_s >= snap[0]:   # a goal record came after the snapshot: newer
            answer["goal"] = self.goal
        for k in SNAPSHOT_TICK_FIELDS[1:]:              # the state as published (never a tick the stream has not had)
            answer[k] = tick[k].tolist()
        if int(tick["tick"]) >= status["tick"]:         # (a snapshot made since knows the mode the stream is to show)
            answer["mode"] = MODE_NAMES[mode]
            answer["motors_on"] = bool(tick["flags"] & FLAG_MOTORS_ON)
        answer["snapshot_age_s"] = round(age, 4)
        if self.admission is not None:
            answer["queries_refused"] = self.admission.refused
            answer["estops_coalesced"] = self.admission.coalesced
        last = self.last_commands.last(client) if client else None
        if last is not None:
            answer["last_command"] = last
        tail = json.dumps(answer)
        return head + (", " if len(head) > 1 else "") + tail[1:]

    def refresh_snapshot(self) -> None:
        """Ask for the next snapshot (``P``) when the last one is older than ``STATUS_REFRESH_S`` and none is
        asked for yet. Called after a status was answered: the control process builds the next snapshot
        while no answer waits for its core."""
        snap = self._snapshot
        if snap is None or self._snapshot_asked or time.monotonic() - snap[0] <= STATUS_REFRESH_S:
            return
        self._snapshot_asked = True
        try:
            with self._lock:
                if self._held is None:
                    self.sock.send(b"P")
        except OSError:
            pass

    def expire(self) -> None:
        """Answer the queries the control process left unanswered for ``REPLY_TIMEOUT_S``."""
        now = time.monotonic()
        with self._lock:
            late = [(i, p) for i, p in self._pending.items() if p[2] < now]
            for i, _ in late:
                del self._pending[i]
            for i, (_, name, _, client) in late:
                if name in COMMANDS:
                    self._expired[i] = (client, name)
            while len(self._expired) > EXPIRED_KEPT:
                self._expired.popitem(last=False)
        for _, (done, name, _, _) in late:
            done({"ok": False, "outcome": "unknown", "reason": f"{name}: the control process did not answer within "
                 f"{REPLY_TIMEOUT_S:g} s; whether it was applied is unknown"}, False)


def _send_quietly(sock: socket.socket, data: bytes) -> bool:
    try:
        sock.send(data)
        return True
    except OSError:
        return False


def main(argv=None) -> int:
    """``python -m beltarmd.daemon.gateway FD``: the spec (a frame) on stdin, the socket pair's end as FD."""
    argv = sys.argv[1:] if argv is None else argv
    signal.signal(signal.SIGINT, signal.SIG_IGN)      # the control process stops the arm first
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    sock = socket.socket(fileno=int(argv[0]))
    spec = unpack(sys.stdin.buffer.read())            # first: the control process set the CPU affinity by then

    from ..io.zenoh_interface import DaemonServer

    logging.basicConfig(level=spec["log_level"], format="%(asctime)s beltarmd-gateway %(levelname)s %(message)s")
    config = spec["config"]
    from .prepare import RunPreparer
    preparer = RunPreparer(config, spec["prepared_dir"])
    forwarder = Forwarder(sock, hold=True, preparer=preparer)   # the queryables answer before "!": held till then
    try:
        server = DaemonServer(config, forwarder.answer, forwarder.client_gone, listen=spec["listen"],
                          connect=spec["connect"])
    except BeltarmError as exc:
        _send_quietly(sock, b"!" + json.dumps({"error": str(exc)}).encode())
        return 2
    forwarder.admission = server.admission
    from .privileges import drop_privileges
    for step in drop_privileges():                    # the session is open: nothing more to bind or read
        log.debug("gateway process: could not drop %s", step)
    try:
        if not _send_quietly(sock, b"!" + json.dumps({"ready": True}).encode()):
            return 0                                        # the control process ended while this started
        forwarder.release()                                 # queries that came in meanwhile (clients waiting)
        receiver = Receiver(sock)
        sock.settimeout(EXPIRE_EVERY_S)
        next_expire = time.monotonic() + EXPIRE_EVERY_S
        while True:
            tag, body = receiver.next()
            if time.monotonic() >= next_expire:
                forwarder.expire()
                next_expire = time.monotonic() + EXPIRE_EVERY_S
            if tag is None:
                continue
            if not tag:
                break                                       # the control process closed: end
            if tag == b"S":
                forwarder.state = body
                server.publish(body)
            elif tag == b"G":
                goal = parse(body, "a goal record")
                if isinstance(goal, dict) and isinstance(goal.get("id"), int):
                    forwarder.goal, forwarder._goal_s = goal, time.monotonic()   # status answers carry the newer
            elif tag == b"T":
                status = parse(body, "a status snapshot")
                if status is not None:
                    forwarder.snapshot(status)
            elif tag == b"R":
                message = parse(body, "a reply")
                if message is not None and isinstance(message.get("reply"), dict) and "id" in message:
                    forwarder.replied(message)
    finally:
        preparer.close()
        server.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
