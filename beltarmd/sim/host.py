"""The simulated arm as compiled hardware: the wires, the motors' firmware and the plant in ``simhost.c``.

:class:`SimHost` builds ``simhost.c`` with gcc on first use (``build/simhost/``, rebuilt when the source
changes, as the plant FMU is), loads it, and sets it up from the arm description: one wire per configured
bus (``unixcan``: an emulated wire whose socket the daemon's ``UnixCanBus`` nodes connect to; ``socketcan``:
a raw socket on the interface, vcan0 in the HIL guest), one firmware model per motor, and the plant FMU,
instantiated here through fmpy and stepped by the C thread through its FMI 2.0 functions. From then on one
C thread serves everything (``simhost.c``'s header says how plant time advances); Python keeps the fault
injection (:meth:`set_faults`, the same fields as :class:`~beltarmd.sim.faults.Faults`), the counters and
the truth stream (one record per encoder sample, drained every ``TRUTH_DRAIN_S`` into ``truth_sink``).
"""
from __future__ import annotations

import ctypes
import errno
import hashlib
import logging
import os
import shutil
import subprocess
import threading
from pathlib import Path

import numpy as np

from ..description.firmware import FIRMWARE_LOOP_HZ, FIRMWARE_VARIANTS
from ..errors import BeltarmError
from ..io.can.motors import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED
from .faults import Faults
from .firmware import encoder_offsets
from .plant import FmuPlant, fmu_path_for
from .truth import N_VALUES, SCHEMA, truth_key

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("simhost.c")
BUILD_DIR = Path(__file__).resolve().parents[2] / "build" / "simhost"
CFLAGS = ["-Wall", "-Wextra", "-Werror", "-O2", "-shared", "-fPIC"]
IDLE_HORIZON_S = 0.002        # with the bus idle the plant follows the clock this far behind it
GRID_MAX_S = 0.001            # the plant's integration grid at most (at a slower control rate too: a frame then
                              # never waits for more than a few ms of plant to be integrated before its reply)
TRUTH_DRAIN_S = 0.01          # the truth records are handed to the sink in batches this often
TRUTH_BATCH = 4096
COUNTERS = ("frames", "commands", "special", "replies", "dropped", "delayed", "corrupted", "out_of_range",
            "unknown_id", "silenced", "bus_off_discarded", "ignored", "late_commands", "segments", "idle_steps",
            "truth_lost", "timeouts", "busy_ns", "wakeups")
WIRE_STATS = ("frames", "error_frames", "busy_s", "max_wait_s", "late_deliveries", "max_late_s", "nodes_refused",
              "pending_lost")


class MotorConfig(ctypes.Structure):
    _fields_ = [("wire", ctypes.c_int), ("can_id", ctypes.c_int),
                *[(name, ctypes.c_double * 2) for name in ("p_range", "v_range", "kp_range", "kd_range", "t_range")],
                ("reply_bytes", ctypes.c_int), ("peak_current", ctypes.c_int), ("timeout_s", ctypes.c_double),
                ("gear_ratio", ctypes.c_double), ("has_offset", ctypes.c_int), ("offset", ctypes.c_double),
                ("wiring", ctypes.c_int), ("torque_limit", ctypes.c_double)]


class FaultsRecord(ctypes.Structure):
    _fields_ = [("drop_fraction", ctypes.c_double), ("delay_s", ctypes.c_double), ("corrupt_fraction", ctypes.c_double),
                ("out_of_range_fraction", ctypes.c_double), ("unknown_id_fraction", ctypes.c_double),
                ("silent_motors", ctypes.c_uint32), ("bus_off", ctypes.c_uint32), ("blocked_joint", ctypes.c_int),
                ("seed", ctypes.c_uint64)]


def library_path() -> Path:
    """The built library (gcc, on first use; rebuilt when ``simhost.c`` or the flags change)."""
    digest = hashlib.sha256(SOURCE.read_bytes() + " ".join(CFLAGS).encode()).hexdigest()[:12]
    path = BUILD_DIR / f"libbeltarm-simhost-{digest}.so"
    if path.exists():
        return path
    if shutil.which("gcc") is None:
        raise BeltarmError("gcc is needed to build the simulated arm (beltarmd/sim/simhost.c) but is not on PATH")
    BUILD_DIR.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    result = subprocess.run(["gcc", *CFLAGS, "-o", str(tmp), str(SOURCE), "-lm", "-lpthread"],
                            capture_output=True, text=True)
    if result.returncode != 0:
        raise BeltarmError(f"gcc failed building the simulated arm:\n{result.stderr.strip()}")
    os.replace(tmp, path)
    return path


