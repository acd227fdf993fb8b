"""Recorded runs: the daemon's state, requests, goals, mode changes and faults in an MCAP file.

MCAP (https://mcap.dev, the ``mcap`` package) is the robotics log format Foxglove and similar viewers
open. Every channel carries JSON messages (message encoding ``json``) described by a JSON Schema
(schema encoding ``jsonschema``), so a viewer plots any field without knowing beltarmd:

==========================  =======================  ==================================================
topic                       schema                   one message per
==========================  =======================  ==================================================
``/beltarm/<arm>/state``    ``beltarm.state.v3``     published state message (its fields,
                                                     ``beltarmd.io.zenoh_interface.STATE_DTYPE``,
                                                     among them ``reference_joint_angle``: theta_ref,
                                                     valid ``reference_lead_s`` after ``stamp_ns``)
                                                     plus ``mode_name``
``/beltarm/<arm>/truth``    ``beltarm.sim.truth.v3``  encoder sample of the simulated arm (``beltarmd.sim.truth``)
``/beltarm/<arm>/request``  ``beltarm.request``      request that changes something (enable, goto,
                                                     run, estop, ...) with the daemon's reply
``/beltarm/<arm>/goal``     ``beltarm.goal``         change of the latest goal (accepted, reached,
                                                     done with its run report, aborted ...)
``/beltarm/<arm>/mode``     ``beltarm.mode``         mode change (seen in the state stream)
``/beltarm/<arm>/fault``    ``beltarm.fault``        fault latched, with its reason
``/beltarm/<arm>/tick``     ``beltarm.tick.v3``      batch of published state messages, as their bytes:
                                                     state messages back to back (message encoding
                                                     ``numpy``, the schema the dtype's ``descr`` as
                                                     JSON); what :func:`read_recording` reads the
                                                     state from
``/beltarm/<arm>/plant``    ``beltarm.truth.v2``     batch of truth messages as their values: records of
                                                     :data:`TRUTH_DTYPE` (``stamp_ns`` then the
                                                     ``beltarmd.sim.truth`` fields), message encoding
                                                     ``numpy``; what :func:`read_recording` reads the
                                                     truth from
==========================  =======================  ==================================================

Log times are wall-clock ns (CLOCK_MONOTONIC stamps shifted by the offset at the recording's start); the
messages keep their monotonic ``stamp_ns``. A metadata record ``beltarm`` holds the arm id, description
hash, rate, structure matrix, torque limits, ``reference_lead_s`` and ``source`` ("beltarmd", or
"cosim": a lock-step run of ``beltarm cosim``, stamped in simulated time) as JSON strings.

Off the 1 kHz path: the loop thread only stores the state bytes it publishes anyway in a preallocated
ring (:meth:`Recorder.state`); a writer thread turns them into JSON and
writes them every ``FLUSH_INTERVAL_S``. If the writer falls more than the ring behind, the oldest states
are dropped and counted (``dropped``), never the loop delayed.

In the daemon: ``beltarmd --record FILE.mcap`` (the administrator's path), or at run time the zenoh query
``beltarm/<arm>/record`` with ``{"action": "start", "path": "NAME.mcap"}``, ``{"action": "stop"}`` or
``{}`` (status). A query's ``path`` is a bare file name in ``control.recording_dir`` (no separators, no
``..``), created exclusively without following a symlink (``O_CREAT | O_EXCL | O_NOFOLLOW``), the
directory never created (:func:`open_recording`). Read a file back with :func:`read_recording`.
"""
from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap.writer import Writer

from ..control.record import FIELD_DOC, STATE_VERSION
from ..errors import BeltarmError
from ..io.zenoh_interface import MODE_NAMES, STATE_DTYPE, STATE_SCHEMA
from ..joints import N_JOINTS
from ..sim.truth import FIELDS as TRUTH_FIELDS
from ..sim.truth import SCHEMA as TRUTH_SCHEMA
from ..sim.truth import decode_truth

log = logging.getLogger("beltarmd")

FLUSH_INTERVAL_S = 0.02
RING_SECONDS = 4.0                  # states the ring holds, in seconds of the loop's rate
N = N_JOINTS

