"""python-can interface ``unixcan``: a CAN bus shared by processes, with the wire emulated.

``can.Bus(interface="unixcan", channel="can0", bitrate=1000000)`` opens a node on the *wire* of channel
``can0``: a :class:`Wire` that some process hosts (``beltarm sim`` does, one per configured bus). The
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
  ``timestamp``, in ``time.time()`` terms), never before it (nodes *on* the wire, the simulated motors,
  get it as it starts, stamped with its end: see ``UnixCanBus(on_wire=...)``).
* **Adapter latency** (``Wire(adapter_latency_s=...)``, ``beltarm sim --adapter-latency-us``): what a USB
  adapter adds, each way, for nodes in other processes (the daemon's), not for nodes in the wire's own
  process (the simulated motors, on the bus itself).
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
import heapq
import logging
import os
import re
import select
import socket
import stat
import struct
import tempfile
import threading
import time

import can

from .busload import frame_bits, stuffed_frame_bits
from .stamps import wall_minus_monotonic

log = logging.getLogger(__name__)

INTERFACE = "unixcan"
ENV_DIR = "BELTARM_CAN_DIR"
FRAME = struct.Struct("<cBBxIdd8s")          # kind, flags, dlc, can id, stamp 1, stamp 2, data
HELLO = struct.Struct("<cBxxIdd8s")          # kind "H", local (0/1), bitrate, 0, 0, padding
KIND_FRAME, KIND_HELLO, KIND_WELCOME, KIND_REFUSED = b"F", b"H", b"W", b"R"
KIND_SERVE = b"S"                            # node -> wire: from now on hand me frames by call (UnixCanBus.serve)
WELCOME_TIMEOUT_S = 10.0
FLAG_EXTENDED, FLAG_REMOTE, FLAG_ERROR = 1, 2, 4
CAN_ERR_ACK = 0x00000020                     # socketcan error class: no acknowledgement on transmission
ERROR_FRAME_BITS = 20                        # an error flag (6..12 bits) and its delimiter (8)
SOCKET_BUFFER = 1 << 16
SPIN_US_DEFAULT = 0.0                        # the wire thread sleeps until this long before its next instant, then
                                             # polls ($BELTARM_CAN_SPIN_US): off, since the simulator runs SCHED_FIFO
                                             # on the cores the link process shares, and a poll would starve it
_CHANNEL = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
_hosted: dict[str, "Wire"] = {}              # socket path -> the wire this process hosts
_serving: dict[int, "UnixCanBus"] = {}        # token -> a bus whose serve() the host thread has yet to register


def runtime_dir(directory: str | None = None) -> str:
    """The directory of the wires' sockets (created 0700 if missing): ``directory``, else
    ``$BELTARM_CAN_DIR``, else ``$XDG_RUNTIME_DIR/beltarm-can``, else ``/tmp/beltarm-can-<uid>``.
    PermissionError unless it is a directory (not a symlink) owned by this user with no group or other
    permissions: another user's directory would join this bus to their wire."""
    d = directory or os.environ.get(ENV_DIR)
    if not d:
        xdg = os.environ.get("XDG_RUNTIME_DIR")
        d = os.path.join(xdg, "beltarm-can") if xdg else os.path.join(tempfile.gettempdir(), f"beltarm-can-{os.getuid()}")
    parent = os.path.dirname(os.path.abspath(d))
    if not os.path.isdir(parent):
        os.makedirs(parent, mode=0o700, exist_ok=True)
    try:
        os.mkdir(d, 0o700)
    except FileExistsError:
        pass
    st = os.lstat(d)
    fix = f"remove it, or set {ENV_DIR} to a directory of your own (mode 0700)"
    if not stat.S_ISDIR(st.st_mode):
        raise PermissionError(f"unixcan runtime dir {d!r} is not a directory (a symlink?): refused; {fix}")
    if st.st_uid != os.geteuid():
        raise PermissionError(f"unixcan runtime dir {d!r} belongs to uid {st.st_uid}, not to this user "
                              f"({os.geteuid()}): refused; {fix}")
    if st.st_mode & 0o077:
        raise PermissionError(f"unixcan runtime dir {d!r} has mode {stat.S_IMODE(st.st_mode):04o}: group or "
                              f"others could reach its sockets; refused (chmod 700 it)")
    return d


