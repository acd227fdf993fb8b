"""The daemon's zenoh interface: session configuration, key names, the state encoding, queryables.

Keys (all under ``beltarm/<arm_id>``):

=================  ===========  =================================================================
key                kind         payload
=================  ===========  =================================================================
``state``          publication  :data:`STATE_DTYPE` (below), every ``zenoh.state_decimation`` ticks,
                                encoding ``application/octet-stream;beltarm.state.v3``
``alive``          liveliness   the daemon is up (token)
``status``         queryable    reply: JSON (mode, joint/motor state, faults, loop figures, goal)
``goal``           queryable    payload ``{"goal_id": id?}``; reply: ``{"ok": true, "goal": {...} | null}``: the
                                latest goal's record alone (``status``'s ``"goal"``); a client waiting for
                                goal ``id`` polls this
``enable``         queryable    DISABLED -> HOLD
``disable``        queryable    motors off
``estop``          queryable    FAULT: damping, then motors off, latched until ``reset``
``reset``          queryable    FAULT -> DISABLED
``goto``           queryable    payload ``{"joint_angle": [4 rad] | "tool": [x m, z m, pitch, roll], "profile"?, "duration": s?, "client": id?, "deadman": bool?}``
``run``            queryable    payload ``{"trajectory": name or path, "client": id?, "deadman": bool?}``
``list``           queryable    reply: ``{"ok": true, "trajectories": [names]}``
``record``         queryable    ``{"action": "start", "path": FILE.mcap}``, ``{"action": "stop"}``, ``{}``
``client/<id>``    liveliness   tokens of clients: ``<id>`` is ``<CN>/<name>`` with TLS (the ACL lets an
                                operator declare tokens under its own certificate's CN only); a goal
                                with ``"deadman": true`` is stopped when its ``"client"``'s token goes
``sim/truth``      publication  the simulator's true state (``beltarmd.sim``), when simulated
=================  ===========  =================================================================

Query payloads and replies are JSON (``application/json``); every reply has ``"ok"`` and, when
false, ``"reason"``. A payload may carry only the fields listed (and ``"client"``); an unknown field or a
wrong type is refused (:data:`PAYLOAD_FIELDS`), and so is a payload over ``beltarmd.bounds.MAX_QUERY_PAYLOAD``
(64 kB) or a string field over ``MAX_FIELD`` characters; a refusal quotes a client's text in short excerpts
only. Well-formed queries beyond ``safety.query_rate_limit_hz`` (all clients) or
``safety.client_query_rate_limit_hz`` (one ``"client"`` id; queries without one share an id) are refused
("too many requests"), not applied. ``estop`` is never refused, whatever its payload or size: its reason is
cut to 200 characters with control characters escaped; estops beyond :data:`ESTOP_RATE_HZ` (all) or
:data:`CLIENT_ESTOP_RATE_HZ` (one id) while the arm is known to be in FAULT are answered ``{"ok": true,
"mode": "FAULT", "coalesced": true}`` without reaching the loop (the arm stays stopped; memory and log stay
bounded); otherwise they are forwarded.

The state message is an interface of its own, versioned: one packed little-endian record (numpy dtype
:data:`STATE_DTYPE`, ``beltarmd.control.record``), its first field ``version``; the loop assembles it from
its single-writer records (what the motors said, the joint state, the reference, the MIT command sent, the
flags of the law and of the loop, the loop's timings) and the goal supervisor's goal id. Its field table
(offsets, types, units) is in docs/interface.md, its fields' meanings in ``record.FIELD_DOC``.
Decode with :func:`decode_state` (which refuses another version or size), or ``numpy.frombuffer(payload,
STATE_DTYPE)[0]`` once ``version`` is checked.

Multicast scouting is always off; endpoints are explicit (``tcp/127.0.0.1:PORT`` here).
"""
from __future__ import annotations

from ..description.sections import plain
import json
import logging
import os
import re
import threading
import time
from collections import OrderedDict

import numpy as np
import zenoh

from ..control.record import (FLAG_ENABLE, FLAG_FAULT, FLAG_LIMIT_ACTIVE, FLAG_MOTORS_ON,  # noqa: F401
                              FLAG_REPLY_MISSING, MODE_OFFSET, STATE_DTYPE, STATE_VERSION, decode)
from ..bounds import MAX_FIELD, MAX_QUERY_PAYLOAD, MAX_REPLY_REASON, excerpt, printable, reason_prefix
from ..errors import ConfigError
from ..queries import QUERIES
from .runtime import default_dir, private_dir
from .zenoh_security import daemon_session_extra

