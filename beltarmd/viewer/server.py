"""The Foxglove live view of a running beltarmd: a zenoh client of the daemon (``beltarmd.client.Client``)
that serves the arm's state over the Foxglove WebSocket protocol (``foxglove-sdk``: its server runs in
its own Rust threads), optionally records the same channels to MCAP and publishes ``/joint_states`` for
ROS 2 over rmw_zenoh (``beltarmd.viewer.ros2``). Nothing of it runs in the daemon's processes.

Channels (``docs/viewer.md``):

- ``/joint_states``: ``foxglove.JointStates`` (protobuf), joint names from the URDF, at ``rate_hz``
  (decimated over the arm's own stamps from the state stream);
- ``/beltarm/state``: every state message as JSON (reference, measured, predicted and, with the simulated
  arm, true joint angles; motor torques commanded and measured; the torque filter's activity; loop timing);
  encoded only while someone subscribes (or records);
- ``/beltarm/log``: ``foxglove.Log``: the daemon's events (mode changes, faults with their reasons, goals'
  ends and aborts, the daemon appearing and going) and the commands sent from this viewer;
- ``/diagnostics``: JSON, ``diagnostic_msgs/DiagnosticArray``-like, from ``status`` every ``status_period_s``.

Services ``enable``, ``disable``, ``estop``, ``reset``, ``goto``, ``run`` (JSON) are the daemon's queries,
sent with this viewer's zenoh identity (its certificate with TLS): the daemon's access control decides
(a viewer's certificate can estop, not move). A refusal is a failed service call with the daemon's reason.
The URDF (and the meshes it names, from its own directory) are served as assets at
``package://beltarm/<path relative to the URDF>``.
"""
from __future__ import annotations

import json
import math
import os
import struct
import threading
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import foxglove
import zenoh
from foxglove.channels import JointStatesChannel, LogChannel
from foxglove.messages import JointState, JointStates, Log, LogLevel, Timestamp
from foxglove.websocket import Capability

from ..client import DEFAULT_ENDPOINT, Client, ClientError, QueryTimedOut
from ..control import FEEDBACKS
from ..errors import BeltarmError, ConfigError
from ..io.zenoh_interface import MODE_NAMES, MODE_OFFSET, STATE_DTYPE, decode_state, key
from ..io.zenoh_security import tls_link
from ..model.arm import load_arm
from ..planning import PROFILES
from .channels import (DIAGNOSTICS_SCHEMA, DIAGNOSTICS_TOPIC, JOINT_STATES_TOPIC, LOG_TOPIC, STATE_SCHEMA,
                       STATE_TOPIC, EventWatcher, diagnostics, joint_positions, plot_message)
from .layout import URDF_URI

DEFAULT_PORT = 8765
DEFAULT_RATE_HZ = 100.0
STATUS_PERIOD_S = 0.5
MAX_LAG_NS = 250_000_000     # a state message this late is not put on the plot channel (the viewer catches up)
ASSET_PREFIX = "package://beltarm/"
_SEQ_STAMP = struct.Struct("<4xIQ")   # a state message's seq (u32 at 4) and stamp_ns (u64 at 8)
assert STATE_DTYPE.fields["seq"][1] == 4 and STATE_DTYPE.fields["stamp_ns"][1] == 8
_LEVELS = {"info": LogLevel.Info, "warning": LogLevel.Warning, "error": LogLevel.Error}

_FOUR_NUMBERS = {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4}
SERVICE_REQUESTS = {
    "enable": {"type": "object", "properties": {}},
    "disable": {"type": "object", "properties": {}},
    "estop": {"type": "object", "properties": {"reason": {"type": "string"}}},
    "reset": {"type": "object", "properties": {}},
    "goto": {"type": "object", "properties": {
        "joint_angle": {**_FOUR_NUMBERS, "description": "4 joint angles (rad)"},
        "tool": {**_FOUR_NUMBERS, "description": "instead: x (m), z (m), pitch, roll (rad) of the tool frame"},
        "profile": {"type": "string", "enum": list(PROFILES)},
        "duration": {"type": "number", "description": "s (smooth, energy)"}}},
    "run": {"type": "object", "required": ["trajectory"], "properties": {
        "trajectory": {"type": "string", "description": "a library name or a file the daemon may read"},
        "feedback": {"type": "string", "enum": list(FEEDBACKS)},
        "feedforward": {"type": "boolean"}}},
}
REPLY_SCHEMA = {"type": "object", "properties": {"ok": {"type": "boolean"}, "mode": {"type": "string"},
                                                  "goal_id": {"type": "integer"}, "duration_s": {"type": "number"}}}


def _json_schema(name: str, schema: dict) -> foxglove.MessageSchema:
    return foxglove.MessageSchema(encoding="json", schema=foxglove.Schema(
        name=name, encoding="jsonschema", data=json.dumps(schema).encode()))


