"""``/joint_states`` for ROS 2 over rmw_zenoh: ``sensor_msgs/msg/JointState`` in CDR on rmw_zenoh's key,
with the liveliness tokens and the attachment its subscribers need, on a zenoh session of its own.

The formats are rmw_zenoh's (``rmw_zenoh_cpp``, docs/design.md of ros2/rmw_zenoh, as in its Jazzy,
Kilted and Rolling releases):

- data key ``<domain>/<topic>/<type>/<type hash>``, here
  ``0/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_a13ee3…`` (Humble has no type hashes:
  ``TypeHashNotSupported``);
- liveliness tokens ``@ros2_lv/<domain>/<zenoh id>/<node id>/<node id>/NN/<enclave>/<namespace>/<node>``
  for the node and ``@ros2_lv/<domain>/<zenoh id>/<node id>/<entity id>/MP/<enclave>/<namespace>/<node>/
  <topic>/<type>/<type hash>/<qos>`` for its publisher, each ``/`` inside a name replaced by ``%``
  (an unset enclave or namespace is ``%``); the QoS chunk lists only what differs from rmw_zenoh's
  defaults (reliable, volatile, keep last 42): ``::,10:,:,:,,`` is keep-last 10;
- every sample's attachment, 33 bytes: sequence number (int64 LE, from 1), source timestamp (int64 LE,
  ns since the UNIX epoch), the GID's length (1 byte, 16) and the publisher's GID (16 bytes). Samples
  without it are dropped by rmw_zenoh's subscribers. The GID here is a 16-byte BLAKE2b digest of the
  publisher's token key (rmw_zenoh uses XXH3-128 of the same key): stable for a publisher, unique
  between publishers, and only ever compared for equality by ROS tools.

The CDR is XCDR1 little endian (encapsulation ``00 01 00 00``), alignment counted from after the
encapsulation header, as Fast-CDR writes it.
"""
from __future__ import annotations

import hashlib
import struct
import time

import zenoh

from ..errors import ConfigError
from ..io.zenoh_interface import open_session, session_config

JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
JOINT_STATE_DDS_TYPE = "sensor_msgs::msg::dds_::JointState_"
TYPE_HASH_NOT_SUPPORTED = "TypeHashNotSupported"
# REP-2016 type hash of sensor_msgs/msg/JointState (the same from Jazzy on: the message did not change)
JOINT_STATE_RIHS01 = "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
DISTRO_TYPE_HASH = {"humble": TYPE_HASH_NOT_SUPPORTED, "jazzy": JOINT_STATE_RIHS01, "kilted": JOINT_STATE_RIHS01,
                    "lyrical": JOINT_STATE_RIHS01, "rolling": JOINT_STATE_RIHS01}
DEFAULT_DISTRO = "jazzy"
ADMIN_SPACE = "@ros2_lv"
NODE_NAME = "beltarm_viewer"
TOPIC = "/joint_states"
QOS_KEEP_LAST_10 = "::,10:,:,:,,"      # reliable, volatile, keep last 10, no deadline/lifespan, automatic
CDR_LE_HEADER = b"\x00\x01\x00\x00"
GID_SIZE = 16
ATTACHMENT = struct.Struct("<qqB16s")   # sequence_number, source_timestamp, GID length, GID


def type_hash(distro: str) -> str:
    try:
        return DISTRO_TYPE_HASH[distro]
    except KeyError:
        raise ConfigError(f"--ros-distro {distro!r}: one of {', '.join(DISTRO_TYPE_HASH)}") from None


def mangle(name: str) -> str:
    """rmw_zenoh's mangled name: every ``/`` replaced by ``%``; an empty name is ``%``."""
    return name.replace("/", "%") if name else "%"


def data_key(domain: int, distro: str, topic: str = TOPIC) -> str:
    return f"{domain}/{topic.strip('/')}/{JOINT_STATE_DDS_TYPE}/{type_hash(distro)}"


def node_token(domain: int, zid: str, node: str = NODE_NAME, node_id: int = 0) -> str:
    return f"{ADMIN_SPACE}/{domain}/{zid}/{node_id}/{node_id}/NN/%/%/{node}"