log = logging.getLogger("beltarmd")

KEY_PREFIX = "beltarm"

STATE_SCHEMA = f"beltarm.state.v{STATE_VERSION}"
STATE_ENCODING = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(STATE_SCHEMA)
JSON_ENCODING = zenoh.Encoding.APPLICATION_JSON

MODE_NAMES = ("DISABLED", "HOLD", "MOVING", "TRACKING", "FAULT")
FAULT_MODE = 4                    # FAULT's number in the ``mode`` byte (MODE_OFFSET) of a state message
ESTOP_RATE_HZ = 50.0              # estops forwarded per second, all clients, while the arm is known in FAULT
CLIENT_ESTOP_RATE_HZ = 10.0       # the same, per client id
MAX_CLIENTS = 256                 # client ids with a rate bucket of their own (least recently seen dropped)
UNFAULTING = ("enable", "disable", "reset", "goto", "run")   # queries after which FAULT is no longer known


# What each query's JSON object may carry (field: type); "client" (the caller's id) is allowed everywhere.
# Anything else is refused with a reason before it reaches the loop: a field the daemon would ignore
# (say a goto "duration_s") must not look accepted.
PAYLOAD_FIELDS = {"status": {"fresh": bool}, "goal": {"goal_id": int}, "list": {}, "enable": {}, "disable": {}, "reset": {}, "estop": {"reason": str},
                  "goto": {"joint_angle": list, "tool": list, "profile": str, "duration": (int, float),
                           "deadman": bool},
                  "run": {"trajectory": str, "feedback": str, "feedforward": bool, "deadman": bool},
                  "record": {"action": str, "path": str}}


def payload_problem(name: str, args: dict) -> str | None:
    """Why the payload ``args`` of query ``name`` is refused (unknown field, wrong type), or None."""
    fields = {"client": str, **PAYLOAD_FIELDS[name]}
    unknown = [k for k in args if k not in fields]
    if unknown:
        shown = ", ".join(repr(excerpt(k, 40)) for k in sorted(unknown[:5], key=str))
        more = f" and {len(unknown) - 5} more" if len(unknown) > 5 else ""
        return f"{name}: unknown field(s) {shown}{more}; the payload may have {sorted(fields)}"
    for field, kind in fields.items():
        if field in args and not isinstance(args[field], kind):
            what = kind.__name__ if isinstance(kind, type) else "number"
            return f"{name}: {field!r} must be a {what}, got {type(args[field]).__name__}"
        if isinstance(args.get(field), str) and len(args[field]) > MAX_FIELD and (name, field) != ("estop", "reason"):
            return f"{name}: {field!r} has {len(args[field])} characters, at most {MAX_FIELD}"
    return None


def key(arm_id: str, name: str) -> str:
    """``beltarm/<arm_id>/<name>``."""
    return f"{KEY_PREFIX}/{arm_id}/{name}"


LOCAL_ENDPOINT = "local"        # a Unix socket in this user's private runtime directory (only this user reaches it)
LOCAL_DIR_ENV = "BELTARM_RUNTIME_DIR"


def local_socket(create: bool) -> str:
    """The socket file the endpoint ``local`` means: ``$BELTARM_RUNTIME_DIR``, else
    ``$XDG_RUNTIME_DIR/beltarm``, else ``/tmp/beltarm-<uid>``, a directory of this user's own with no group or
    other access (``beltarmd.io.runtime``; created 0700 by the daemon, checked by its clients), then
    ``zenoh.sock``."""
    d = os.environ.get(LOCAL_DIR_ENV) or default_dir("beltarm")
    fix = f"remove it, or set {LOCAL_DIR_ENV} to a directory of your own (mode 0700)"
    try:
        path = os.path.join(private_dir(d, "zenoh runtime dir", fix, create=create), "zenoh.sock")
    except FileNotFoundError:
        raise ConfigError(f"zenoh endpoint 'local': {d!r} does not exist (no beltarmd of this user runs "
                          f"with zenoh.listen: [local]; its clients look there)") from None
    except PermissionError as exc:
        raise ConfigError(f"zenoh endpoint 'local': {exc}") from None
    if len(path.encode()) > 107:
        raise ConfigError(f"zenoh endpoint 'local': {path!r} is longer than AF_UNIX allows (107 bytes): set "
                          f"{LOCAL_DIR_ENV} to a shorter directory")
    return path