# ---------------------------------------------------------------------- schemas
_UNITS = FIELD_DOC


def _vector(description: str) -> dict:
    return {"type": "array", "items": {"type": "number"}, "minItems": N, "maxItems": N, "description": description}


def _state_schema() -> dict:
    props = {}
    for name in STATE_DTYPE.names:
        dtype = STATE_DTYPE[name]
        if dtype.shape:
            props[name] = _vector(_UNITS[name])
        else:
            props[name] = {"type": "integer" if dtype.base.kind in "ui" else "number", "description": _UNITS[name]}
    props["mode_name"] = {"type": "string", "enum": list(MODE_NAMES)}
    return {"title": STATE_SCHEMA, "type": "object", "properties": props}


def _truth_schema() -> dict:
    props = {"stamp_ns": {"type": "integer", "description": "CLOCK_MONOTONIC when recorded (ns)"},
             "time": {"type": "number", "description": "plant time (s)"},
             "monotonic_s": {"type": "number", "description": "CLOCK_MONOTONIC when the plant reached time (s)"}}
    units = {"joint_angle": "rad", "joint_velocity": "rad/s", "belt_torque": "Nm", "motor_angle": "rad",
             "motor_velocity": "rad/s", "motor_torque": "Nm, applied"}
    props.update({name: _vector(units[name]) for name, n in TRUTH_FIELDS if n == N})
    return {"title": TRUTH_SCHEMA, "type": "object", "properties": props}


_OBJECT = {"type": "object"}
TRUTH_DTYPE = np.dtype([("stamp_ns", "<u8")] + [(name, "<f8", (n,)) if n > 1 else (name, "<f8")
                                                for name, n in TRUTH_FIELDS])
TICK_SCHEMA, TRUTH_BATCH_SCHEMA = f"beltarm.tick.v{STATE_VERSION}", "beltarm.truth.v2"
RAW_ENCODING = "numpy"           # a raw channel's messages: records of its dtype back to back
# raw channel topic -> (schema, records' dtype, its JSON twin for viewers, not read back when it is there)
RAW_CHANNELS = {"tick": (TICK_SCHEMA, STATE_DTYPE, "state"), "plant": (TRUTH_BATCH_SCHEMA, TRUTH_DTYPE, "truth")}

SCHEMAS = {
    "state": (STATE_SCHEMA, _state_schema()),
    "truth": (TRUTH_SCHEMA, _truth_schema()),
    "request": ("beltarm.request", {"title": "beltarm.request", "type": "object", "properties": {
        "stamp_ns": {"type": "integer"}, "name": {"type": "string"}, "args": _OBJECT, "reply": _OBJECT}}),
    "goal": ("beltarm.goal", {"title": "beltarm.goal", "type": "object", "properties": {
        "stamp_ns": {"type": "integer"}, "id": {"type": "integer"}, "kind": {"type": "string"},
        "state": {"type": "string"}, "target": _vector("joint angles (rad)"), "name": {"type": ["string", "null"]},
        "report": {"type": ["object", "null"]}, "reason": {"type": ["string", "null"]}}}),
    "mode": ("beltarm.mode", {"title": "beltarm.mode", "type": "object", "properties": {
        "stamp_ns": {"type": "integer"}, "mode": {"type": "string"}, "previous": {"type": ["string", "null"]}}}),
    "fault": ("beltarm.fault", {"title": "beltarm.fault", "type": "object", "properties": {
        "stamp_ns": {"type": "integer"}, "reason": {"type": "string"}, "mode": {"type": "string"}}}),
}