def publisher_token(domain: int, zid: str, distro: str, topic: str = TOPIC, node: str = NODE_NAME,
                    node_id: int = 0, entity_id: int = 1) -> str:
    return (f"{ADMIN_SPACE}/{domain}/{zid}/{node_id}/{entity_id}/MP/%/%/{node}/{mangle(topic)}/"
            f"{JOINT_STATE_DDS_TYPE}/{type_hash(distro)}/{QOS_KEEP_LAST_10}")


def gid_of(token: str) -> bytes:
    return hashlib.blake2b(token.encode(), digest_size=GID_SIZE).digest()


def attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    return ATTACHMENT.pack(sequence_number, source_timestamp_ns, GID_SIZE, gid)


def _string(text: str) -> bytes:
    raw = text.encode() + b"\0"
    return struct.pack("<I", len(raw)) + raw


class JointStateEncoder:
    """``sensor_msgs/msg/JointState`` in CDR for fixed joint names (empty ``frame_id``)."""

    def __init__(self, names):
        self.n = len(names)
        body = bytearray(struct.pack("<iI", 0, 0)) + _string("")
        body += b"\0" * (-len(body) % 4) + struct.pack("<I", self.n)
        for name in names:
            body += b"\0" * (-len(body) % 4) + _string(name)
        self._names_end = bytes(body[8:])         # frame_id and names: the same every message
        self._layout = []                         # (padding before the count, padding before the doubles)
        size = len(body)
        for _ in range(3):                        # position, velocity, effort
            pad_count = -size % 4
            size += pad_count + 4
            pad_doubles = -size % 8 if self.n else 0
            size += pad_doubles + 8 * self.n
            self._layout.append((pad_count, pad_doubles))
        self._doubles = struct.Struct(f"<{self.n}d")

    def encode(self, stamp_ns: int, position, velocity, effort) -> bytes:
        out = bytearray(CDR_LE_HEADER)
        out += struct.pack("<iI", stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)
        out += self._names_end
        for (pad_count, pad_doubles), values in zip(self._layout, (position, velocity, effort)):
            out += b"\0" * pad_count + struct.pack("<I", self.n) + b"\0" * pad_doubles
            out += self._doubles.pack(*values)
        return bytes(out)


class Ros2JointStates:
    """A ROS 2 node ``beltarm_viewer`` with one publisher of ``/joint_states``, as rmw_zenoh declares them,
    on its own zenoh session (client mode, multicast scouting off) connected to ``connect`` (the zenoh
    router of the ROS 2 network)."""

    def __init__(self, connect: list[str], names, domain: int = 0, distro: str = DEFAULT_DISTRO,
                 tls_extra: dict | None = None):
        self.key = data_key(domain, distro)
        section = {"mode": "client", "listen": [], "connect": list(connect), "multicast_scouting": False}
        try:
            self.session = open_session(session_config(section, mode="client", listen=[], connect=list(connect),
                                                       extra=tls_extra), "beltarm view --ros2")
        except ConfigError as exc:
            detail = "" if "Unable to connect" in str(exc) else f": {exc}"
            raise ConfigError(f"--ros2: cannot reach a zenoh router at {', '.join(connect)}{detail}") from None
        zid = str(self.session.info.zid())
        self.node_token_key = node_token(domain, zid)
        self.publisher_token_key = publisher_token(domain, zid, distro)
        self.gid = gid_of(self.publisher_token_key)
        liveliness = self.session.liveliness()
        self._tokens = [liveliness.declare_token(self.node_token_key),
                        liveliness.declare_token(self.publisher_token_key)]
        self._publisher = self.session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.DROP)
        self._encoder = JointStateEncoder(names)
        self.sequence_number = 0
        self.published = 0

    def publish(self, stamp_ns: int, position, velocity, effort) -> None:
        """One JointState; ``stamp_ns`` (ns since the UNIX epoch) is its header stamp."""
        self.sequence_number += 1
        self._publisher.put(self._encoder.encode(stamp_ns, position, velocity, effort),
                            attachment=attachment(self.sequence_number, time.time_ns(), self.gid))
        self.published += 1

    def close(self) -> None:
        for token in self._tokens:
            token.undeclare()
        self._tokens = []
        self._publisher.undeclare()
        self.session.close()