def resolve_endpoints(endpoints, listening: bool) -> list[str]:
    """zenoh locators for ``endpoints``: ``local`` becomes ``unixsock-stream/<local_socket()>``."""
    return [f"unixsock-stream/{local_socket(create=listening)}" if ep == LOCAL_ENDPOINT else ep for ep in endpoints]


def session_config(zenoh_section, mode: str | None = None, listen=None, connect=None,
                   extra: dict | None = None) -> zenoh.Config:
    """A zenoh.Config from the config's ``zenoh`` section; ``mode``/``listen``/``connect`` override it.

    Multicast scouting is switched off whatever the arguments; ``extra`` maps further config paths
    (e.g. ``"transport/link/tls"``) to JSON-able values.
    """
    if not isinstance(zenoh_section, dict):     # a ZenohConfig
        zenoh_section = plain(zenoh_section)
    if zenoh_section.get("multicast_scouting"):
        raise ConfigError("zenoh.multicast_scouting: must stay false (loopback-only network)")
    mode = mode or zenoh_section["mode"]
    listen = list(zenoh_section["listen"] if listen is None else ([listen] if isinstance(listen, str) else listen))
    connect = list(zenoh_section["connect"] if connect is None else
                   ([connect] if isinstance(connect, str) else connect))
    for ep in listen + connect:
        if ep.startswith("udp/") or "multicast" in ep:
            raise ConfigError(f"zenoh endpoint {ep!r}: only tcp/tls/unixsock-stream endpoints are allowed")
    listen, connect = resolve_endpoints(listen, True), resolve_endpoints(connect, False)
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    # no shared memory: zenoh would move every message over 3 kB (a status with a goal's report) through a
    # 16 MB POSIX shm pool, and where that cannot be created (ENOMEM) it panics in the reply: the gateway
    # process died mid-run in the fault campaign's loss_1pct_tracking
    conf.insert_json5("transport/shared_memory/enabled", "false")
    for path, value in (extra or {}).items():
        conf.insert_json5(path, json.dumps(value))
    return conf


_RUST_SOURCE = re.compile(r"\s*at /\S+\.rs:\d+\.?")
_OS_ERROR = re.compile(r"(?:\[\S+: )?([^\[\]]*?) \(os error \d+\)\]?")


def zenoh_error_text(exc) -> str:
    """A zenoh error as one line for a user: without the Rust source paths zenoh appends, and an OS
    error named in the words of its message ("Address already in use")."""
    text = _RUST_SOURCE.sub("", str(exc)).strip()
    m = _OS_ERROR.search(text)
    if m:
        text = text[:m.start()].rstrip(": ") + ": " + m.group(1).lower()
    return text.replace("!", "").strip()


def open_session(conf: zenoh.Config, what: str) -> zenoh.Session:
    """zenoh.open with a one-line user error naming the endpoints when it fails (e.g. the port is taken)."""
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        text = zenoh_error_text(exc)
        hint = " (another beltarmd listening there?)" if "in use" in text else ""
        raise ConfigError(f"{what}: cannot open the zenoh session: {text}{hint}") from None


def decode_state(payload: bytes) -> dict:
    """A state message as a dict of Python values (arrays as lists, ``mode`` as its name); ValueError naming
    both versions and sizes when it is not of this reader's version and size (``record.decode``)."""
    rec = decode(payload)
    out = {name: (rec[name].tolist() if STATE_DTYPE[name].shape else rec[name].item()) for name in STATE_DTYPE.names}
    out["mode"] = MODE_NAMES[out["mode"]] if out["mode"] < len(MODE_NAMES) else str(out["mode"])
    return out