class Recorder:
    """Records the daemon's run to MCAP between :meth:`start` and :meth:`stop` (see the module docstring).

    ``supervisor`` (optional, a :class:`~beltarmd.control.supervisor.GoalSupervisor`): the goals and fault
    reasons come from its snapshot, the reference's lead from its law. ``source``
    says what ran (metadata): "beltarmd" (real-time loop) or "cosim" (lock-step, simulated time, no jitter).
    """

    def __init__(self, config, supervisor=None, source: str = "beltarmd"):
        self.config = config
        self.source = source
        self.arm_id = config.arm_id
        self.supervisor = supervisor
        control = config.control
        capacity = 1
        while capacity < RING_SECONDS * control.rate_hz:
            capacity *= 2
        self._mask = capacity - 1
        self._payloads: list = [None] * capacity
        self._head = 0                                       # states stored (loop thread)
        self._tail = 0                                       # states written (writer thread)
        self._truth: deque = deque()
        self._events: deque = deque()
        self._lock = threading.Lock()                        # start/stop
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._writer: Writer | None = None
        self.recording = False
        self.path: Path | None = None
        self.messages = 0
        self.dropped = 0
        self._offset_ns = 0

    # ------------------------------------------------------------------ hooks (the daemon's threads)
    def state(self, payload: bytes) -> None:
        """The loop thread, each published state (the state message's bytes): keep them (nothing allocated)."""
        if not self.recording:
            return
        head = self._head
        self._payloads[head & self._mask] = payload
        self._head = head + 1

    def tee(self, publish):
        """``publish`` (the state publisher) that also records what it publishes."""
        def publish_and_record(payload: bytes) -> None:
            publish(payload)
            self.state(payload)
        return publish_and_record

    def truth(self, payload: bytes, stamp_ns: int | None = None) -> None:
        """A truth message of the simulated arm (``beltarmd.sim.truth`` format), stamped now by default."""
        if self.recording:
            self._truth.append((time.monotonic_ns() if stamp_ns is None else stamp_ns, payload))

    def request(self, name: str, args: dict, reply: dict | None, stamp_ns: int | None = None) -> None:
        """A request and the daemon's reply (JSON-able values only)."""
        if self.recording:
            self._event("request", {"name": name, "args": args, "reply": reply}, stamp_ns)

    def observe(self, answer):
        """``answer(name, args, received_s) -> reply`` (the daemon's request handler) that also records the
        requests, stamped when they were received."""
        def answer_and_record(name: str, args: dict, received_s: float) -> dict:
            reply = answer(name, args, received_s)
            if name not in ("status", "list", "record"):
                self.request(name, args, reply, int(received_s * 1e9))
            return reply
        return answer_and_record

    def command(self, args: dict) -> dict:
        """The ``record`` query: ``{"action": "start", "path": FILE}``, ``{"action": "stop"}``, ``{}``."""
        action = args.get("action", "status")
        try:
            if action == "start":
                path = args.get("path")
                if not isinstance(path, str) or not path:
                    raise BeltarmError("record start: payload needs {\"path\": \"NAME.mcap\"}")
                if self.recording:
                    raise BeltarmError(f"already recording to {self.path}: stop first")
                directory = self.config.recording_dir
                self.start(directory / path, stream=open_recording(directory, path))
            elif action == "stop":
                if not self.recording:
                    raise BeltarmError("record stop: not recording")
                self.stop()
            elif action != "status":
                raise BeltarmError(f"record: action must be start, stop or status, got {action!r}")
        except BeltarmError as exc:
            return {"ok": False, "reason": str(exc)}
        return {"ok": True, **self.status()}

    def status(self) -> dict:
        return {"recording": self.recording, "path": str(self.path) if self.path else None,
                "messages": self.messages, "dropped": self.dropped}

    # ------------------------------------------------------------------ start / stop
    def start(self, path, stream=None) -> Path:
        """Open ``path`` (.mcap; a local caller's: parents created, overwritten) and record from now on;
        ``stream``: the file already opened (:func:`open_recording`, the ``record`` query's)."""
        path = Path(path)
        if path.suffix != ".mcap":
            raise BeltarmError(f"{path}: recordings end in .mcap")
        with self._lock:
            if self.recording:
                if stream is not None:
                    stream.close()
                raise BeltarmError(f"already recording to {self.path}: stop first")
            try:
                if stream is None:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    stream = open(path, "wb")
            except OSError as exc:
                raise BeltarmError(f"{path}: cannot write the recording ({exc.strerror})") from None
            writer = Writer(stream)
            writer.start(profile="", library="beltarmd")
            self._channels = {}
            for topic, (schema_name, schema) in SCHEMAS.items():
                schema_id = writer.register_schema(schema_name, "jsonschema", json.dumps(schema).encode())
                self._channels[topic] = writer.register_channel(f"/beltarm/{self.arm_id}/{topic}", "json", schema_id)
            # the state's and the truth's values as well: read back in one np.frombuffer (a 30 s run's JSON
            # takes seconds)
            for topic, (schema_name, dtype, _) in RAW_CHANNELS.items():
                schema_id = writer.register_schema(schema_name, RAW_ENCODING, json.dumps(dtype.descr).encode())
                self._channels[topic] = writer.register_channel(f"/beltarm/{self.arm_id}/{topic}", RAW_ENCODING,
                                                                schema_id)
            writer.add_metadata("beltarm", {k: json.dumps(v) for k, v in self._meta().items()})
            self._writer, self._stream, self.path = writer, stream, path
            self.messages = self.dropped = 0
            self._offset_ns = time.time_ns() - time.monotonic_ns()
            self._tail = self._head
            self._truth.clear()
            self._events.clear()
            self._last_mode = None
            self._last_goal = None
            self._faults_seen = len(self.supervisor.snapshot.faults) if self.supervisor is not None else 0
            self._last_stamp = time.monotonic_ns()
            self._stop.clear()
            self._thread = threading.Thread(target=self._write_loop, name="beltarm-recorder", daemon=True)
            self._thread.start()
            self.recording = True
        log.info("recording to %s", path)
        return path

    def stop(self) -> dict:
        """Write what is left, close the file; the recorder's status."""
        with self._lock:
            if not self.recording:
                return self.status()
            self.recording = False
            self._stop.set()
            self._thread.join()
            self._thread = None
            self._writer.finish()
            self._stream.close()
            self._writer = None
        log.info("recorded %d messages to %s (%d states dropped)", self.messages, self.path, self.dropped)
        return self.status()

    def close(self) -> None:
        """Stop recording (the file is complete)."""
        self.stop()

    def _meta(self) -> dict:
        from ..model.arm import load_arm
        c = self.supervisor.law if self.supervisor is not None else None
        arm = c.arm if c is not None else load_arm(self.config)
        return {"source": self.source, "arm_id": self.arm_id, "description_hash": self.config.description_hash,
                "rate_hz": self.config.control.rate_hz,
                "state_decimation": self.config.zenoh.state_decimation,
                "structure_matrix": arm.transmission.S.tolist(), "torque_limits_Nm": list(arm.torque_limits_Nm),
                "reference_lead_s": c.lookahead_s if c is not None else 0.0,
                "motors": [m.name for m in self.config.motors]}

    # ------------------------------------------------------------------ the writer thread
    def _event(self, topic: str, message: dict, stamp_ns: int | None = None) -> None:
        self._events.append((topic, time.monotonic_ns() if stamp_ns is None else stamp_ns, message))

    def _write_loop(self) -> None:
        try:
            while not self._stop.wait(FLUSH_INTERVAL_S):
                self._drain()
            self._drain()
        except Exception:   # a broken recording must not take the daemon down
            log.exception("the recorder stopped writing %s", self.path)

    def _drain(self) -> None:
        self._write_states()
        self._watch_goals()
        self._write_truth()
        while self._events:
            topic, stamp, message = self._events.popleft()
            self._write(topic, stamp, {"stamp_ns": stamp, **message})

    def _write_truth(self) -> None:
        """The truth that came since the last drain: its values in one batch (``plant``), and each message
        as JSON for viewers (``truth``)."""
        batch = []
        while self._truth:
            stamp, payload = self._truth.popleft()
            truth = decode_truth(payload)
            batch.append((stamp, *truth.values()))
            self._write("truth", stamp, {"stamp_ns": stamp, **{k: v.tolist() if hasattr(v, "tolist") else v
                                                               for k, v in truth.items()}})
        if batch:
            self._write_raw("plant", np.array(batch, TRUTH_DTYPE))

    def _write_raw(self, topic: str, records: np.ndarray, sequence: int = 0) -> None:
        """A batch of records in one message of a raw channel, at the first one's time."""
        first = int(records["stamp_ns"][0]) + self._offset_ns
        self._writer.add_message(self._channels[topic], log_time=first, publish_time=first,
                                 data=records.tobytes(), sequence=sequence)

    def _write_states(self) -> None:
        head, tail = self._head, self._tail
        capacity = self._mask + 1
        if head - tail > capacity:                  # fell behind by more than the ring: lose the oldest
            self.dropped += head - tail - capacity
            tail = head - capacity
        if head == tail:
            return
        slots = [k & self._mask for k in range(tail, head)]
        records = np.frombuffer(b"".join(self._payloads[s] for s in slots), STATE_DTYPE)
        if self._head - tail > capacity:            # the loop overwrote slots while we read them
            lost = self._head - tail - capacity
            self.dropped += lost
            records = records[lost:]
        self._tail = head
        if len(records):
            self._write_raw("tick", records, sequence=int(records["seq"][0]))
        columns = {name: records[name].tolist() for name in STATE_DTYPE.names}
        for k in range(len(records)):
            message = {name: columns[name][k] for name in STATE_DTYPE.names}
            mode = message["mode"]
            message["mode_name"] = MODE_NAMES[mode] if mode < len(MODE_NAMES) else str(mode)
            stamp = message["stamp_ns"]
            if mode != self._last_mode:
                self._write("mode", stamp, {"stamp_ns": stamp, "mode": message["mode_name"],
                                            "previous": MODE_NAMES[self._last_mode] if self._last_mode is not None
                                            else None})
                self._last_mode = mode
            self._write("state", stamp, message, sequence=message["seq"])
            self._last_stamp = stamp

    def _watch_goals(self) -> None:
        """Goals and faults as the supervisor's snapshot has them now (stamped with the latest state)."""
        if self.supervisor is None:
            return
        snap = self.supervisor.snapshot
        goal = snap.goal
        if goal is not None and (goal.id, goal.state) != self._last_goal:
            self._last_goal = (goal.id, goal.state)
            self._write("goal", self._last_stamp, {"stamp_ns": self._last_stamp, **goal.as_dict()})
        faults = snap.faults
        if len(faults) < self._faults_seen:          # reset cleared them
            self._faults_seen = 0
        for reason in faults[self._faults_seen:]:
            self._write("fault", self._last_stamp, {"stamp_ns": self._last_stamp, "reason": reason,
                                                    "mode": snap.mode.name})
        self._faults_seen = len(faults)

    def _write(self, topic: str, stamp_ns: int, message: dict, sequence: int = 0) -> None:
        log_time = stamp_ns + self._offset_ns
        self._writer.add_message(self._channels[topic], log_time=log_time, publish_time=log_time,
                                 data=json.dumps(message).encode(), sequence=sequence)
        self.messages += 1