def socket_path(channel: str, directory: str | None = None) -> str:
    """The socket of ``channel``'s wire (a channel name is letters, digits, ``_.-``)."""
    if not isinstance(channel, str) or not _CHANNEL.match(channel):
        raise ValueError(f"unixcan channel {channel!r}: expected 1-64 letters, digits or _.-")
    path = os.path.join(runtime_dir(directory), channel + ".sock")
    if len(path.encode()) > 107:
        raise ValueError(f"unixcan socket path {path!r} is longer than AF_UNIX allows (107 bytes): "
                         f"set {ENV_DIR} to a shorter directory")
    return path


def _priority(can_id: int, extended: bool) -> tuple:
    """Arbitration order (smaller wins): the 11 base bits first, a base frame before an extended one."""
    if extended:
        return (can_id >> 18, 1, can_id & 0x3FFFF)
    return (can_id, 0, 0)


def _bits(can_id: int, flags: int, dlc: int, data: bytes) -> int:
    if flags & FLAG_ERROR:
        return ERROR_FRAME_BITS
    if flags & (FLAG_EXTENDED | FLAG_REMOTE):
        return frame_bits(0 if flags & FLAG_REMOTE else dlc) + (20 if flags & FLAG_EXTENDED else 0)
    return stuffed_frame_bits(can_id, bytes(data[:dlc]))


# ---------------------------------------------------------------------------------------------- the wire
class _Node:
    __slots__ = ("sock", "local", "latency_s", "name", "bus")

    def __init__(self, sock, name):
        self.sock, self.name = sock, name
        self.local = None            # None until its hello
        self.latency_s = 0.0
        self.bus = None              # a UnixCanBus of this process that serves its frames by call (serve())