class _Bucket:
    """A token bucket: ``rate_hz``, bursts of a tenth of a second (at least 1). Not locked (its owner is)."""

    def __init__(self, rate_hz: float):
        self.rate_hz = float(rate_hz)
        self.burst = max(1.0, self.rate_hz * 0.1)
        self.tokens, self.last = self.burst, time.monotonic()

    def take(self, now: float) -> bool:
        self.tokens = min(self.burst, self.tokens + (now - self.last) * self.rate_hz)
        self.last = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class QueryAdmission:
    """Token buckets over the well-formed queries but estop: all clients (``safety.query_rate_limit_hz``)
    and each client id (``client_rate_hz``: the payload's ``"client"``; queries without one share the id
    ""); each one admitted reaches the control loop's process (``beltarmd.daemon.gateway``), so a flood beyond
    the rate is answered with one prepared refusal. ``refused`` counts them. Estops have buckets of their
    own (:meth:`admit_estop`): beyond them an estop is coalesced when the arm is known to be in FAULT."""

    def __init__(self, rate_hz: float, client_rate_hz: float | None = None, estop_rate_hz: float = ESTOP_RATE_HZ,
                 client_estop_rate_hz: float = CLIENT_ESTOP_RATE_HZ):
        self.rate_hz = float(rate_hz)
        self.client_rate_hz = self.rate_hz if client_rate_hz is None else float(client_rate_hz)
        self.burst = max(1.0, self.rate_hz * 0.1)
        self._all, self._estops = _Bucket(rate_hz), _Bucket(estop_rate_hz)
        self._client_estop_rate_hz = client_estop_rate_hz
        self._clients: OrderedDict[tuple[str, str], _Bucket] = OrderedDict()
        self._lock = threading.Lock()
        self.refused = 0
        self.coalesced = 0
        self.refusal = json.dumps({"ok": False, "reason": f"too many requests: at most {self.rate_hz:g} per "
                                   f"second (safety.query_rate_limit_hz), {self.client_rate_hz:g} per client "
                                   f"(safety.client_query_rate_limit_hz); not applied"})

    def _client(self, kind: str, client, rate_hz: float) -> _Bucket:
        ident = (kind, client[:64] if isinstance(client, str) else "")
        bucket = self._clients.get(ident)
        if bucket is None:
            bucket = self._clients[ident] = _Bucket(rate_hz)
            if len(self._clients) > MAX_CLIENTS:
                self._clients.popitem(last=False)
        else:
            self._clients.move_to_end(ident)
        return bucket

    def admit(self, client=None) -> bool:
        """Whether a query of ``client`` (its ``"client"`` field) may reach the loop now."""
        with self._lock:
            now = time.monotonic()
            if self._client("q", client, self.client_rate_hz).take(now) and self._all.take(now):
                return True
            self.refused += 1
            return False

    def admit_estop(self, client=None) -> bool:
        """Whether an estop of ``client`` is within the estop rates (beyond: coalesced if in FAULT)."""
        with self._lock:
            now = time.monotonic()
            mine = self._client("e", client, self._client_estop_rate_hz).take(now)
            return self._estops.take(now) and mine