# ---------------------------------------------------------------------- reading back
@dataclass
class Recording:
    """A recording read back: ``meta`` (the ``beltarm`` metadata), ``state`` and ``truth`` as dicts of
    arrays (None when absent), the other channels' messages per topic name (request, goal, mode, fault)."""

    meta: dict
    state: dict | None
    truth: dict | None
    events: dict = field(default_factory=dict)
    topics: dict = field(default_factory=dict)     # full topic -> (schema name, message encoding)


def open_recording(directory: Path, name: str):
    """A new recording ``name`` in ``directory`` for a remote request: a bare ``*.mcap`` file name (no
    separator, no ``..``), created exclusively (an existing file or symlink is refused, never followed or
    overwritten), the directory not created. The binary file object; BeltarmError naming the problem."""
    where = f"control.recording_dir {directory}"
    if name in (".", "..") or "/" in name or "\\" in name or "\0" in name or name.startswith("."):
        raise BeltarmError(f"record: {name!r} is not a bare file name: recordings go to {where}, named NAME.mcap")
    if not name.endswith(".mcap") or len(name) <= len(".mcap"):
        raise BeltarmError(f"record: {name!r}: recordings end in .mcap")
    try:
        directory_fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    except OSError as exc:
        raise BeltarmError(f"record: {where}: {exc.strerror} (the directory is not created)") from None
    try:
        fd = os.open(name, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644,
                     dir_fd=directory_fd)
    except FileExistsError:
        raise BeltarmError(f"record: {name} exists in {where}: recordings are never overwritten") from None
    except OSError as exc:
        raise BeltarmError(f"record: {name} in {where}: cannot create it ({exc.strerror})") from None
    finally:
        os.close(directory_fd)
    return os.fdopen(fd, "wb")


