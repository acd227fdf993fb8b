"""``beltarm view`` against a running embedded-default beltarmd (the simulated arm), with real clients:

- a WebSocket client (``websockets``, subprotocol ``foxglove.sdk.v1``; the Foxglove WebSocket protocol):
  ``serverInfo``, the advertised channels and services with their schemas, subscriptions decoded with
  ``foxglove-schemas-protobuf`` (``/joint_states``, ``/beltarm/log``) and as JSON (``/beltarm/state``,
  ``/diagnostics``), ``fetchAsset`` of the URDF, service calls (``enable``, ``goto``, ``estop``, ``reset``;
  the local user is an operator in the default configuration, docs/security.md);
- ROS 2 over rmw_zenoh: a zenoh router (a session in router mode, as ``rmw_zenohd``) between the viewer
  and a subscriber on rmw_zenoh's key; the CDR decoded by ``rosbags``' typestore (an independent
  implementation), the key's type hash from ``rosbags``, the liveliness tokens and the attachment checked
  against rmw_zenoh's docs/design.md ("Topic and Service name mapping to Zenoh key expressions", "Graph
  Cache", "Publishers": 8 bytes sequence number, 8 bytes timestamp, 1 byte GID length, 16 bytes GID);
- ``--record``: the same channels in the MCAP file;
- bad input: a clear error, exit 2, no traceback.
Zenoh: explicit tcp/127.0.0.1 endpoints only, multicast scouting off.
"""
from __future__ import annotations

import base64
import collections
import json
import re
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Log_pb2 import Log
from google.protobuf import descriptor_pb2
from rosbags.typesys import Stores, get_typestore
from websockets.sync.client import connect as ws_connect

from beltarmd.client import Client
from beltarmd.io.zenoh_interface import open_session, session_config
from conftest import REPO
from test_daemon_e2e import daemon, free_endpoint  # noqa: F401  (the module's daemon: the embedded default)

VENV_BIN = Path(sys.executable).parent
JOINTS = ["joint_1", "joint_2", "joint_3", "joint_4"]
SUBPROTOCOL = "foxglove.sdk.v1"
TOPICS = {"/joint_states": ("protobuf", "foxglove.JointStates"), "/beltarm/state": ("json", "beltarm.State"),
          "/beltarm/log": ("protobuf", "foxglove.Log"), "/diagnostics": ("json", "beltarm.Diagnostics")}
SERVICES = {"enable", "disable", "estop", "reset", "goto", "run"}


def _zenoh(mode: str, listen=(), connect=()):
    return open_session(session_config({"mode": mode, "listen": list(listen), "connect": list(connect),
                                        "multicast_scouting": False}), f"test {mode}")