class DaemonServer:
    """The daemon's zenoh side: a session, the state publisher, the queryables and the liveliness token.

    ``answer(name, args, respond)`` is called in zenoh's threads for every query that passed admission and
    the payload checks; it calls ``respond(reply)`` once, then or later from any thread (the reply is
    sent as JSON and the query finalized). ``client_gone(id)`` when a client's liveliness token disappears.
    """

    _epoch = 0                  # bumped by each query that can end a FAULT, when sent and when answered
    _fault_epoch = None         # the epoch in which an estop was answered FAULT (None: not known in FAULT)
    _epoch_lock = threading.Lock()

    def _bump(self) -> None:
        with self._epoch_lock:
            self._epoch += 1

    def __init__(self, config, answer, client_gone=None, listen=None, connect=None, extra=None):
        self.arm_id = config.arm_id
        self._answer = answer
        self._client_gone = client_gone
        safety = config.safety
        self.admission = QueryAdmission(safety.query_rate_limit_hz, safety.client_query_rate_limit_hz)
        conf = session_config(config.zenoh, listen=listen, connect=connect, extra=extra)
        endpoints = [json.loads(conf.get_json(f"{kind}/endpoints")) for kind in ("listen", "connect")]
        for path, value in daemon_session_extra(config, *endpoints).items():   # security: TLS, ACL
            conf.insert_json5(path, json.dumps(value))
        self.session = open_session(conf, "zenoh")
        self.publisher = self.session.declare_publisher(key(self.arm_id, "state"), encoding=STATE_ENCODING,
                                                        congestion_control=zenoh.CongestionControl.DROP)
        # each handler runs in zenoh's network thread (``indirect=False``: no hop to a Python thread of its
        # own); it never blocks: replies come at once, or later from another thread
        self.queryables = [self.session.declare_queryable(
            key(self.arm_id, name), zenoh.handlers.Callback(self._make_handler(name), indirect=False))
            for name in QUERIES]
        self.clients = self.session.liveliness().declare_subscriber(key(self.arm_id, "client/**"), self._on_client)
        self.token = self.session.liveliness().declare_token(key(self.arm_id, "alive"))

    @staticmethod
    def _responder(query, name):
        """``respond(reply)``: ``reply`` (a dict, or JSON text) to ``query``, which is then finalized."""
        def respond(reply) -> None:
            if isinstance(reply, dict) and isinstance(reply.get("reason"), str) \
                    and len(reply["reason"]) > MAX_REPLY_REASON:
                reply = {**reply, "reason": printable(reply["reason"], MAX_REPLY_REASON)}
            try:
                text = reply if isinstance(reply, str) else json.dumps(reply)
            except (TypeError, ValueError) as exc:
                log.error("query %s: reply not JSON-able (%s)", name, exc)
                text = json.dumps({"ok": False, "reason": f"{name}: internal error ({exc!r})"})
            try:
                query.reply(query.key_expr, text, encoding=JSON_ENCODING)
            finally:
                query.drop()
        return respond

    def _make_handler(self, name):
        def handler(query):
            respond = self._responder(query, name)
            try:
                args, problem = self._parse(name, query)
                if name == "estop":
                    self._estop(args, problem, respond)
                elif problem is not None:
                    respond({"ok": False, "reason": problem})
                elif not self.admission.admit(args.get("client")):
                    respond(self.admission.refusal)                # a flood: not forwarded
                elif name in UNFAULTING:
                    self._bump()
                    def answered(reply, respond=respond):
                        self._bump()
                        respond(reply)
                    self._answer(name, args, answered)
                else:
                    self._answer(name, args, respond)
            except Exception as exc:       # nothing may escape into zenoh's thread: the query gets a reason
                log.exception("query %s failed", name)
                respond({"ok": False, "reason": f"{name}: internal error ({exc!r}); nothing applied"})
        return handler

    @staticmethod
    def _parse(name: str, query) -> tuple[dict, str | None]:
        """(args, why they are refused or None). A payload over MAX_QUERY_PAYLOAD is not parsed (an estop's
        reason is read from its start)."""
        data = query.payload.to_bytes() if query.payload is not None else b""
        if len(data) > MAX_QUERY_PAYLOAD:
            reason = reason_prefix(data) if name == "estop" else None
            return ({} if reason is None else {"reason": reason}), \
                f"{name}: payload of {len(data)} bytes, at most {MAX_QUERY_PAYLOAD}"
        try:
            args = json.loads(data) if data.strip() else {}
            if not isinstance(args, dict):
                raise ValueError("the payload must be a JSON object")
        except (ValueError, UnicodeDecodeError, RecursionError) as exc:
            return {}, f"{name}: payload is not a JSON object ({excerpt(exc, 120)})"
        return args, payload_problem(name, args)

    def _estop(self, args: dict, problem: str | None, respond) -> None:
        """Stopping is never refused: a bad payload is ignored, an oversized one keeps the start of its reason;
        the reason is cut and escaped; beyond the estop rates, while the arm is known in FAULT, coalesced."""
        reason = args.get("reason")
        forwarded = {"reason": printable(reason)} if isinstance(reason, str) and reason else {}
        client = args.get("client")
        if not self.admission.admit_estop(client if isinstance(client, str) else None) \
                and self._fault_epoch is not None and self._fault_epoch == self._epoch:
            self.admission.coalesced += 1
            reply = {"ok": True, "mode": "FAULT", "coalesced": True}
            respond(reply if problem is None else {**reply, "payload_ignored": problem})
            return
        epoch = self._epoch

        def answered(reply: dict) -> None:
            with self._epoch_lock:
                if isinstance(reply, dict) and reply.get("mode") == "FAULT" and self._epoch == epoch:
                    self._fault_epoch = epoch
            respond(reply if problem is None else {**reply, "payload_ignored": problem})
        self._answer("estop", forwarded, answered)

    def _on_client(self, sample):
        if sample.kind == zenoh.SampleKind.DELETE and self._client_gone is not None:
            self._client_gone(str(sample.key_expr).removeprefix(key(self.arm_id, "client/")))

    def publish(self, payload: bytes) -> None:
        self.publisher.put(payload)
        if len(payload) > MODE_OFFSET and payload[MODE_OFFSET] != FAULT_MODE:
            self._fault_epoch = None        # the arm left FAULT: estops are forwarded again

    def close(self) -> None:
        """Withdraw the token first (clients see the daemon go), then everything else."""
        for entity in [self.token, self.clients, *self.queryables, self.publisher]:
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass
        self.session.close()
