"""Simulated motors on the configured CAN buses, with the plant FMU as their physics.

Each simulated motor behaves like the MIT-protocol firmware (``beltarmd.sim.firmware``: the command
unpacked, the reply packed as bgkatz/motorcontrol packs it, wrapping out-of-range values, in the reply
length of its type's firmware; the CAN timeout; the encoder's power-up reading): it applies its impedance
law ``zeta = kp (p_des - mu_enc) + kd (v_des - mu_dot) + t_ff`` saturated at its ``torque_limit_Nm``,
and answers every frame with its quantised encoder state. "Enter motor mode" (FF..FC) enables it, "exit"
(FF..FD) disables it (no torque), "set zero" (FF..FE) makes the encoder read 0 at the present angle (an
offset; the plant is untouched).

How plant time advances (lock-step with the controller's ticks)
---------------------------------------------------------------
* Plant time starts with the first command; until then it stands still (the arm waits at
  ``initial_joint_angles``).
* A motor answers a command at once, with the state at the present plant time t_k (as a real motor
  answers within microseconds of the frame).
* When every reachable motor (not on a bus that is off) has received its command of the tick, the tick
  closes: the FMU steps to t_k + 1/rate_hz with each motor's command as the FMU's motor law inputs
  (kp, kd, p_des, v_des, t_ff), which it evaluates continuously with RK4 sub-steps short enough for the
  gains, as the firmware runs its law far faster than the bus. A reply's torque is that law on the
  state the reply reports. If a motor receives a second command before the tick closed (a
  command was lost), the tick closes first with the last command of the motors that missed theirs.
* Frames are handled in the order they were sent, across buses (by their receive timestamps), so a
  simulator that falls behind still closes tick k before it sees a command of tick k+1.
* So a controller that writes every command, then collects, sees exactly one period of transport
  delay, as on the hardware, and a lock-step co-simulation is deterministic: the replies of tick k
  depend only on the commands of ticks < k (and on the seeded fault draws), never on thread timing.
* When no command arrives for ``sim.free_run_after_s`` (the controller stopped or is disabled and
  silent), the plant runs on in real time with the motors' last commands, as real firmware holds its
  last setpoint; 0 turns this off (pure lock-step).

The same code serves in-process (python-can ``virtual``: the daemon and the simulator share one process
and the channel names of the config) and as a separate process on socketcan (``beltarm sim``). The
simulator runs in one thread; its work is about 90 us per tick of four motors on ``virtual`` (most of
it python-can's copy of each frame sent; ``tools/bench_can.py`` measures it), and the FMU step releases the
GIL (ctypes), so it overlaps the controller's own work.
"""
from __future__ import annotations

import logging
import random
import select
import threading
import time
from collections import deque

import can
import numpy as np

from ..io.can.mit import MitCodec, special_kind
from ..io.can.motors import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED, open_buses
from .faults import Faults
from .firmware import MotorFirmware, encoder_offsets, pack_reply
from .plant import FmuPlant, fmu_path_for
from .truth import N_VALUES, SCHEMA, truth_key

log = logging.getLogger(__name__)

IDLE_WAIT_S = 0.05          # longest a wait lasts (so stop() and fault changes are seen)
MULTI_BUS_POLL_S = 0.001    # without file descriptors (virtual), a wait on one bus lasts at most this


def _sent_at(entry) -> float:
    return entry[0]


class _SimLink:
    __slots__ = ("name", "bus", "fd", "motor_of_id", "indices", "unused_id")

    def __init__(self, name, bus, motor_of_id):
        self.name = name
        self.bus = bus
        self.motor_of_id = motor_of_id           # CAN id -> motor index
        self.indices = tuple(motor_of_id.values())
        self.unused_id = next(k for k in range(1, 256) if k not in motor_of_id)
        try:
            self.fd = bus.fileno()
        except (NotImplementedError, AttributeError, OSError):
            self.fd = -1