class Foxglove:
    """A Foxglove WebSocket client: the JSON ops and the binary opcodes of the protocol."""

    def __init__(self, port: int):
        self.ws = ws_connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], open_timeout=5).__enter__()
        self.server_info, self.channels, self.services, self.pending = None, {}, {}, []
        self.by_subscription: dict[int, collections.deque] = collections.defaultdict(collections.deque)
        end = time.monotonic() + 5
        while (self.server_info is None or len(self.channels) < len(TOPICS) or not self.services) \
                and time.monotonic() < end:
            self._handle(self.ws.recv(timeout=5))

    def _handle(self, frame):
        if isinstance(frame, str):
            op = json.loads(frame)
            if op["op"] == "serverInfo":
                self.server_info = op
            elif op["op"] == "advertise":
                self.channels.update({c["topic"]: c for c in op["channels"]})
            elif op["op"] == "advertiseServices":
                self.services.update({s["name"]: s for s in op["services"]})
            else:
                self.pending.append(op)
        elif frame[0] == 0x01:          # message data: subscription id, log time, payload
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            self.by_subscription[sub_id].append((log_time, frame[13:]))
        else:
            self.pending.append(frame)

    def _receive(self, end: float, what: str) -> None:
        """One frame received and sorted (or none until ``end``); AssertionError naming ``what`` past ``end``."""
        left = end - time.monotonic()
        if left <= 0:
            raise AssertionError(what)
        try:
            self._handle(self.ws.recv(timeout=left))
        except TimeoutError:
            pass

    def next(self, match, timeout_s: float = 5.0):
        """The first pending or arriving frame for which ``match(frame)`` is not None: its value."""
        end = time.monotonic() + timeout_s
        while True:
            for i, frame in enumerate(self.pending):
                value = match(frame)
                if value is not None:
                    del self.pending[i]
                    return value
            self._receive(end, f"nothing matched within {timeout_s} s")

    def subscribe(self, topic: str, sub_id: int) -> None:
        self.ws.send(json.dumps({"op": "subscribe",
                                 "subscriptions": [{"id": sub_id, "channelId": self.channels[topic]["id"]}]}))

    def message(self, sub_id: int, timeout_s: float = 5.0) -> tuple[int, bytes]:
        """(log time ns, payload) of the next message on subscription ``sub_id``."""
        end = time.monotonic() + timeout_s
        queue = self.by_subscription[sub_id]
        while not queue:
            self._receive(end, f"no message on subscription {sub_id} within {timeout_s} s")
        return queue.popleft()

    def messages(self, sub_id: int, seconds: float) -> list[tuple[int, bytes, float]]:
        out, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                t, payload = self.message(sub_id, max(0.01, end - time.monotonic()))
            except AssertionError:
                break
            out.append((t, payload, time.monotonic()))
        return out

    def call(self, name: str, request: dict, call_id: int, timeout_s: float = 10.0):
        """A service call (opcode 0x02): ("ok", reply dict) or ("failed", message)."""
        service_id = self.services[name]["id"]
        encoding = b"json"
        self.ws.send(struct.pack("<BIII", 0x02, service_id, call_id, len(encoding)) + encoding
                     + json.dumps(request).encode())

        def match(frame):
            if isinstance(frame, bytes) and frame[0] == 0x03 and struct.unpack_from("<II", frame, 1) == (service_id, call_id):
                n = struct.unpack_from("<I", frame, 9)[0]
                return "ok", json.loads(frame[13 + n:])
            if isinstance(frame, dict) and frame.get("op") == "serviceCallFailure" and frame["callId"] == call_id:
                return "failed", frame["message"]
        return self.next(match, timeout_s)

    def fetch_asset(self, uri: str, request_id: int) -> tuple[int, bytes]:
        """(status 0 ok / 1 error, data or error message) of fetchAsset (reply opcode 0x04)."""
        self.ws.send(json.dumps({"op": "fetchAsset", "uri": uri, "requestId": request_id}))

        def match(frame):
            if isinstance(frame, bytes) and frame[0] == 0x04 and struct.unpack_from("<I", frame, 1)[0] == request_id:
                status, n = frame[5], struct.unpack_from("<I", frame, 6)[0]
                return (status, frame[10 + n:]) if status == 0 else (status, frame[10:10 + n])
        return self.next(match)

    def close(self):
        self.ws.close()


