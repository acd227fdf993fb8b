"""python-can interface ``unixcan``: a CAN bus shared by processes, with the wire emulated.

``can.Bus(interface="unixcan", channel="can0", bitrate=1000000)`` opens a node on the *wire* of channel
``can0``, which the simulated arm hosts (``beltarm sim``: one per configured bus, in compiled code,
:mod:`beltarmd.sim.host`; :class:`beltarmd.sim.host.Wire` hosts one alone). The
node speaks to the wire over an AF_UNIX SOCK_SEQPACKET socket, ``<runtime dir>/<channel>.sock``; the
runtime dir is ``$BELTARM_CAN_DIR`` when set (``beltarmd`` gives its simulator a private one, so daemons
never share a wire), else ``$XDG_RUNTIME_DIR/beltarm-can`` (or ``/tmp/beltarm-can-<uid>``), mode 0700.
The entry point ``can.interface: unixcan`` (pyproject.toml) makes python-can find it like any interface.

What the wire emulates (each figure in emulated wire time, CLOCK_MONOTONIC):

* **Serialisation at the bitrate.** A frame occupies the wire for its length in bits as
  :func:`~beltarmd.io.can.busload.stuffed_frame_bits` counts it (the frame of ``busload``, with the stuff
  bits this frame's content needs) divided by the bitrate; frames of one bus never overlap.
* **Arbitration by CAN id.** When the wire goes idle, of the frames waiting then (sent at or before that
  instant) the one with the lowest id goes next (a base frame before an extended one with the same base
  id); ties go to the earlier sender. A frame is decided only once the instant of its start has passed,
  so a later but higher-priority frame still wins, whatever the host's scheduling.
* **Delivery at the end of the frame** to every other node, stamped with that end (python-can's
  ``timestamp``, in ``time.time()`` terms), never before it (nodes *on* the wire get it as it starts,
  stamped with its end: see ``UnixCanBus(on_wire=...)``; the simulated motors, inside the host, act at
  the end).
* **Adapter latency** (``beltarm sim --adapter-latency-us``): what a USB adapter adds, each way, for the
  nodes (the daemon's), not for the motors on the bus itself.
* **Error frames** (``Message(is_error_frame=True)``, e.g. the socketcan classes ``CAN_ERR_BUSOFF`` /
  ``CAN_ERR_RESTARTED`` that the simulator's bus-off fault sends) reach every other node at once.
* **A wire whose host ended** (the simulator died): the nodes see what the arm's computer sees when the
  motors lose power: nothing answers. Sends still succeed (into the void), nothing arrives, and one
  error frame of class ``CAN_ERR_ACK`` (no acknowledgement) says so; the node's ``fileno()`` stays valid
  and never becomes readable.

A node whose bitrate differs from the wire's is refused when it opens (on a real bus it would only make
error frames); opening returns once the wire has the node, which hears every frame sent after that. Datagrams (little-endian, :data:`FRAME`): kind, flags, dlc, id, two float64 stamps, 8 data bytes;
node -> wire the first stamp is when it was sent; wire -> node the stamps are the frame's start and end
on the wire. A node's first datagram is a hello (kind ``H``: its bitrate, whether it is on the wire), which
the wire answers with ``W`` (welcome) or ``R`` (refused, with the reason).
"""
from __future__ import annotations

import errno
import logging
import os
import re
import select
import socket
import struct
import time

import can

from ..runtime import default_dir, private_dir
from .stamps import wall_minus_monotonic

log = logging.getLogger(__name__)

INTERFACE = "unixcan"
ENV_DIR = "BELTARM_CAN_DIR"
FRAME = struct.Struct("<cBBxIdd8s")          # kind, flags, dlc, can id, stamp 1, stamp 2, data
HELLO = struct.Struct("<cBxxIdd8s")          # kind "H", local (0/1), bitrate, 0, 0, padding
KIND_FRAME, KIND_HELLO, KIND_WELCOME, KIND_REFUSED = b"F", b"H", b"W", b"R"
WELCOME_TIMEOUT_S = 10.0
FLAG_EXTENDED, FLAG_REMOTE, FLAG_ERROR = 1, 2, 4
CAN_ERR_ACK = 0x00000020                     # socketcan error class: no acknowledgement on transmission
SOCKET_BUFFER = 1 << 16
_CHANNEL = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def runtime_dir(directory: str | None = None) -> str:
    """The directory of the wires' sockets (created 0700 if missing): ``directory``, else
    ``$BELTARM_CAN_DIR``, else ``$XDG_RUNTIME_DIR/beltarm-can``, else ``/tmp/beltarm-can-<uid>``.
    PermissionError unless it is a directory (not a symlink) owned by this user with no group or other
    permissions: another user's directory would join this bus to their wire (``beltarmd.io.runtime``)."""
    d = directory or os.environ.get(ENV_DIR) or default_dir("beltarm-can")
    return private_dir(d, "unixcan runtime dir",
                       f"remove it, or set {ENV_DIR} to a directory of your own (mode 0700)")