_lib = None


def library():
    global _lib
    if _lib is None:
        lib = ctypes.CDLL(str(library_path()))
        P, D, I, U32 = ctypes.c_void_p, ctypes.c_double, ctypes.c_int, ctypes.c_uint32
        lib.sh_new.restype = P
        lib.sh_new.argtypes = [D, D, D, U32, D, D, I, U32, U32]
        lib.sh_error.restype = ctypes.c_char_p
        lib.sh_error.argtypes = [P]
        lib.sh_add_wire.argtypes = [P, I, ctypes.c_char_p, I, D]
        lib.sh_add_motor.argtypes = [P, ctypes.POINTER(MotorConfig)]
        lib.sh_set_plant.argtypes = [P, P, P, P, P, P] + [ctypes.POINTER(ctypes.c_uint)] * 3
        lib.sh_start.argtypes = [P]
        lib.sh_set_faults.argtypes = [P, ctypes.POINTER(FaultsRecord)]
        lib.sh_counters.argtypes = [P, ctypes.POINTER(ctypes.c_uint64), ctypes.POINTER(D), ctypes.POINTER(D)]
        lib.sh_reply_waits.argtypes = [P, ctypes.POINTER(ctypes.c_uint64)]
        lib.sh_wire_nodes.argtypes = [P, I]
        lib.sh_read_truth.argtypes = [P, ctypes.POINTER(D), I]
        lib.sh_stop.argtypes = [P]
        lib.sh_free.argtypes = [P]
        lib.sh_frame_bits.argtypes = [U32, I, I, ctypes.c_char_p]
        lib.sh_set_clock.argtypes = [P, D]
        lib.sh_sync.argtypes = [P, D]
        _lib = lib
    return _lib


class HostedWires:
    """Wires only, no motors: the compiled wire for nodes of other processes (``unixcan.Wire`` uses it).

    ``HostedWires([(socket_path, bitrate, adapter_latency_s), ...]).start()``; :meth:`stats` per wire."""

    def __init__(self, wires, *, grid_s: float = 0.001):
        self._lib = lib = library()
        self._h = lib.sh_new(grid_s, IDLE_HORIZON_S, 1.0 / FIRMWARE_LOOP_HZ, 0, 25.0, 24.0, 0, CAN_ERR_BUSOFF,
                             CAN_ERR_RESTARTED)
        if not self._h:
            raise BeltarmError("the simulated arm's host could not be created (out of memory?)")
        self.n_wires = 0
        try:
            for spec in wires:
                self.add_wire(*spec)
        except BaseException:
            self.close()
            raise

    def add_wire(self, path: str, bitrate: int, latency_s: float = 0.0, kind: int = 0) -> int:
        index = self._lib.sh_add_wire(self._h, kind, str(path).encode(), int(bitrate), float(latency_s))
        if index < 0:
            raise OSError(self._lib.sh_error(self._h).decode(errors="replace"))
        self.n_wires += 1
        return index

    def start(self):
        if self._lib.sh_start(self._h) != 0:
            raise BeltarmError("the simulated arm's thread could not start")
        return self

    def set_clock(self, t_s: float, timeout_s: float = 5.0) -> None:
        """Lock-step: the host's clock is ``t_s`` from now on (CLOCK_MONOTONIC seconds); returns once the host
        has read every frame sent before the call and done everything due up to ``t_s``."""
        self._lib.sh_set_clock(self._h, float(t_s))
        if self._lib.sh_sync(self._h, float(timeout_s)) != 0:
            raise BeltarmError(f"the simulated arm did not catch up with the lock-step clock within {timeout_s:g} s")

    def _read(self):
        counters = (ctypes.c_uint64 * len(COUNTERS))()
        wires = (ctypes.c_double * (8 * 8))()
        plant = (ctypes.c_double * 4)()
        self._lib.sh_counters(self._h, counters, wires, plant)
        return counters, wires, plant

    def stats(self, wire: int = 0) -> dict:
        _, wires, _ = self._read()
        out = {name: wires[8 * wire + k] for k, name in enumerate(WIRE_STATS)}
        for name in ("frames", "error_frames", "late_deliveries", "nodes_refused", "pending_lost"):
            out[name] = int(out[name])
        return out

    def nodes(self, wire: int = 0) -> int:
        return self._lib.sh_wire_nodes(self._h, wire)

    def close(self) -> None:
        if self._h:
            self._lib.sh_free(self._h)
            self._h = None