class Wire:
    """The wire of one channel: accepts nodes on its socket, serialises and arbitrates their frames
    (module docstring). ``Wire(channel, bitrate, runtime_dir=None, adapter_latency_s=0.0).start()``;
    :meth:`stop` closes it (the nodes then see a dead bus). Every wire of a process is served by one
    thread (``unixcan-wires``), which sleeps in ``select`` until the next frame or instant to act on.

    ``stats``: frames carried, error frames, ``busy_s`` (wire time occupied), ``max_wait_s`` (longest a
    frame waited for the wire), ``late_deliveries`` / ``max_late_s`` (deliveries to other processes that
    the host's scheduling made later than the frame's end by over 100 us, and the most).
    """

    def __init__(self, channel: str, bitrate: int, runtime_dir: str | None = None, adapter_latency_s: float = 0.0):
        if not (isinstance(bitrate, int) and 10_000 <= bitrate <= 8_000_000):
            raise ValueError(f"unixcan wire {channel}: bitrate {bitrate!r}: expected 10000..8000000 bit/s")
        if not 0.0 <= adapter_latency_s <= 0.1:
            raise ValueError(f"adapter latency {adapter_latency_s} s: expected 0..0.1 s")
        self.channel = channel
        self.bitrate = bitrate
        self.adapter_latency_s = float(adapter_latency_s)
        self.path = socket_path(channel, runtime_dir)
        self._listener: socket.socket | None = None
        self._nodes: list[_Node] = []
        self._pending: list = []      # [arrival, priority, seq, sender, can_id, flags, dlc, data]
        self._deliveries: list = []   # heap of (due, seq, node, datagram)
        self._free_at = 0.0           # the wire is busy until then
        self._seq = 0
        self._version = 0             # counts nodes accepted and dropped (the host's sockets to watch)
        self.stats = {"frames": 0, "error_frames": 0, "busy_s": 0.0, "max_wait_s": 0.0, "late_deliveries": 0,
                      "max_late_s": 0.0, "nodes_refused": 0}

    @property
    def error(self) -> BaseException | None:
        return _HOST.error

    def start(self) -> "Wire":
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            self._bind(listener)
        except BaseException:
            listener.close()
            raise
        listener.listen(16)
        listener.setblocking(False)
        self._listener = listener
        _hosted[self.path] = self
        _HOST.add(self)
        return self

    def _bind(self, listener: socket.socket) -> None:
        try:
            listener.bind(self.path)
            return
        except OSError as exc:
            if exc.errno != errno.EADDRINUSE:
                raise
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            probe.connect(self.path)
        except OSError:               # a stale socket file: nobody listens
            os.unlink(self.path)
            listener.bind(self.path)
            return
        finally:
            probe.close()
        raise OSError(errno.EADDRINUSE, f"channel {self.channel!r} has a wire already ({self.path})")

    def stop(self) -> None:
        _HOST.remove(self)
        if _hosted.get(self.path) is self:
            del _hosted[self.path]
        for node in self._nodes:
            node.sock.close()
        self._nodes = []
        if self._listener is not None:
            self._listener.close()
            self._listener = None
            try:
                os.unlink(self.path)
            except FileNotFoundError:
                pass

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    @property
    def nodes(self) -> int:
        return sum(1 for n in self._nodes if n.local is not None)

    # ------------------------------------------------------------------ run by the host thread
    def _next_event(self):
        t = None
        if self._deliveries:
            t = self._deliveries[0][0]
        if self._pending:
            start = max(self._free_at, min(p[0] for p in self._pending))
            t = start if t is None else min(t, start)
        return t

    def _accept(self) -> None:
        try:
            sock, _ = self._listener.accept()
        except BlockingIOError:
            return
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER)
        sock.setblocking(False)
        self._nodes.append(_Node(sock, f"node{len(self._nodes)}"))
        self._version += 1

    def _drop(self, node: _Node) -> None:
        self._version += 1
        node.sock.close()
        if node in self._nodes:
            self._nodes.remove(node)
        self._pending = [p for p in self._pending if p[3] is not node]
        self._deliveries = [d for d in self._deliveries if d[2] is not node]
        heapq.heapify(self._deliveries)

    def _read(self, node: _Node) -> None:
        while True:
            try:
                data = node.sock.recv(FRAME.size)
            except BlockingIOError:
                return
            except OSError:
                data = b""
            if len(data) != FRAME.size:
                self._drop(node)
                return
            kind, flags, dlc, can_id, stamp, _, payload = FRAME.unpack(data)
            if kind == KIND_HELLO:
                _, local, bitrate = struct.unpack_from("<cBxxI", data)
                if bitrate and bitrate != self.bitrate:
                    self.stats["nodes_refused"] += 1
                    reason = f"bitrate {bitrate} differs from the wire's {self.bitrate}"
                    try:
                        node.sock.send(KIND_REFUSED + reason.encode()[:200])
                    except OSError:
                        pass
                    self._drop(node)
                    return
                node.local = bool(local)
                node.latency_s = 0.0 if node.local else self.adapter_latency_s
                try:                   # a node on the bus from now on: it may send (and hears what follows)
                    node.sock.send(HELLO.pack(KIND_WELCOME, 0, self.bitrate, 0.0, 0.0, bytes(8)))
                except OSError:
                    self._drop(node)
                    return
                continue
            if kind == KIND_SERVE and node.local:
                bus = _serving.pop(can_id, None)
                if bus is not None:
                    node.bus, bus._node, bus._wire = bus, node, self
                    bus._served.set()
                continue
            if kind != KIND_FRAME or node.local is None:
                self._drop(node)
                return
            self._enqueue(node, can_id, flags, dlc, stamp, payload)

    def _enqueue(self, node: _Node, can_id: int, flags: int, dlc: int, stamp: float, payload: bytes) -> None:
        """A frame of ``node``, sent at ``stamp``, to arbitrate (run by the host thread)."""
        arrival = stamp + node.latency_s
        self._seq += 1
        if flags & FLAG_ERROR:         # error frames are not arbitrated: everyone sees them at once
            self.stats["error_frames"] += 1
            end = max(arrival, time.monotonic())
            self._broadcast(node, FRAME.pack(KIND_FRAME, flags, dlc, can_id, end, end, payload), end, end)
            return
        self._pending.append([arrival, _priority(can_id, bool(flags & FLAG_EXTENDED)), self._seq, node,
                              can_id, flags, dlc, payload])

    def _arbitrate(self, now: float) -> None:
        """Decide every frame whose start is not in the future (module docstring)."""
        pending = self._pending
        while pending:
            start = max(self._free_at, min(p[0] for p in pending))
            if start > now:
                return
            winner = min((p for p in pending if p[0] <= start), key=_order)
            pending.remove(winner)
            arrival, _, _, sender, can_id, flags, dlc, payload = winner
            duration = _bits(can_id, flags, dlc, payload) / self.bitrate
            end = start + duration
            self._free_at = end
            st = self.stats
            st["frames"] += 1
            st["busy_s"] += duration
            if start - arrival > st["max_wait_s"]:
                st["max_wait_s"] = start - arrival
            self._broadcast(sender, FRAME.pack(KIND_FRAME, flags, dlc, can_id, start, end, payload), start, end)

    def _broadcast(self, sender: _Node, datagram: bytes, start: float, end: float) -> None:
        """To every other node: to those in this process (the simulated motors) at once, stamped with the
        frame's end (their replies are stamped no earlier: ``UnixCanBus``), to the others at the end."""
        for node in self._nodes:
            if node is not sender and node.local is not None:
                self._seq += 1
                if node.local:
                    heapq.heappush(self._deliveries, (start, self._seq, node, datagram))
                else:                  # stamped when its adapter hands it over, as socketcan stamps on receipt
                    due = end + node.latency_s
                    if node.latency_s:
                        datagram = datagram[:16] + struct.pack("<d", due) + datagram[24:]
                    heapq.heappush(self._deliveries, (due, self._seq, node, datagram))

    def _deliver(self, now: float, calls: list) -> None:
        """Send the due frames; those of nodes served by call go into ``calls`` (due, seq, bus, datagram)."""
        deliveries = self._deliveries
        while deliveries and deliveries[0][0] <= now:
            due, seq, node, datagram = heapq.heappop(deliveries)
            if node.bus is not None:
                calls.append((due, seq, node.bus, datagram))
                continue
            if not node.local:
                late = now - due
                if late > 1e-4:
                    self.stats["late_deliveries"] += 1
                if late > self.stats["max_late_s"]:
                    self.stats["max_late_s"] = late
            try:
                node.sock.send(datagram)
            except BlockingIOError:   # that node does not read: its receive queue is full, the frame lost
                pass
            except OSError:
                if node in self._nodes:
                    self._drop(node)