def _start_view(*args) -> tuple[subprocess.Popen, int]:
    proc = subprocess.Popen([str(VENV_BIN / "beltarm"), "view", "--port", "0", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    m = re.search(r"ws://127\.0\.0\.1:(\d+)", line)
    if m is None:
        proc.kill()
        raise AssertionError(f"beltarm view did not start: {line}{proc.communicate(timeout=10)}")
    return proc, int(m.group(1))


@pytest.fixture(scope="module")
def router():
    endpoint = free_endpoint()
    session = _zenoh("router", listen=[endpoint])
    try:
        yield endpoint, session
    finally:
        session.close()


@pytest.fixture(scope="module")
def view(daemon, router, tmp_path_factory):  # noqa: F811
    recording = tmp_path_factory.mktemp("view") / "view.mcap"
    proc, port = _start_view("--connect", daemon.endpoint, "--ros2", "--ros-connect", router[0],
                             "--record", str(recording), "--query-timeout", "10")
    try:
        yield {"proc": proc, "port": port, "recording": recording}
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def fox(view):
    client = Foxglove(view["port"])
    yield client
    client.close()


@pytest.fixture(scope="module")
def arm(daemon):  # noqa: F811
    with Client(daemon.endpoint, timeout_s=3.0, raise_refused=False) as c:
        yield c


def test_server_info_channels_services_schemas(fox):
    assert fox.ws.subprotocol == SUBPROTOCOL
    assert fox.server_info["name"] == "beltarm arm1"
    assert {"services", "assets"} <= set(fox.server_info["capabilities"])
    for topic, (encoding, schema_name) in TOPICS.items():
        channel = fox.channels[topic]
        assert (channel["encoding"], channel["schemaName"]) == (encoding, schema_name), channel
    files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(fox.channels["/joint_states"]["schema"]))
    assert any(m.name == "JointStates" for f in files.file for m in f.message_type)
    state_schema = json.loads(fox.channels["/beltarm/state"]["schema"])
    assert {"reference", "measured", "motor_torque_cmd", "motor_torque", "filter_active",
            "compute_us", "jitter_us"} <= set(state_schema["properties"])
    assert set(fox.services) == SERVICES
    goto = fox.services["goto"]
    assert goto["request"]["encoding"] == "json"
    assert "joint_angle" in json.loads(goto["request"]["schema"])["properties"]


def test_fetch_asset_returns_the_urdf(fox):
    status, data = fox.fetch_asset("package://beltarm/beltarm.urdf", 1)
    assert status == 0 and data == (REPO / "config" / "beltarm.urdf").read_bytes()
    status, message = fox.fetch_asset("package://beltarm/../beltarm.yaml", 2)
    assert status == 1 and message


def _not_in_fault(arm):
    """The daemon is not in FAULT before a test drives it (a fault here, a missed deadline too, is a failure)."""
    s = arm.status()
    assert s["mode"] != "FAULT", s["faults"]


def test_goto_service_moves_the_arm(fox, arm):
    _not_in_fault(arm)
    status, reply = fox.call("enable", {}, 1)
    assert status == "ok" and reply["mode"] == "HOLD", reply
    target = [0.3, 0.5, 0.0, 0.2]
    status, reply = fox.call("goto", {"joint_angle": target}, 2)
    assert status == "ok" and reply["ok"] and reply["goal_id"] > 0, reply
    done = arm.wait_goal(reply["goal_id"], reply["duration_s"] + 10)
    assert done["state"] == "reached", done
    assert np.allclose(arm.status()["joint_angle"], target, atol=0.01)
    # a refusal is a failed call with the daemon's reason, and changes nothing
    status, message = fox.call("goto", {"joint_angle": [0.1, 0.2, 0.3]}, 3)
    assert status == "failed" and "must have 4 joint angles" in message, message
    status, message = fox.call("goto", {"joint_angle": target, "speed": 2}, 4)
    assert status == "failed" and "unknown field" in message, message


def test_joint_states_equal_status_within_one_state_period(fox, arm):
    fox.subscribe("/joint_states", 10)
    fox.subscribe("/beltarm/state", 11)
    first = fox.message(11)                          # streaming (a published state status may be: kept)
    status = arm.status()
    joint_states = fox.messages(10, 0.5)
    states = {t: json.loads(payload) for t, payload, _ in [(*first, 0.0), *fox.messages(11, 0.2)]}
    assert len(joint_states) >= 10, "about 100 Hz"
    decoded = {}
    for log_time, payload, _ in joint_states:
        msg = JointStates.FromString(payload)
        assert [j.name for j in msg.joints] == JOINTS
        assert msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos == log_time
        decoded[log_time] = [j.position for j in msg.joints]
    stamps = np.array(sorted(decoded))
    assert np.median(np.diff(stamps)) == pytest.approx(10e6, abs=1e3)   # decimated over the arm's stamps
    seqs = [m["seq"] for _, m in sorted(states.items())]
    assert len(seqs) >= 2 and np.all(np.diff(seqs) >= 1)                # in the arm's order
    # /joint_states carries each state's angles under its stamp: where the plot channel has the same
    # stamp, the same angles to the bit
    same = [(decoded[t], states[t]["measured"]) for t in decoded if t in states]
    assert all(q == measured for q, measured in same)
    # status reads the loop's newest state message, the one the state stream publishes: one state message
    # has its angles to the bit (when the plot channel kept every one), and the /joint_states message
    # nearest to it in time (at most one /joint_states period, 10 state periods, away) differs by what
    # the arm's angles did meanwhile; at rest in HOLD, the encoders' last bits
    read = [t for t, m in states.items() if m["measured"] == status["joint_angle"]]
    if len(seqs) == seqs[-1] - seqs[0] + 1:
        assert read, "status's angles are those of a published state"
    if read:
        nearest = min(decoded, key=lambda t: abs(t - read[0]))
        assert abs(nearest - read[0]) <= 10e6
    q = np.array(list(decoded.values()))
    assert np.min(np.max(np.abs(q - status["joint_angle"]), axis=1)) < 0.002


def test_events_as_log_messages_and_estop_reset_services(fox, arm):
    _not_in_fault(arm)
    if arm.status()["mode"] == "DISABLED":
        assert fox.call("enable", {}, 29)[0] == "ok"
    fox.subscribe("/beltarm/log", 20)
    status, reply = fox.call("estop", {"reason": "from the viewer test"}, 30)
    assert status == "ok" and reply["mode"] == "FAULT", reply
    texts = []
    end = time.monotonic() + 5
    while time.monotonic() < end and not any("-> FAULT" in t for t in texts):
        _, payload = fox.message(20, 5)
        log = Log.FromString(payload)
        texts.append(log.message)
        if "-> FAULT" in log.message:
            assert log.level == Log.Level.ERROR and log.name == "beltarmd/arm1"
    assert any("-> FAULT" in t for t in texts), texts
    while not any("from the viewer test" in t for t in texts):      # the fault's reason, from status
        texts.append(Log.FromString(fox.message(20, 5)[1]).message)
    for call_id in range(31, 80):                  # the arm damps for a moment after the fault
        status, reply = fox.call("reset", {}, call_id)
        if status == "ok" or "still damping" not in reply:
            break
        time.sleep(0.1)
    assert status == "ok" and reply["mode"] == "DISABLED", reply


def test_diagnostics_per_motor_bus_and_loop(fox):
    fox.subscribe("/diagnostics", 40)
    end = time.monotonic() + 15
    while True:                         # the first after status answered (a busy daemon may be late)
        _, payload = fox.message(40, 15)
        names = {s["name"]: s for s in json.loads(payload)["status"]}
        if "beltarm/arm1/motor/m1" in names or time.monotonic() > end:
            break
    for motor in ("m1", "m2", "m3", "m4"):
        entry = names[f"beltarm/arm1/motor/{motor}"]
        values = {v["key"]: v["value"] for v in entry["values"]}
        assert "missing_replies" in values and "voltage_V" in values
    assert {"beltarm/arm1/bus/can0", "beltarm/arm1/bus/can1", "beltarm/arm1/loop", "beltarm/arm1/state"} <= set(names)


def test_ros2_joint_states_over_rmw_zenoh(view, router, arm):
    typestore = get_typestore(Stores.ROS2_JAZZY)
    type_hash = typestore.hash_rihs01("sensor_msgs/msg/JointState")
    data_key = f"0/joint_states/sensor_msgs::msg::dds_::JointState_/{type_hash}"
    sub = _zenoh("client", connect=[router[0]])
    try:
        tokens = [str(r.ok.key_expr) for r in sub.liveliness().get("@ros2_lv/0/**", timeout=3.0) if r.ok]
        samples = []
        s = sub.declare_subscriber(data_key, lambda sample: samples.append(
            (sample.payload.to_bytes(), sample.attachment.to_bytes() if sample.attachment else None)))
        status = arm.status()
        time.sleep(0.3)
        s.undeclare()
    finally:
        sub.close()
    # "@ros2_lv/<domain>/<session id>/<node id>/<node id>/NN/<enclave>/<namespace>/<node>" and the
    # publisher's ".../<node id>/<entity id>/MP/%/%/<node>/%joint_states/<type>/<hash>/<qos>"
    node = [t for t in tokens if re.fullmatch(r"@ros2_lv/0/[0-9a-f]+/(\d+)/\1/NN/%/%/beltarm_viewer", t)]
    publisher = [t for t in tokens if re.fullmatch(
        r"@ros2_lv/0/[0-9a-f]+/\d+/\d+/MP/%/%/beltarm_viewer/%joint_states/sensor_msgs::msg::dds_::JointState_/"
        + type_hash + r"/::,10:,:,:,,", t)]
    assert len(node) == 1 and len(publisher) == 1, tokens
    assert node[0].split("/")[2] == publisher[0].split("/")[2]      # one session
    assert len(samples) >= 15, "about 100 Hz"
    sequence, gids = [], set()
    for payload, attachment in samples:
        msg = typestore.deserialize_cdr(payload, "sensor_msgs/msg/JointState")
        assert list(msg.name) == JOINTS and len(msg.position) == len(msg.velocity) == len(msg.effort) == 4
        # 8 bytes sequence number, 8 bytes timestamp (ns since the UNIX epoch), 1 byte GID length, 16 bytes GID
        assert attachment is not None and len(attachment) == 33
        seq, stamp_ns, gid_len = struct.unpack_from("<qqB", attachment)
        assert gid_len == 16 and abs(stamp_ns - time.time_ns()) < 5e9
        sequence.append(seq)
        gids.add(attachment[17:])
        header_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        assert abs(header_ns - stamp_ns) < 1e9
    assert np.all(np.diff(sequence) == 1) and min(sequence) >= 1 and len(gids) == 1
    positions = np.array([typestore.deserialize_cdr(p, "sensor_msgs/msg/JointState").position for p, _ in samples])
    v = np.max(np.abs(status["joint_velocity"]))
    assert np.min(np.max(np.abs(positions - status["joint_angle"]), axis=1)) <= v * 0.5 + 1e-4


def test_record_has_the_same_channels(view):
    from mcap.reader import make_reader
    proc = view["proc"]
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    with open(view["recording"], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    assert {t: name for t, (_, name) in TOPICS.items()} == topics
    assert all(counts.get(t, 0) > 0 for t in TOPICS), counts


@pytest.mark.parametrize("args, words", [
    (("--connect", "tcp/127.0.0.1:1"), "cannot reach a beltarmd at tcp/127.0.0.1:1"),
    (("--connect", "udp/127.0.0.1:7447"), "udp/127.0.0.1:7447"),
    (("--rate-hz", "0"), "--rate-hz"),
    (("--ros-distro", "noetic"), "--ros-distro"),
])
def test_bad_input_is_a_clear_error(args, words):
    r = subprocess.run([str(VENV_BIN / "beltarm"), "view", *args], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert words in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_an_existing_recording_is_not_overwritten(daemon, tmp_path):  # noqa: F811
    path = tmp_path / "old.mcap"
    path.write_bytes(b"keep")
    r = subprocess.run([str(VENV_BIN / "beltarm"), "view", "--connect", daemon.endpoint, "--port", "0",
                        "--record", str(path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "exists" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert path.read_bytes() == b"keep"