class Wire:
    """One emulated wire alone, hosted in this process (no motors): for nodes that bring their own, e.g.
    the wire's own tests. ``Wire(channel, bitrate, runtime_dir=None, adapter_latency_s=0.0).start()``;
    :meth:`stop`; ``stats`` (frames, error_frames, busy_s, max_wait_s, late_deliveries, max_late_s,
    nodes_refused), ``nodes`` (nodes connected)."""

    def __init__(self, channel: str, bitrate: int, runtime_dir: str | None = None, adapter_latency_s: float = 0.0):
        from ..io.can.unixcan import socket_path
        if not (isinstance(bitrate, int) and 10_000 <= bitrate <= 8_000_000):
            raise ValueError(f"unixcan wire {channel}: bitrate {bitrate!r}: expected 10000..8000000 bit/s")
        if not 0.0 <= adapter_latency_s <= 0.1:
            raise ValueError(f"adapter latency {adapter_latency_s} s: expected 0..0.1 s")
        self.channel, self.bitrate, self.adapter_latency_s = channel, bitrate, float(adapter_latency_s)
        self.path = socket_path(channel, runtime_dir)
        self._host = None

    def start(self) -> "Wire":
        host = HostedWires([])
        try:
            host.add_wire(self.path, self.bitrate, self.adapter_latency_s)
        except OSError as exc:
            host.close()
            raise OSError(errno.EADDRINUSE if "EADDRINUSE" in str(exc) else errno.EIO,
                          f"channel {self.channel!r}: {exc}") from None
        self._host = host.start()
        return self

    def stop(self) -> None:
        if self._host is not None:
            self._host.close()
            self._host = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    @property
    def stats(self) -> dict:
        return self._host.stats(0)

    @property
    def nodes(self) -> int:
        return self._host.nodes(0)