def _order(p):
    return (p[1], p[0], p[2])


class _WireHost:
    """The one thread that serves every :class:`Wire` of this process."""

    def __init__(self):
        self._lock = threading.Lock()
        self._wires: list[Wire] = []
        self._thread: threading.Thread | None = None
        self._wake_r = self._wake_w = None
        self.error: BaseException | None = None
        self.spin_s = float(os.environ.get("BELTARM_CAN_SPIN_US", SPIN_US_DEFAULT)) * 1e-6
        self.ident = None            # the thread's id (a served bus sends from it without a socket)

    def add(self, wire: Wire) -> None:
        with self._lock:
            self._wires = [*self._wires, wire]
            if self._thread is None:
                self._wake_r, self._wake_w = os.pipe()
                self.error = None
                self._thread = threading.Thread(target=self._run, name="unixcan-wires", daemon=True)
                self._thread.start()
            else:
                os.write(self._wake_w, b"x")

    def remove(self, wire: Wire) -> None:
        with self._lock:
            if wire not in self._wires:
                return
            self._wires = [w for w in self._wires if w is not wire]
            thread = self._thread
            os.write(self._wake_w, b"x")
            if self._wires:
                return
            self._thread = None
        thread.join(2.0)
        os.close(self._wake_r)
        os.close(self._wake_w)

    def _run(self) -> None:
        wake_r = self._wake_r
        self.ident = threading.get_ident()
        selected = fds = owner = None
        try:
            while True:
                wires = self._wires
                if not wires:
                    return
                key = (wires, sum(w._version for w in wires))
                if key != selected:    # the sockets to watch: rebuilt only when a node came or went
                    selected, fds, owner = key, [wake_r], {}
                    for w in wires:
                        fds.append(w._listener)
                        owner[w._listener] = (w, None)
                        for n in w._nodes:
                            fds.append(n.sock)
                            owner[n.sock] = (w, n)
                now = time.monotonic()
                t = None
                for w in wires:
                    e = w._next_event()
                    if e is not None and (t is None or e < t):
                        t = e
                timeout = None if t is None else t - now
                if timeout is not None and timeout < self.spin_s:
                    timeout = 0.0      # the last stretch polled: a wake-up from sleep can be 50-250 us late
                ready, _, _ = select.select(fds, [], [], None if timeout is None else max(0.0, timeout - self.spin_s))
                for s in ready:
                    if s == wake_r:
                        os.read(wake_r, 64)
                        continue
                    w, node = owner[s]
                    if w not in self._wires:
                        continue
                    if node is None:
                        w._accept()
                    elif node in w._nodes:
                        w._read(node)
                now = time.monotonic()
                calls = []
                for w in wires:
                    if w._listener is not None:
                        w._arbitrate(now)
                        w._deliver(now, calls)
                if calls:              # in the order the frames started, across wires
                    if len(calls) > 1:
                        calls.sort()
                    for _, _, bus, datagram in calls:
                        bus._call(datagram)
        except BaseException as exc:  # noqa: BLE001 - reported through Wire.error and the log
            self.error = exc
            log.exception("unixcan wires stopped")