def mesh_assets(urdf_path: Path) -> dict[str, Path]:
    """The asset URIs the viewer serves: the URDF and each mesh file it names that lies inside the URDF's
    directory (``package://PKG/REL`` and relative names both as ``package://beltarm/REL``)."""
    base = urdf_path.parent.resolve()
    assets = {URDF_URI: urdf_path}
    try:
        root = ET.parse(urdf_path).getroot()
    except (ET.ParseError, OSError):
        return assets
    for mesh in root.iter("mesh"):
        name = mesh.get("filename") or ""
        rel = name.split("://", 1)[1].split("/", 1)[-1] if "://" in name else name
        path = (base / rel).resolve()
        if path.is_file() and path.is_relative_to(base):
            assets[ASSET_PREFIX + path.relative_to(base).as_posix()] = path
    return assets


class Viewer:
    """The live view; :meth:`close` (or ``with``) stops it. ``connect``: the daemon's endpoint(s);
    ``tls``: (CA, certificate, key) for mutual TLS; ``ros2``: also ``/joint_states`` over rmw_zenoh through
    ``ros_connect`` (the ROS 2 network's zenoh router; default: ``connect``)."""

    def __init__(self, connect=DEFAULT_ENDPOINT, arm_id: str = "arm1", port: int = DEFAULT_PORT,
                 host: str = "127.0.0.1", rate_hz: float = DEFAULT_RATE_HZ, config=None, urdf=None,
                 tls: tuple[str, str, str] | None = None, ros2: bool = False, ros_connect=None,
                 ros_domain: int = 0, ros_distro: str = "jazzy", record: str | Path | None = None,
                 status_period_s: float = STATUS_PERIOD_S, query_timeout_s: float = 2.0, on_event=None):
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ConfigError(f"--rate-hz {rate_hz}: must be a positive number")
        if not 0 <= int(port) <= 65535:
            raise ConfigError(f"--port {port}: must be 0..65535 (0: any free port)")
        if not 0 <= int(ros_domain) <= 232:
            raise ConfigError(f"--ros-domain {ros_domain}: a ROS_DOMAIN_ID is 0..232")
        record = None if record is None else Path(record)
        if record is not None:
            if record.exists() or record.is_symlink():
                raise ConfigError(f"--record {record}: exists (a recording is never overwritten)")
            if not record.parent.is_dir():
                raise ConfigError(f"--record {record}: no directory {record.parent}")
        if ros2:
            from .ros2 import type_hash
            type_hash(ros_distro)                       # a bad distro is refused before anything opens
        self.arm = load_arm(config, urdf=urdf)
        self.joint_names = list(self.arm.model.names)[1:]
        self.motor_names = [m.name for m in self.arm.config.motors]
        self.arm_id = arm_id
        self.period_ns = int(round(1e9 / rate_hz))
        self.status_period_s = status_period_s
        self.on_event = on_event
        self.assets = mesh_assets(self.arm.config.urdf_path if urdf is None else Path(urdf).resolve())
        self._closed = threading.Event()
        self._lock = threading.Lock()
        self._wall_offset_ns = None          # the arm's clock -> this host's wall clock (first message)
        self._state_lock = threading.Lock()
        self._state_error = False
        self.plot_skipped = 0
        self._next_due_ns = 0
        self._last_seq = None
        self._mode_byte = None
        self.messages = self.gaps = self.joint_states_sent = 0
        self._newest: bytes | None = None
        self._newest_at = None
        self._status: dict | None = None
        self.events = EventWatcher()
        self.ros2 = None
        self.mcap = None
        self.server = None
        self._subs = []

        self.client = Client(connect, arm_id, timeout_s=query_timeout_s, tls=tls, raise_refused=False,
                             client_id=f"viewer-{os.getpid()}")
        try:
            self._status = self.client.status()           # a daemon answers, or a clear error now
            self.context = foxglove.Context()
            self.joint_states = JointStatesChannel(JOINT_STATES_TOPIC, context=self.context)
            self.state_channel = foxglove.Channel(STATE_TOPIC, schema=STATE_SCHEMA, message_encoding="json",
                                                  context=self.context)
            self.log_channel = LogChannel(LOG_TOPIC, context=self.context)
            self.diagnostics_channel = foxglove.Channel(DIAGNOSTICS_TOPIC, schema=DIAGNOSTICS_SCHEMA,
                                                        message_encoding="json", context=self.context)
            if record is not None:
                try:
                    self.mcap = foxglove.open_mcap(record, context=self.context)
                except Exception as exc:                   # the SDK's own error: say which file
                    raise ConfigError(f"--record {record}: {exc}") from None
            if ros2:
                from .ros2 import Ros2JointStates
                endpoints = [ros_connect] if isinstance(ros_connect, str) else list(ros_connect or self.client.endpoints)
                extra = {"transport/link/tls": tls_link(*tls)} if tls is not None and any(
                    e.startswith("tls/") for e in endpoints) else None
                self.ros2 = Ros2JointStates(endpoints, self.joint_names, domain=int(ros_domain), distro=ros_distro,
                                            tls_extra=extra)
            try:
                self.server = foxglove.start_server(
                    name=f"beltarm {arm_id}", host=host, port=int(port), capabilities=[Capability.Services],
                    supported_encodings=["json"], services=self._services(), asset_handler=self._asset,
                    context=self.context)
            except Exception as exc:
                raise ConfigError(f"cannot serve on {host}:{port}: {exc}") from None
            self._post("info", f"viewer of arm {arm_id} at {', '.join(self.client.endpoints)}: "
                               f"mode {self._status.get('mode')}")
            self.events.on_status(self._status)
            self._subs.append(self.client.subscribe_state(self._on_state))
            self._subs.append(self.client.session.liveliness().declare_subscriber(
                key(arm_id, "alive"), self._on_alive))
            self._poller = threading.Thread(target=self._poll_status, name="viewer-status", daemon=True)
            self._poller.start()
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ the state stream (zenoh's thread)
    def _on_state(self, payload: bytes) -> None:
        if self._closed.is_set() or len(payload) != STATE_DTYPE.itemsize:
            return
        try:
            with self._state_lock:
                self._handle_state(payload)
        except Exception as exc:                 # never a traceback from zenoh's thread; once, as an event
            if not self._closed.is_set() and not self._state_error:
                self._state_error = True
                self._post("error", f"viewer: a state message could not be shown: {exc}")

    def _handle_state(self, payload: bytes) -> None:
        seq, stamp_ns = _SEQ_STAMP.unpack_from(payload)
        if self._wall_offset_ns is None:
            # the arm stamps CLOCK_MONOTONIC: on this host, shifted to the wall clock exactly; a daemon on
            # another host (a stamp far from this host's clock), from this first message's arrival
            local = time.monotonic_ns()
            offset = time.time_ns() - local
            self._wall_offset_ns = offset if abs(local - stamp_ns) < 60_000_000_000 else time.time_ns() - stamp_ns
        self.messages += 1
        if self._last_seq is not None and seq != (self._last_seq + 1) & 0xFFFFFFFF:
            self.gaps += 1
        self._last_seq = seq
        self._newest, self._newest_at = payload, time.monotonic()
        mode_byte = payload[MODE_OFFSET]
        if mode_byte != self._mode_byte:
            self._mode_byte = mode_byte
            name = MODE_NAMES[mode_byte] if mode_byte < len(MODE_NAMES) else str(mode_byte)
            for level, text in self.events.on_mode(name):
                self._post(level, text)
        log_time = stamp_ns + self._wall_offset_ns
        # behind the stream (a starved machine): the plot channel skips messages until the viewer is back
        plot = self.state_channel.has_sinks() and time.time_ns() - log_time < MAX_LAG_NS
        if not plot and self.state_channel.has_sinks():
            self.plot_skipped += 1
        due = stamp_ns >= self._next_due_ns
        if not (plot or due):
            return
        state = decode_state(payload)
        if plot:
            self.state_channel.log(json.dumps(plot_message(state)).encode(), log_time=log_time)
        if due:
            # the next one a period later on the arm's clock; after a gap (or at the start), from now
            self._next_due_ns = (self._next_due_ns + self.period_ns
                                 if stamp_ns - self._next_due_ns < self.period_ns else stamp_ns + self.period_ns)
            position, velocity, effort = joint_positions(state, self.arm.structure_matrix)
            if self.joint_states.has_sinks():
                stamp = Timestamp(log_time // 1_000_000_000, log_time % 1_000_000_000)
                self.joint_states.log(JointStates(timestamp=stamp, joints=[
                    JointState(name=n, position=p, velocity=v, effort=e)
                    for n, p, v, e in zip(self.joint_names, position, velocity, effort)]), log_time=log_time)
                self.joint_states_sent += 1
            if self.ros2 is not None:
                self.ros2.publish(log_time, position, velocity, effort)

    def _on_alive(self, sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._post("info", f"beltarmd of arm {self.arm_id} is up")
        else:
            self._post("error", f"beltarmd of arm {self.arm_id} is gone (its liveliness token vanished)")

    # ------------------------------------------------------------------ status, events, diagnostics
    def _poll_status(self) -> None:
        while not self._closed.wait(self.status_period_s):
            try:
                status = self.client.status()
            except (ClientError, QueryTimedOut):
                status = None
            except Exception:                    # the session closed under us: the viewer is stopping
                if self._closed.is_set():
                    return
                status = None
            if status is not None and status.get("ok") is not False:
                self._status = status
                for level, text in self.events.on_status(status):
                    self._post(level, text)
            else:
                status = None
            newest = self._newest
            state = decode_state(newest) if newest is not None else None
            age = None if self._newest_at is None else time.monotonic() - self._newest_at
            message = diagnostics(self.arm_id, status, state, age, self.gaps, self.motor_names)
            if not self._closed.is_set():
                self.diagnostics_channel.log(json.dumps(message).encode(), log_time=time.time_ns())

    def _post(self, level: str, text: str) -> None:
        """One event: a ``Log`` message, and ``on_event(level, text)`` (the CLI prints it)."""
        now = time.time_ns()
        if not self._closed.is_set():
            self.log_channel.log(Log(timestamp=Timestamp(now // 1_000_000_000, now % 1_000_000_000),
                                     level=_LEVELS.get(level, LogLevel.Info), message=text,
                                     name=f"beltarmd/{self.arm_id}"), log_time=now)
        if self.on_event is not None:
            self.on_event(level, text)

    # ------------------------------------------------------------------ services and assets
    def _services(self) -> list[foxglove.Service]:
        return [foxglove.Service(name=name, schema=foxglove.ServiceSchema(
                    name=f"beltarm.{name}", request=_json_schema(f"beltarm.{name}.Request", schema),
                    response=_json_schema(f"beltarm.{name}.Reply", REPLY_SCHEMA)),
                    handler=self._service_handler(name))
                for name, schema in SERVICE_REQUESTS.items()]

    def _service_handler(self, name: str):
        allowed = set(SERVICE_REQUESTS[name]["properties"])

        def handler(request) -> bytes:
            try:
                args = json.loads(request.payload) if request.payload.strip() else {}
            except ValueError as exc:
                raise ValueError(f"{name}: the request is not JSON ({exc})") from None
            if not isinstance(args, dict):
                raise ValueError(f"{name}: the request must be a JSON object")
            unknown = sorted(set(args) - allowed)
            if unknown:
                raise ValueError(f"{name}: unknown field(s) {unknown}; a request may have {sorted(allowed)}")
            try:
                reply = self.command(name, args)
            except (BeltarmError, TypeError, ValueError) as exc:
                self._post("warning", f"{name} from Foxglove client {request.client_id}: {exc}")
                raise RuntimeError(f"{name}: {exc}") from None
            if reply.get("ok") is False:
                self._post("warning", f"{name} from Foxglove client {request.client_id} refused: {reply.get('reason')}")
                raise RuntimeError(f"{name} refused: {reply.get('reason')}")
            self._post("info", f"{name} from Foxglove client {request.client_id}: {json.dumps(reply)[:200]}")
            return json.dumps(reply).encode()
        return handler

    def command(self, name: str, args: dict) -> dict:
        """The daemon's reply to command ``name`` (a service's request ``args``), sent by this viewer."""
        c = self.client
        if name == "enable":
            return c.enable()
        if name == "goto":
            if ("joint_angle" in args) == ("tool" in args):
                raise ValueError("give either joint_angle (4 rad) or tool (x, z, pitch, roll)")
            return c.goto(joint_angle=args.get("joint_angle"), tool=args.get("tool"), profile=args.get("profile"),
                          duration_s=args.get("duration"), wait=False)
        if name == "run":
            if not isinstance(args.get("trajectory"), str):
                raise ValueError("trajectory: a library name or a file the daemon may read")
            return c.run(args["trajectory"], feedback=args.get("feedback"), feedforward=args.get("feedforward"))
        if name == "estop":
            return c.command("estop", **({"reason": str(args["reason"])} if "reason" in args else {}))
        return c.command(name)

    def _asset(self, uri: str) -> bytes | None:
        path = self.assets.get(uri)
        return None if path is None else path.read_bytes()

    # ------------------------------------------------------------------ life cycle
    @property
    def port(self) -> int:
        return self.server.port

    def wait(self, timeout_s: float | None = None) -> bool:
        """Until :meth:`close` (True) or ``timeout_s`` passed (False)."""
        return self._closed.wait(timeout_s)

    def close(self) -> None:
        with self._lock:
            if self._closed.is_set() and self.client is None:
                return
            self._closed.set()
            for sub in self._subs:
                sub.undeclare()
            self._subs = []
            with self._state_lock:           # a state message being shown is done before the channels close
                pass
            if self.server is not None:
                self.server.stop()
                self.server = None
            if self.mcap is not None:
                self.mcap.close()
                self.mcap = None
            if self.ros2 is not None:
                self.ros2.close()
                self.ros2 = None
            if self.client is not None:
                self.client.close()
                self.client = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