class SimHost(HostedWires):
    """The simulated arm on the configured buses (module docstring).

    ``SimHost(config, fmu_path=None, interface=None, channels=None, rate_hz=None, initial_joint_angles=None,
    adapter_latency_s=0.0, faults=None, runtime_dir=None)``: ``interface`` overrides every bus's
    (``unixcan`` or ``socketcan``); ``channels`` (list in ``buses`` order, or dict name -> channel) the
    channels; ``rate_hz`` the grid the plant's integration is split on (default ``control.rate_hz``; at most
    ``GRID_MAX_S``).
    """

    def __init__(self, config, fmu_path=None, interface: str | None = None, channels=None, rate_hz: float | None = None,
                 initial_joint_angles=None, adapter_latency_s: float = 0.0, faults: Faults | None = None,
                 runtime_dir: str | None = None):
        from ..io.can.unixcan import INTERFACE, socket_path
        self.config = config
        self.rate_hz = float(rate_hz if rate_hz is not None else config.control.rate_hz)
        sim = config.sim
        self.faults = faults if faults is not None else Faults.from_config(config)
        self._lib = lib = library()
        self._h = lib.sh_new(1.0 / max(self.rate_hz, 1.0 / GRID_MAX_S), IDLE_HORIZON_S, 1.0 / FIRMWARE_LOOP_HZ, config.can.reply_can_id,
                             sim.temperature_C,
                             sim.supply_voltage_V, int(bool(sim.peak_current_torque)),
                             CAN_ERR_BUSOFF, CAN_ERR_RESTARTED)
        if not self._h:
            raise BeltarmError("the simulated arm's host could not be created (out of memory?)")
        self.n_wires = 0
        self.plant = None
        self.truth_sink = None                  # callable(bytes): a batch of truth records (publish_truth sets it)
        self._publisher = self._queryable = None
        self._drain_thread = None
        self._stopping = threading.Event()
        if isinstance(channels, (list, tuple)):
            channels = dict(zip(config.buses, channels))
        try:
            self.bus_names = list(config.buses)
            self.channel_info = {}
            for name, bus in config.buses.items():
                kind = interface or bus.interface
                channel = (channels or {}).get(name, bus.channel)
                if kind == INTERFACE:
                    self.add_wire(socket_path(channel, runtime_dir), bus.bitrate, adapter_latency_s, 0)
                    self.channel_info[name] = f"unixcan {channel}"
                elif kind == "socketcan":
                    self.add_wire(channel, bus.bitrate, 0.0, 1)
                    self.channel_info[name] = f"socketcan {channel}"
                else:
                    raise BeltarmError(f"bus {name!r}: the simulated arm runs on unixcan or socketcan, not {kind!r}")
            types, motors = config.motor_types, config.motors
            offsets = encoder_offsets(sim.encoder_offset_seed, len(motors))
            for i, m in enumerate(motors):
                t = types[m.type]
                c = MotorConfig(wire=self.bus_names.index(m.bus), can_id=m.can_id,
                                reply_bytes=FIRMWARE_VARIANTS[t.firmware].reply_bytes,
                                peak_current=int(FIRMWARE_VARIANTS[t.firmware].peak_current),
                                timeout_s=float(t.can_timeout_s), gear_ratio=float(t.encoder_gear_ratio),
                                has_offset=int(sim.encoder_offset_seed is not None), offset=float(offsets[i]),
                                wiring=-1 if i in sim.flipped_motors else 1,
                                torque_limit=float(m.torque_limit_Nm))
                for key in ("p_range", "v_range", "kp_range", "kd_range", "t_range"):
                    getattr(c, key)[:] = [float(v) for v in getattr(t, key)]
                if lib.sh_add_motor(self._h, ctypes.byref(c)) < 0:
                    raise BeltarmError(f"motor {m.name}: the simulated arm takes at most 16 motors")
            q0 = sim.initial_joint_angles_rad if initial_joint_angles is None else initial_joint_angles
            self.plant = plant = FmuPlant(fmu_path_for(config, fmu_path), q0)
            fmu = plant._plant.fmu
            address = lambda name: ctypes.cast(getattr(fmu.dll, name), ctypes.c_void_p).value  # noqa: E731
            self._vrs = (plant._in_vr, plant._out_vr, (ctypes.c_uint * 4)(*plant._blocked_refs))
            lib.sh_set_plant(self._h, fmu.component, address("fmi2SetReal"), address("fmi2GetReal"),
                             address("fmi2SetBoolean"), address("fmi2DoStep"), *self._vrs)
            self._push_faults()
        except BaseException:
            self.close()
            raise
        self._truth_buffer = np.zeros((TRUTH_BATCH, N_VALUES))
        self._last_record = np.zeros(N_VALUES)
        self._last_record[1:5] = q0
        self._last_record[13:17] = self.plant.motor_angle
        self._last_record[26] = -1.0

    # ------------------------------------------------------------------ life cycle
    def start(self) -> "SimHost":
        """Start the host's thread (it inherits this thread's scheduling: ``beltarm sim --realtime-priority``)."""
        super().start()
        return self

    def stop(self) -> None:
        self._stopping.set()
        if self._drain_thread is not None:
            self._drain_thread.join(2.0)
            self._drain_thread = None
        for entity in (self._publisher, self._queryable):
            if entity is not None:
                try:
                    entity.undeclare()
                except Exception:  # the session may be closed already
                    pass
        self._publisher = self._queryable = self.truth_sink = None
        self.close()
        if self.plant is not None:
            self.plant.close()
            self.plant = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # ------------------------------------------------------------------ faults
    def _push_faults(self) -> None:
        f = self.faults
        record = FaultsRecord(drop_fraction=f.drop_fraction, delay_s=f.delay_s, corrupt_fraction=f.corrupt_fraction,
                              out_of_range_fraction=f.out_of_range_fraction, unknown_id_fraction=f.unknown_id_fraction,
                              silent_motors=sum(1 << i for i in f.silent_motors),
                              bus_off=sum(1 << self.bus_names.index(b) for b in f.bus_off if b in self.bus_names),
                              blocked_joint=-1 if f.blocked_joint is None else f.blocked_joint, seed=f.seed)
        self._lib.sh_set_faults(self._h, ctypes.byref(record))

    def set_faults(self, values: dict) -> dict:
        """Set fault fields (``{"silent_motors": [2]}``; ValueError/TypeError naming what is wrong); returns the
        faults now with ``counters``, what was injected so far."""
        if not isinstance(values, dict):
            raise ValueError("expected a JSON object of fault fields")
        if values:
            unknown = sorted(set([values["bus_off"]] if isinstance(values.get("bus_off"), str)
                                 else values.get("bus_off", ())) - set(self.bus_names))
            if unknown:
                raise ValueError(f"bus_off: unknown bus(es) {unknown}; buses are {self.bus_names}")
            self.faults.update(**values)
            self._push_faults()
        return {**self.faults.as_dict(), "counters": self.counters, "wire": self.wire_figures()}

    def wire_figures(self) -> dict:
        """Per wire its stats (``WIRE_STATS``), and the replies' start after the end of what they answer
        (wire time, us): count, p50, p99, max (1000: 1 ms or more)."""
        waits = self.reply_waits_us()
        total = int(waits.sum())
        cum = np.cumsum(waits)
        pct = (lambda q: int(np.searchsorted(cum, q * total)) if total else None)  # noqa: E731
        return {"wires": {name: self.stats(k) for k, name in enumerate(self.bus_names)},
                "reply_wait_us": {"replies": total, "p50": pct(0.5), "p99": pct(0.99),
                                  "max": int(np.flatnonzero(waits)[-1]) if total else None}}

    # ------------------------------------------------------------------ what it did
    @property
    def counters(self) -> dict:
        counters, _, _ = self._read()
        return {name: int(counters[k]) for k, name in enumerate(COUNTERS)}

    def plant_clock(self) -> dict:
        """``started`` (a command came), ``time`` (s, plant time), ``start_monotonic_s`` (the wire time of plant time 0)."""
        _, _, plant = self._read()
        return {"started": bool(plant[0]), "time": plant[1], "start_monotonic_s": plant[2]}

    def reply_waits_us(self) -> np.ndarray:
        """Histogram (1001 bins of 1 us, the last: 1 ms or more): each reply's start on the wire after the end
        of the frame it answers (wire time)."""
        out = (ctypes.c_uint64 * 1001)()
        self._lib.sh_reply_waits(self._h, out)
        return np.array(out, dtype=np.int64)

    def busy_s(self) -> float:
        return self.counters["busy_ns"] * 1e-9

    def read_truth(self) -> np.ndarray:
        """The truth records since the last read ((K, N_VALUES), :data:`beltarmd.sim.truth.FIELDS`)."""
        out, buf = [], self._truth_buffer
        while True:
            n = self._lib.sh_read_truth(self._h, buf.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), TRUTH_BATCH)
            out.append(buf[:n].copy())
            if n < TRUTH_BATCH:
                records = np.concatenate(out)
                if len(records):
                    self._last_record = records[-1].copy()
                return records

    def truth(self) -> dict:
        """The last truth record read (``read_truth``; the plant at its last sample), as ``sim.truth.decode_truth``
        gives it; before any: the plant's initial state."""
        from .truth import decode_truth
        return decode_truth(self._last_record.astype("<f8").tobytes())

    def _drain(self) -> None:
        while not self._stopping.wait(TRUTH_DRAIN_S):
            sink = self.truth_sink
            if sink is None:
                continue
            records = self.read_truth()
            if len(records):
                try:
                    sink(records.astype("<f8").tobytes())
                except Exception as exc:  # noqa: BLE001 - the session may be closing
                    log.debug("sim: truth not published: %s", exc)

    # ------------------------------------------------------------------ zenoh
    def publish_truth(self, session, key: str | None = None) -> str:
        """Publish the truth on zenoh (default ``beltarm/<arm_id>/sim/truth``; a payload is a batch of
        records, format in sim.truth). Returns the key."""
        import zenoh
        key = key or truth_key(self.config.arm_id)
        self._publisher = session.declare_publisher(
            key, encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(SCHEMA))
        self.read_truth()                        # what came before anyone listened
        self.truth_sink = self._publisher.put
        if self._drain_thread is None:           # normal scheduling: started after the host's thread
            self._drain_thread = threading.Thread(target=self._drain, name="beltarm-sim-truth", daemon=True)
            self._drain_thread.start()
        return key

    def serve_faults(self, session, key: str | None = None) -> str:
        from .faults import serve_faults
        self._queryable, key = serve_faults(session, key or f"beltarm/{self.config.arm_id}/sim/faults", self.set_faults)
        return key


__all__ = ["SimHost", "HostedWires", "Wire", "library_path"]