def read_recording(path, fields=None) -> Recording:
    """Read a recording with mcap's reader (the JSON channels of :class:`Recorder`). ``fields``: the state
    and truth fields to turn into arrays (default: all; a plot needs a few of the state message's many)."""
    path = Path(path)
    columns: dict[str, list[dict]] = {}
    topics = {}
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            meta = {}
            for record in reader.iter_metadata():
                if record.name == "beltarm":
                    meta = {k: json.loads(v) for k, v in record.metadata.items()}
            raw: dict[str, list] = {}
            by_schema = {schema_name: topic for topic, (schema_name, _, _) in RAW_CHANNELS.items()}
            batches: dict[str, list] = {topic: [] for topic in RAW_CHANNELS}
            # the JSON twins of the raw channels (for viewers) are not even parsed when the raw ones are there
            summary = reader.get_summary()
            topics_read = None
            if summary is not None:
                names = {c.topic: summary.schemas[c.schema_id].name if c.schema_id in summary.schemas else ""
                         for c in summary.channels.values()}
                twins = tuple(f"/{RAW_CHANNELS[by_schema[n]][2]}" for n in names.values() if n in by_schema)
                topics_read = [t for t in names if not (twins and t.endswith(twins))]
            # in file order (mcap's log-time order merges through a heap: most of the reading time), then
            # each channel sorted by log time (already nearly sorted: linear for Python's sort)
            for schema, channel, message in reader.iter_messages(topics=topics_read, log_time_order=False):
                topics[channel.topic] = (schema.name if schema else "", channel.message_encoding)
                if channel.message_encoding == RAW_ENCODING and schema is not None and schema.name in by_schema:
                    batches[by_schema[schema.name]].append((message.log_time, message.data))
                    continue
                if channel.message_encoding != "json":
                    continue
                raw.setdefault(channel.topic.rsplit("/", 1)[-1], []).append((message.log_time, message.data))
            for topic, batch in batches.items():   # a raw channel read: its JSON twin is for viewers
                if batch:
                    raw.pop(RAW_CHANNELS[topic][2], None)
            for topic, messages in raw.items():
                messages.sort(key=lambda m: m[0])
                columns[topic] = json.loads(b"[" + b",".join(m[1] for m in messages) + b"]")
    except FileNotFoundError:
        raise BeltarmError(f"{path}: no such recording") from None
    except Exception as exc:  # mcap raises its own errors for truncated or foreign files
        raise BeltarmError(f"{path}: not a readable MCAP recording ({type(exc).__name__}: {exc})") from None

    def arrays(messages):
        if not messages:
            return None
        return {name: np.array([m[name] for m in messages]) for name in messages[0]
                if not isinstance(messages[0][name], (str, dict)) and messages[0][name] is not None
                and (fields is None or name in fields)}

    def from_raw(topic, always=()):
        """A raw channel's records as arrays; a recording of before that channel: its JSON twin's."""
        batch = batches[topic]
        if not batch:
            return arrays(columns.pop(RAW_CHANNELS[topic][2], []))
        batch.sort(key=lambda m: m[0])
        dtype = RAW_CHANNELS[topic][1]
        records = np.frombuffer(b"".join(m[1] for m in batch), dtype)
        return {name: records[name].copy() for name in dtype.names
                if fields is None or name in fields or name in always}

    state = from_raw("tick", always=("mode",))
    if state is not None:
        state["mode_name"] = np.array([MODE_NAMES[m] if m < len(MODE_NAMES) else str(m) for m in state["mode"]])
    truth = from_raw("plant")
    return Recording(meta=meta, state=state, truth=truth, events=columns, topics=topics)