_HOST = _WireHost()


# ---------------------------------------------------------------------------------------------- a node
class UnixCanBus(can.BusABC):
    """A node on the wire of ``channel`` (see the module docstring).

    ``UnixCanBus(channel, bitrate=None, runtime_dir=None, on_wire=None, **kwargs)``: ``bitrate`` must match
    the wire's (None: whatever it is). ``on_wire``: a node *on* the bus (a simulated motor: no adapter latency;
    it gets each frame as soon as the frame starts, stamped with its end, and what it sends is stamped no
    earlier than the end of the last frame it received, as firmware answers after a frame's end); default:
    whether this process hosts the wire. ``clock`` (a callable returning CLOCK_MONOTONIC seconds): stamp what
    this node sends with it instead (a lock-step co-simulation's clock). Raises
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
        on_wire = path in _hosted if on_wire is None else bool(on_wire)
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
        self._handler = None             # serve(): called with each frame by the wire's thread
        self._node = self._wire = None
        self._served = threading.Event()
        super().__init__(channel=channel, **kwargs)
        self.channel = channel

    def fileno(self) -> int:
        return self._fd

    def serve(self, handler) -> None:
        """Hand every frame to ``handler(msg)`` as the wire starts it, called by the wire's own thread, instead
        of queueing it for ``recv`` (only a node on a wire that this process hosts: the simulated motors).
        What ``handler`` sends goes onto the wire without a socket or a thread's wake-up between: a motor
        answers as firmware does, from the frame's interrupt. Raises CanOperationError otherwise."""
        if not self.on_wire or self.path not in _hosted:
            raise can.CanOperationError(f"{self.channel_info}: serve() needs a node on a wire of this process")
        self._handler = handler
        token = id(self) & 0x7FFFFFFF
        _serving[token] = self
        self._sock.send(FRAME.pack(KIND_SERVE, 0, 0, token, 0.0, 0.0, bytes(8)))
        if not self._served.wait(WELCOME_TIMEOUT_S):
            _serving.pop(token, None)
            raise can.CanOperationError(f"{self.channel_info}: the wire did not take serve()")

    def _message(self, kind, flags, dlc, can_id, _, end, data) -> can.Message:
        """The python-can message of a frame's fields (``FRAME``), stamped at its end on the wall clock."""
        if end > self._not_before:
            self._not_before = end
        return can.Message(timestamp=end + wall_minus_monotonic(), arbitration_id=can_id,
                           is_extended_id=bool(flags & FLAG_EXTENDED), is_remote_frame=bool(flags & FLAG_REMOTE),
                           is_error_frame=bool(flags & FLAG_ERROR), dlc=dlc, data=data[:dlc], channel=self.channel)

    def _call(self, datagram: bytes) -> None:
        """A frame for the handler (run by the wire's thread)."""
        msg = self._message(*FRAME.unpack(datagram))
        try:
            self._handler(msg)
        except Exception:  # noqa: BLE001 - a handler's bug must not stop the wires of the process
            log.exception("%s: the frame handler failed", self.channel_info)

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
        if self._node is not None and threading.get_ident() == _HOST.ident:   # from serve()'s handler
            self._wire._enqueue(self._node, msg.arbitration_id, flags, msg.dlc, stamp, bytes(msg.data).ljust(8, b"\0"))
            return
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


def host_wires(config, runtime_dir: str | None = None, adapter_latency_s: float = 0.0, channels=None) -> list[Wire]:
    """Start a :class:`Wire` for every ``unixcan`` bus of ``config`` (``channels``: bus name -> channel
    overrides); the wires, started (stop them with :meth:`Wire.stop`)."""
    wires = []
    try:
        for name, bus in config["buses"].items():
            if bus["interface"] == INTERFACE:
                channel = (channels or {}).get(name, bus["channel"])
                wires.append(Wire(channel, bus["bitrate"], runtime_dir, adapter_latency_s).start())
    except BaseException:
        for w in wires:
            w.stop()
        raise
    return wires


__all__ = ["UnixCanBus", "Wire", "host_wires", "runtime_dir", "socket_path", "INTERFACE", "ENV_DIR", "CAN_ERR_ACK"]