class SimulatedArm:
    """The four simulated motors and the plant (see the module docstring for how time advances).

    ``SimulatedArm(config, fmu_path=None, interface="virtual", channels=None, rate_hz=None,
    initial_joint_angles=None)``: ``interface`` None uses each bus's configured interface; ``channels``
    (a list in ``cfg["buses"]`` order, or a dict bus name -> channel) overrides the configured channels.
    Keyword-only: ``buses`` (name -> python-can Bus, used instead of opening any), ``plant`` (an object
    like :class:`~beltarmd.sim.plant.FmuPlant`), ``faults`` (a :class:`~beltarmd.sim.faults.Faults`;
    default: the config's ``sim.faults``).
    """

    def __init__(self, config, fmu_path=None, interface: str | None = "virtual", channels=None,
                 rate_hz: float | None = None, initial_joint_angles=None, *, buses=None, plant=None,
                 faults: Faults | None = None):
        self.config = config
        self.rate_hz = float(rate_hz if rate_hz is not None else config["control"]["rate_hz"])
        self.period = 1.0 / self.rate_hz
        sim = config["sim"]
        self.free_run_after_s = sim["free_run_after_s"]
        self.temperature_C = sim["temperature_C"]
        self.truth_decimation = sim["truth_decimation"]
        self.faults = faults if faults is not None else Faults.from_config(config)
        motors = config["motors"]
        self.n = len(motors)
        self.codecs = [MitCodec.from_config(config["motor_types"][m["type"]]) for m in motors]
        self.can_ids = [m["can_id"] for m in motors]
        self.torque_limits = [m["torque_limit_Nm"] for m in motors]
        self.reply_can_id = config["can"]["reply_can_id"]
        q0 = sim["initial_joint_angles_rad"] if initial_joint_angles is None else initial_joint_angles
        self.plant = plant if plant is not None else FmuPlant(fmu_path_for(config, fmu_path), q0)
        if isinstance(channels, (list, tuple)):
            channels = dict(zip(config["buses"], channels))
        self._owns_buses = buses is None
        try:
            if buses is None:
                buses = open_buses(config, channels, interface)
        except Exception:
            if plant is None:
                self.plant.close()
            raise
        missing = sorted({m["bus"] for m in motors} - set(buses))
        if missing:
            if plant is None:
                self.plant.close()
            raise ValueError(f"no Bus given for {missing}")
        self._links = [_SimLink(name, buses[name], {m["can_id"]: i for i, m in enumerate(motors)
                                                      if m["bus"] == name})
                       for name in config["buses"] if name in buses]
        self._link_of_motor = [None] * self.n
        for link in self._links:
            for i in link.indices:
                self._link_of_motor[i] = link
        self._selectable = all(link.fd >= 0 for link in self._links)
        # motor firmware state
        types = config["motor_types"]
        offsets = encoder_offsets(sim["encoder_offset_seed"], self.n)
        self.firmware = [MotorFirmware(types[m["type"]], self.codecs[i],
                                       None if sim["encoder_offset_seed"] is None else offsets[i],
                                       -1 if i in sim["flipped_motors"] else 1)
                         for i, m in enumerate(motors)]
        self.supply_voltage_V = sim["supply_voltage_V"]
        self.peak_current_torque = sim["peak_current_torque"]
        self._got_cmd = [False] * self.n
        self._applied = [0.0] * self.n           # Nm, the mean over the last tick (the truth reports it)
        self.substeps = 1                        # the plant's RK4 sub-steps in the last tick
        self._mu = self.plant.motor_angle.tolist()
        self._dmu = self.plant.motor_velocity.tolist()
        self._replies = [can.Message(arbitration_id=self.reply_can_id, is_extended_id=False,
                                     dlc=fw.reply_bytes, data=bytearray(fw.reply_bytes)) for fw in self.firmware]
        self._rng = random.Random(self.faults.seed)
        self._seed_seen = self.faults.seed
        self._corrupt_toggle = False
        self._delayed: deque = deque()
        self._bus_off_seen: frozenset = frozenset()
        self._blocked_seen = None
        # plant time
        self.steps = 0
        self.free_run_steps = 0
        self._started = False
        self._last_cmd = 0.0
        self._next_free = None
        # truth, published and read under a lock
        self._truth = np.zeros(N_VALUES)
        self._truth_lock = threading.Lock()
        self._publisher = None
        self._queryable = None
        self.truth_sink = None                   # callable(bytes): each truth record (publish_truth sets it)
        self._record_truth()
        self.counters = {k: 0 for k in ("frames", "commands", "special", "replies", "dropped", "delayed",
                                        "corrupted", "out_of_range", "unknown_id", "silenced", "bus_off_discarded",
                                        "ignored")}
        self.busy_s = 0.0                        # CPU s of this thread handling frames and stepping the plant
        self.error: BaseException | None = None
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._served = False                     # frames handed over by the wires' thread (start())
        self._lock = threading.Lock()            # served: the wires' thread and the timers' take turns
        self._wake = threading.Event()

    # ------------------------------------------------------------------ life cycle
    def start(self) -> "SimulatedArm":
        """Run the motors: on wires this process hosts (``unixcan``, ``beltarm sim``) the wires' own thread
        hands each frame to them as it starts (``UnixCanBus.serve``), as firmware answers from its CAN
        interrupt; a thread of their own reads the other buses, and runs the timers (free run, delayed
        replies, fault changes) in both cases."""
        if self._thread is None:
            self._stopping = False
            self._served = all(callable(getattr(link.bus, "serve", None)) and getattr(link.bus, "on_wire", False)
                               for link in self._links)
            if self._served:
                for link in self._links:
                    link.bus.serve(lambda msg, link=link: self._on_served(link, msg))
            self._thread = threading.Thread(target=self._run_timers if self._served else self._run,
                                            name="beltarm-sim", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread, close the buses it opened and the plant."""
        self._stopping = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        for entity in (self._publisher, self._queryable):
            if entity is not None:
                try:
                    entity.undeclare()
                except Exception:  # the session may be closed already
                    pass
        self._publisher = self._queryable = self.truth_sink = None
        if self._owns_buses:
            for link in self._links:
                link.bus.shutdown()
            self._owns_buses = False
        if self.plant is not None:
            self.plant.close()
            self.plant = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ------------------------------------------------------------------ truth
    def truth(self) -> dict:
        """The plant's true state now: joint_angle, joint_velocity, belt_torque, motor_angle,
        motor_velocity, motor_torque (arrays (4,)) and time (s, plant time)."""
        with self._truth_lock:
            t = self._truth.copy()
        return {"time": float(t[0]), "joint_angle": t[1:5], "joint_velocity": t[5:9], "belt_torque": t[9:13],
                "motor_angle": t[13:17], "motor_velocity": t[17:21], "motor_torque": t[21:25],
                "monotonic_s": float(t[25])}

    def publish_truth(self, session, key: str | None = None) -> str:
        """Publish the truth on zenoh (default key ``beltarm/<arm_id>/sim/truth``, format in sim.truth)
        every ``sim.truth_decimation`` plant steps. Returns the key."""
        import zenoh
        key = key or truth_key(self.config.arm_id)
        self._publisher = session.declare_publisher(
            key, encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(SCHEMA))
        self.truth_sink = self._publisher.put
        return key

    def set_faults(self, values: dict) -> dict:
        """Set fault fields (``{"silent_motors": [2]}``; ValueError/TypeError naming what is wrong); returns
        the faults now with ``counters``, what was injected so far."""
        if not isinstance(values, dict):
            raise ValueError("expected a JSON object of fault fields")
        if values:
            self.faults.update(**values)
            self._wake.set()            # served: the timers' thread applies them now (bus-off's error frame)
        return {**self.faults.as_dict(), "counters": dict(self.counters)}

    def serve_faults(self, session, key: str | None = None) -> str:
        """A zenoh queryable (default ``beltarm/<arm_id>/sim/faults``) that sets faults (``faults.serve_faults``)."""
        from .faults import serve_faults
        self._queryable, key = serve_faults(session, key or f"beltarm/{self.config.arm_id}/sim/faults", self.set_faults)
        return key

    def _record_truth(self) -> None:
        p, t = self.plant, self._truth
        with self._truth_lock:
            t[0] = p.time
            t[1:5] = p.joint_angle
            t[5:9] = p.joint_velocity
            t[9:13] = p.belt_torque
            t[13:17] = p.motor_angle
            t[17:21] = p.motor_velocity
            t[21:25] = self._applied
            t[25] = time.monotonic()
            t[26] = -1.0                          # every motor's encoder at once (no motor's own sample)
        if self.truth_sink is not None and self.steps % self.truth_decimation == 0:
            self.truth_sink(t.tobytes())

    # ------------------------------------------------------------------ the thread
    def _run(self) -> None:
        frames: list = []
        try:
            while not self._stopping:
                self._apply_fault_changes()
                for link in self._links:
                    recv = link.bus.recv
                    msg = recv(0.0)
                    while msg is not None:
                        frames.append((msg.timestamp, link, msg))
                        msg = recv(0.0)
                if frames:
                    busy_from = time.thread_time()
                    # in the order they were sent, across buses: tick k's commands before tick k+1's
                    if len(frames) > 1:
                        frames.sort(key=_sent_at)
                    for _, link, msg in frames:
                        self._on_frame(link, msg)
                    frames.clear()
                    self.busy_s += time.thread_time() - busy_from
                got = self._wait(self._housekeeping(time.monotonic()))
                if got is not None:
                    frames.append((got[1].timestamp, got[0], got[1]))
        except BaseException as exc:  # noqa: BLE001 - reported through .error and the log
            self.error = exc
            log.exception("simulated arm stopped")

    def _on_served(self, link: _SimLink, msg: can.Message) -> None:
        """A frame from the wire's thread, as it starts (served mode)."""
        if self._stopping:
            return
        busy_from = time.thread_time()
        with self._lock:
            try:
                self._on_frame(link, msg)
            except BaseException as exc:  # noqa: BLE001 - reported through .error and the log
                self.error = exc
                log.exception("simulated arm stopped")
                self._stopping = True
        self.busy_s += time.thread_time() - busy_from

    def _run_timers(self) -> None:
        """Served mode: the frames come by call; this thread runs the timers only."""
        try:
            while not self._stopping:
                with self._lock:
                    self._apply_fault_changes()
                    timeout = self._housekeeping(time.monotonic())
                self._wake.wait(min(timeout, IDLE_WAIT_S) if timeout > 0 else 1e-4)
                self._wake.clear()
        except BaseException as exc:  # noqa: BLE001 - reported through .error and the log
            self.error = exc
            log.exception("simulated arm stopped")

    def _housekeeping(self, now: float) -> float:
        """Send due delayed replies, step the plant in free run; returns how long to wait at most (s)."""
        timeout = IDLE_WAIT_S
        delayed = self._delayed
        while delayed and delayed[0][0] <= now:
            _, link, msg = delayed.popleft()
            self._send(link, msg)
        if delayed:
            timeout = min(timeout, delayed[0][0] - now)
        if self.free_run_after_s > 0 and self._started:
            idle = now - self._last_cmd
            if idle >= self.free_run_after_s:
                if self._next_free is None or now - self._next_free > 10 * self.period:
                    self._next_free = now   # (re)start, or fell too far behind: do not catch up
                while now >= self._next_free:
                    self._close_tick()
                    self.free_run_steps += 1
                    self._next_free += self.period
                timeout = min(timeout, self._next_free - now)
            else:
                self._next_free = None
                timeout = min(timeout, self.free_run_after_s - idle)
        return max(timeout, 0.0)

    def _wait(self, timeout: float):
        """Block until a frame may be waiting, at most ``timeout`` s; returns (link, frame) if one was read."""
        if timeout <= 0:
            return None
        if self._selectable:
            select.select([link.fd for link in self._links], [], [], timeout)
            return None
        faults_off = self.faults.bus_off
        live = [link for link in self._links if link.name not in faults_off]
        if not live:
            time.sleep(min(timeout, MULTI_BUS_POLL_S))
            return None
        # no file descriptors (virtual): block on the bus whose commands the tick still awaits
        link = next((lk for lk in live if any(not self._got_cmd[i] for i in lk.indices)), live[0])
        if len(self._links) > 1:
            timeout = min(timeout, MULTI_BUS_POLL_S)
        msg = link.bus.recv(timeout)
        return None if msg is None else (link, msg)

    # ------------------------------------------------------------------ one frame in
    def _on_frame(self, link: _SimLink, msg: can.Message) -> None:
        self.counters["frames"] += 1
        if link.name in self.faults.bus_off:
            self.counters["bus_off_discarded"] += 1
            return
        i = link.motor_of_id.get(msg.arbitration_id)
        if i is None or msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame or msg.dlc != 8:
            self.counters["ignored"] += 1
            return
        data = msg.data
        kind = special_kind(data) if data[0] == 0xFF else None
        if kind is not None:
            self.counters["special"] += 1
            self._reply(i, link)    # the firmware packs its reply before it looks at the frame
            self.firmware[i].special(kind, self._mu[i])
            return
        if self._got_cmd[i]:
            self._close_tick()      # a second command: the previous tick is over, with what it got
        self.counters["commands"] += 1
        self._reply(i, link)        # the firmware packs its reply before it unpacks the command
        self.firmware[i].command(data, self._law(i))
        self._got_cmd[i] = True
        self._started = True
        self._last_cmd = time.monotonic()
        off = self.faults.bus_off
        for j in range(self.n):
            if not self._got_cmd[j] and self._link_of_motor[j].name not in off:
                return
        self._close_tick()

    def _law(self, i: int) -> float:
        """The motor's impedance law on the present state, saturated at its torque limit (Nm)."""
        return self.firmware[i].torque(self._mu[i], self._dmu[i], self.torque_limits[i])

    def _close_tick(self) -> None:
        """Step the plant one period with each motor's last command as its law (the FMU evaluates it
        continuously, sub-stepping for the gains: the firmware's law runs far faster than the bus)."""
        law, plant = self.plant.law, self.plant
        for i, fw in enumerate(self.firmware):
            self._got_cmd[i] = False
            fw.law(law, i)          # about the encoder's reading: p_des in the plant's angle
        plant.step(self.period)
        self._mu = plant.motor_angle.tolist()
        self._dmu = plant.motor_velocity.tolist()
        self._applied = plant.motor_torque_applied.tolist()
        self.substeps = int(plant.substeps[0])
        for i, fw in enumerate(self.firmware):
            fw.advance(self.period)         # the CAN timeout counts plant time
            if self.peak_current_torque:
                fw.peak_torque = max(fw.peak_torque, fw.wiring * self._applied[i], self._law(i))
        self.steps += 1
        self._record_truth()

    # ------------------------------------------------------------------ one reply out
    def _reply(self, i: int, link: _SimLink) -> None:
        faults, counters, rng = self.faults, self.counters, self._rng
        if i in faults.silent_motors:
            counters["silenced"] += 1
            return
        if faults.drop_fraction and rng.random() < faults.drop_fraction:
            counters["dropped"] += 1
            return
        msg, fw = self._replies[i], self.firmware[i]
        torque = fw.peak_torque if self.peak_current_torque and fw.variant.peak_current else self._law(i)
        pack_reply(msg.data, self.can_ids[i], fw.reading(self._mu[i]), fw.velocity(self._dmu[i]), torque, self.codecs[i], fw.reply_bytes, self.supply_voltage_V, self.temperature_C, 0)
        if faults.out_of_range_fraction and rng.random() < faults.out_of_range_fraction:
            counters["out_of_range"] += 1
            msg.data[1] = msg.data[2] = 0xFF          # position at the top of its range: saturated
        if faults.unknown_id_fraction and rng.random() < faults.unknown_id_fraction:
            counters["unknown_id"] += 1
            msg.data[0] = link.unused_id
        if faults.corrupt_fraction and rng.random() < faults.corrupt_fraction:
            counters["corrupted"] += 1
            self._corrupt_toggle = not self._corrupt_toggle
            if self._corrupt_toggle:
                msg = can.Message(arbitration_id=self.reply_can_id, is_extended_id=False, dlc=3,
                                  data=bytes(msg.data[:3]))
            else:
                msg.data[1] ^= 0x80                   # half the position range: no motor jumps that far
        if faults.delay_s > 0:
            counters["delayed"] += 1
            self._delayed.append((time.monotonic() + faults.delay_s, link, can.Message(
                arbitration_id=msg.arbitration_id, is_extended_id=False, dlc=msg.dlc, data=bytes(msg.data))))
            if self._served:
                self._wake.set()                      # the timers' thread sends it when due
            return
        self._send(link, msg)

    def _send(self, link: _SimLink, msg: can.Message) -> None:
        if link.name in self.faults.bus_off:
            return
        try:
            link.bus.send(msg, timeout=0.0)
            self.counters["replies"] += 1
        except can.CanError as exc:
            log.debug("sim: reply on %s not sent: %s", link.name, exc)

    # ------------------------------------------------------------------ faults changed at run time
    def _apply_fault_changes(self) -> None:
        faults = self.faults
        off = frozenset(faults.bus_off)
        if off != self._bus_off_seen:
            for link in self._links:
                was, now = link.name in self._bus_off_seen, link.name in off
                if was != now:   # tell the other nodes, as their CAN controllers would
                    frame = can.Message(arbitration_id=CAN_ERR_BUSOFF if now else CAN_ERR_RESTARTED,
                                        is_error_frame=True, is_extended_id=False, dlc=8, data=bytes(8))
                    try:
                        link.bus.send(frame, timeout=0.0)
                    except (can.CanError, ValueError) as exc:
                        log.debug("sim: error frame on %s not sent: %s", link.name, exc)
            self._bus_off_seen = off
        if faults.blocked_joint != self._blocked_seen:
            self.plant.set_joint_blocked(faults.blocked_joint)
            self._blocked_seen = faults.blocked_joint
        if faults.seed != self._seed_seen:
            self._rng.seed(faults.seed)
            self._seed_seen = faults.seed