def socket_path(channel: str, directory: str | None = None) -> str:
    """The socket of ``channel``'s wire (a channel name is letters, digits, ``_.-``)."""
    if not isinstance(channel, str) or not _CHANNEL.match(channel):
        raise ValueError(f"unixcan channel {channel!r}: expected 1-64 letters, digits or _.-")
    path = os.path.join(runtime_dir(directory), channel + ".sock")
    if len(path.encode()) > 107:
        raise ValueError(f"unixcan socket path {path!r} is longer than AF_UNIX allows (107 bytes): "
                         f"set {ENV_DIR} to a shorter directory")
    return path


# ---------------------------------------------------------------------------------------------- a node
class UnixCanBus(can.BusABC):
    """A node on the wire of ``channel`` (see the module docstring).

    ``UnixCanBus(channel, bitrate=None, runtime_dir=None, on_wire=False, clock=None, **kwargs)``: ``bitrate``
    must match the wire's (None: whatever it is). ``on_wire``: a node *on* the bus (no adapter latency; it
    gets each frame as soon as the frame starts, stamped with its end, and what it sends is stamped no
    earlier than the end of the last frame it received, as firmware answers after a frame's end). ``clock`` (a callable returning CLOCK_MONOTONIC seconds): stamp what
    this node sends with it instead (a lock-step co-simulation's clock), and what it receives is stamped in
    that clock's seconds, not wall time. Raises
    :class:`can.CanInitializationError` when no wire serves
    ``channel``.
    """

    def __init__(self, channel: str, bitrate: int | None = None, runtime_dir: str | None = None,
                 on_wire: bool | None = None, clock=None, **kwargs):
        try:
            path = socket_path(channel, runtime_dir)
        except ValueError as exc:
            raise can.CanInitializationError(str(exc)) from None
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            sock.connect(path)
        except OSError as exc:
            sock.close()
            raise can.CanInitializationError(
                f"no unixcan wire on channel {channel!r} ({path}: {exc.strerror}); the wire is hosted by the "
                f"simulator (`beltarm sim`), or set {ENV_DIR} to its runtime dir") from None
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER)
        on_wire = bool(on_wire)
        try:
            sock.send(HELLO.pack(KIND_HELLO, int(on_wire), int(bitrate or 0), 0.0, 0.0, bytes(8)))
            sock.settimeout(WELCOME_TIMEOUT_S)
            answer = sock.recv(256)
            sock.settimeout(None)
        except OSError as exc:
            sock.close()
            raise can.CanInitializationError(f"unixcan channel {channel!r} ({path}): the wire did not answer "
                                             f"({exc})") from None
        if answer[:1] != KIND_WELCOME:
            sock.close()
            reason = answer[1:].decode(errors="replace") if answer[:1] == KIND_REFUSED else "closed"
            raise can.CanInitializationError(f"unixcan channel {channel!r}: refused by the wire: {reason}")
        self.on_wire = on_wire
        self._clock = clock              # () -> s: a lock-step co-simulation's clock for the send stamps
        # lock-step: frames received are stamped in the clock's own seconds (MotorBus(stamp_offset_s=0)),
        # exact, where wall-clock stamps would round to 0.24 us and differ from run to run
        self._wall_offset = 0.0 if clock is not None else None
        self._last_stamp = 0.0
        self._not_before = 0.0           # on_wire: the end of the last frame received (its sends' earliest stamp)
        self._sock = sock
        self._fd = sock.fileno()
        self._buffer = bytearray(FRAME.size)
        self._gone = False
        self._gone_reported = False
        self.path = path
        self.channel_info = f"unixcan {channel} ({path})"
        self.frames_dropped = 0          # sent after the wire's host ended
        super().__init__(channel=channel, **kwargs)
        self.channel = channel

    def fileno(self) -> int:
        return self._fd

    def _message(self, kind, flags, dlc, can_id, _, end, data) -> can.Message:
        """The python-can message of a frame's fields (``FRAME``), stamped at its end on the wall clock."""
        if end > self._not_before:
            self._not_before = end
        offset = self._wall_offset if self._wall_offset is not None else wall_minus_monotonic()
        return can.Message(timestamp=end + offset, arbitration_id=can_id,
                           is_extended_id=bool(flags & FLAG_EXTENDED), is_remote_frame=bool(flags & FLAG_REMOTE),
                           is_error_frame=bool(flags & FLAG_ERROR), dlc=dlc, data=data[:dlc], channel=self.channel)

    def _recv_internal(self, timeout):
        if self._gone:
            return self._gone_frame(), False
        try:
            n = self._sock.recv_into(self._buffer, FRAME.size, socket.MSG_DONTWAIT)
        except BlockingIOError:
            if timeout == 0:
                return None, False
            ready, _, _ = select.select([self._fd], [], [], timeout)
            if not ready:
                return None, False
            try:
                n = self._sock.recv_into(self._buffer, FRAME.size, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return None, False
            except OSError:
                n = 0
        except OSError:
            n = 0
        if n == 0:
            self._wire_gone()
            return self._gone_frame(), False
        return self._message(*FRAME.unpack_from(self._buffer)), False

    def _wire_gone(self) -> None:
        """The host ended: from now on this node is alone on a dead bus (module docstring)."""
        if self._gone:
            return
        self._gone = True
        log.warning("%s: the wire's host ended; nothing will answer on this bus", self.channel_info)
        r, w = os.pipe()               # the fd number stays valid for select() callers, never readable
        os.dup2(r, self._fd)
        os.close(r)
        self._keep_w = w

    def _gone_frame(self):
        if self._gone_reported:
            return None
        self._gone_reported = True
        return can.Message(timestamp=time.time(), arbitration_id=CAN_ERR_ACK, is_error_frame=True,
                           is_extended_id=False, dlc=8, data=bytes(8), channel=self.channel)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._gone:
            self.frames_dropped += 1
            return
        flags = ((FLAG_EXTENDED if msg.is_extended_id else 0) | (FLAG_REMOTE if msg.is_remote_frame else 0)
                 | (FLAG_ERROR if msg.is_error_frame else 0))
        if msg.dlc > 8:
            raise can.CanOperationError(f"{self.channel_info}: classic CAN carries at most 8 bytes, got {msg.dlc}")
        if self._clock is not None:      # lock-step: strictly increasing, so the wire keeps the send order
            now = max(self._clock(), self._last_stamp + 1e-9)
            self._last_stamp = now
        else:
            now = time.monotonic()
        stamp = now if now > self._not_before or not self.on_wire else self._not_before
        datagram = FRAME.pack(KIND_FRAME, flags, msg.dlc, msg.arbitration_id, stamp, 0.0, bytes(msg.data))
        try:
            if timeout == 0 or timeout is None:
                self._sock.send(datagram, socket.MSG_DONTWAIT)
            else:
                self._sock.settimeout(timeout)
                try:
                    self._sock.send(datagram)
                finally:
                    self._sock.setblocking(True)
        except (BlockingIOError, TimeoutError):
            raise can.CanOperationError(f"{self.channel_info}: transmit buffer full", error_code=errno.ENOBUFS) from None
        except OSError as exc:
            if exc.errno in (errno.EPIPE, errno.ECONNRESET, errno.ENOTCONN):
                self._wire_gone()
                self.frames_dropped += 1
                return
            raise can.CanOperationError(f"{self.channel_info}: {exc.strerror}", error_code=exc.errno) from None

    def shutdown(self) -> None:
        super().shutdown()
        try:
            self._sock.close()
        except OSError:
            pass
        w = getattr(self, "_keep_w", None)
        if w is not None:
            os.close(w)
            self._keep_w = None

    @staticmethod
    def _detect_available_configs():
        d = os.environ.get(ENV_DIR)
        if not d or not os.path.isdir(d):
            return []
        return [{"interface": INTERFACE, "channel": name[:-5]} for name in sorted(os.listdir(d))
                if name.endswith(".sock")]


__all__ = ["UnixCanBus", "runtime_dir", "socket_path", "INTERFACE", "ENV_DIR", "CAN_ERR_ACK"]
