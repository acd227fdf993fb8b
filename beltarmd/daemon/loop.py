"""The control loop: one tick per period on absolute deadlines, measured, on single-writer records.

Each tick (period T = 1 / ``control.rate_hz``, deadlines t_k = t_0 + k T on the loop's clock):

1. wait for t_k (:class:`RealTimeClock`: sleep until ``control.spin_us`` before it, spin on the clock the
   rest; :class:`LockStepClock`: at once, time jumps to t_k); jitter = wake-up time - t_k
2. read the replies to the commands sent at the end of tick k-1 (``Hardware.read``,
   :mod:`beltarmd.io.hardware`): what arrived while the loop waited
   for t_k, and those still missing until all motors answered or ``reply_timeout_s`` after the send, on
   the real-time clock at most 0.4 periods after t_k (lock-step: the whole timeout)
3. state in: the hardware's ``Measurement`` into the loop's :class:`~beltarmd.control.record.MotorState`
   (a missing reply extrapolated, the sampling skew taken out, the loop's flags), :meth:`FaultMonitor.check`
   (on that, and on the mode the law last commanded)
4. ``Controller.estimate(motors, timing, truth)``: the law's ``Estimate`` (the joint state); then the
   latched fault, the requests queued from other threads and the safe-stop sequence, each handed to the
   ``GoalSupervisor`` (``_between_tick``); then ``Controller.control(estimate)``: the control law and its
   ``Command`` with the MIT command (compute time = state in -> commands ready), its events to
   ``GoalSupervisor.after_control`` (the goal and its id are the supervisor's)
5. send the MIT command (``Hardware.write``: all motors encoded in one pass from the Command's
   MIT block as soon as it is ready; ``Hardware.flush`` at the fixed send phase t_k +
   ``control.send_phase_us``, or at once when the compute ended later; each command draws a reply,
   answered during the wait for t_k+1), or enable/disable the motors when the controller's wish
   (FLAG_ENABLE) changed
6. timings into the loop's :class:`~beltarmd.control.record.Timing` (the tick's stamp, number and time
   are written at its start); every ``zenoh.state_decimation`` ticks the state message assembled from the
   four records (:class:`~beltarmd.control.record.StateMessage`: a block copy each, the supervisor's goal
   id) and its bytes published; WATCHDOG=1 at the systemd watchdog's pace

Each record has one writer: the hardware its Measurement, the loop its MotorState and Timing, the law its
Estimate and Command. The lock-step rig's truth (``truth``) goes to the law as an input of its own.

The motors of one bus are commanded one after another, so each samples its encoder, and starts acting on
its command, at its own instant (at 1 Mbit/s the second motor of a bus some 230 us after the first). The
loop estimates each motor's skew, its reply's stamp against the mean of the tick's stamps (smoothed by
``SKEW_SMOOTHING``), takes each measured angle to the tick's mean sampling instant (``mu - mu_dot skew``)
(``mu_dot`` likewise, along its change over the last tick) and sends each motor the feed-forward torque
it will have when that motor acts (``t_ff`` moved on along its change since the last tick by ``skew /
T``; the impedance terms act about the motor's own measured state), so that the controller sees and
commands the four motors as if at one instant.

So the tick's time is its compute, and the wire's serial time (about 0.5 ms for two commands and two
replies per bus at 1 Mbit/s) and the motors' answers overlap the wait, not the tick. A command computed
in tick k acts from its send in tick k; its reply reports the state then, read in tick k+1: one period
of transport delay, with the replies given the rest of the period.

A tick that ends after t_{k+1} is an overrun: the loop skips the missed deadlines (it never bunches
ticks) and counts them. The controller's own clock counts periods, missed ones too: the arm moved on
through a missed deadline (each motor holding its last command), and so does the reference (the belt
observer predicts across the missed ticks, ``control.tracking``). Where permitted the loop thread
runs SCHED_FIFO, pinned, memory locked (``beltarmd.daemon.realtime``); the garbage collector is frozen and
disabled while it runs. ``beltarm cosim`` runs this same loop with a :class:`LockStepClock`.
"""
from __future__ import annotations

import enum
import gc
import logging
import sys
import threading
import time
from collections import deque

import numpy as np

from ..control.supervisor import GoalSupervisor
from ..control.operating_modes import Mode
from ..control.record import FLAG_ENABLE, FLAG_MOTORS_ON, FLAG_REPLY_MISSING, Command, MotorState, StateMessage, Timing
from ..io.hardware import Hardware
from .faults import FaultMonitor
from .realtime import LatencyHistogram, RealTimeClock, configure_realtime

log = logging.getLogger("beltarmd")

GIL_SWITCH_SHARE = 0.05      # another thread holds the GIL at most this share of a period (50 us at 1 kHz):
                             # Python's default 5 ms would let a zenoh or simulator thread delay a tick
EXTRAPOLATE_TICKS = 3           # a missing reply: the motor's angle moved on by its velocity, this long at most
GC_SLACK_NS = 200_000           # collect garbage only with this much time left in the tick
NAN = float("nan")
WAIT_CAP_PERIODS = 0.4          # real time: a tick waits for late replies at most this part of its period
FAULT = int(Mode.FAULT)          # a module constant: an enum attribute lookup costs microseconds per tick
SKEW_SMOOTHING = 0.1            # the motors' sampling skew: each tick's measurement moves the estimate this much


READY_CHECK_TICKS = 10      # until every motor answers, the hardware's health is asked every this many ticks


class LoopStats:
    def __init__(self, rate_hz: float):
        self.rate_hz = rate_hz
        self.ticks = 0
        self.overruns = 0          # deadlines missed
        self.overrun_streak = 0
        self.jitter = LatencyHistogram()
        self.compute = LatencyHistogram()
        self.jitter_p99_us = 0.0   # refreshed once a second in the loop (for the state message)
        self.compute_p99_us = 0.0
        self.last_jitter_us = 0.0
        self.last_compute_us = 0.0
        self.gc_max_us = 0.0       # longest of the once-a-second young-generation collections
        self.tick_rate_hz = 0.0    # ticks executed per second, over the last second
        self.reply = LatencyHistogram()   # last reply of a tick after its commands were sent (us)
        self.spin_s = 0.0          # the loop's clock: time spent spinning before deadlines (refreshed 1/s)
        self._rate_ticks, self._rate_ns = 0, 0

    def summary(self) -> dict:
        """The ``loop`` block of ``status`` (percentiles computed now, in the caller's thread)."""
        ps = (50, 99, 99.9)
        (j50, j99, j999), (c50, c99, c999), (r50, r99, r999) = (h.percentiles(ps) for h in (
            self.jitter, self.compute, self.reply))
        return {"rate_hz": self.rate_hz, "tick_rate_hz": self.tick_rate_hz, "ticks": self.ticks,
                "overruns": self.overruns,
                "jitter_p50_us": j50, "jitter_p99_us": j99, "jitter_p999_us": j999, "jitter_max_us": self.jitter.max_us,
                "compute_p50_us": c50, "compute_p99_us": c99, "compute_p999_us": c999,
                "compute_max_us": self.compute.max_us, "gc_max_us": self.gc_max_us,
                "reply_p50_us": r50, "reply_p99_us": r99, "reply_p999_us": r999, "reply_max_us": self.reply.max_us,
                "spin_s": self.spin_s}


class StopPhase(enum.Enum):
    RUNNING = 0       # no stop asked
    DECELERATE = 1    # a jerk-limited stop of any motion
    HOLD = 2          # holding for ``stop_hold_s``
    DISABLE = 3       # motors off asked; done once they are


class SafeStop:
    """SIGTERM's sequence, one step per tick: :meth:`step` returns the request for the supervisor (or None)."""

    def __init__(self, hold_s: float):
        self.hold_s = hold_s
        self.phase = StopPhase.RUNNING
        self._t_s = 0.0

    def step(self, mode: Mode, now_s: float):
        if self.phase is StopPhase.RUNNING:
            self.phase = StopPhase.DECELERATE
            return "stop", {"shutdown": True, "reason": "daemon stopping"}
        if self.phase is StopPhase.DECELERATE and mode is not Mode.MOVING:
            self.phase, self._t_s = StopPhase.HOLD, now_s
        if self.phase is StopPhase.HOLD and (mode is not Mode.HOLD or now_s - self._t_s >= self.hold_s):
            self.phase = StopPhase.DISABLE
            if mode in (Mode.HOLD, Mode.MOVING, Mode.TRACKING):
                return "disable", {}
        return None

    def done(self, motors_on: bool) -> bool:
        """Stopped once the motors are off (a FAULT first finishes its damping)."""
        return self.phase is StopPhase.DISABLE and not motors_on


class Request:
    """A request from another thread, answered by the loop (or cancelled when it waited too long)."""

    __slots__ = ("name", "args", "reply", "done", "lock", "cancelled")

    def __init__(self, name, args):
        self.name, self.args = name, args
        self.reply = None
        self.done = threading.Event()
        self.lock = threading.Lock()
        self.cancelled = False


class ControlLoop:
    """Runs the control law of ``supervisor`` (its goals' requests between the law's estimate and control)
    against ``bus`` (the arm's :class:`~beltarmd.io.hardware.Hardware`: a MotorBus on
    CAN; nothing else of it is used) at ``rate_hz``; ``publish(bytes)`` gets the state message's bytes
    (:attr:`message`). ``clock``: :class:`RealTimeClock` (default, ``spin_us``) or :class:`LockStepClock`.

    Its records: :attr:`motors` and :attr:`timing` (the loop's), :attr:`estimate` and :attr:`command`
    (the law's), :attr:`message` (the last state message assembled)."""

    def __init__(self, supervisor: GoalSupervisor, bus: Hardware, rate_hz: float, reply_timeout_s: float = 5e-4,
                 publish=None, state_decimation: int = 1, notifier=None, stop_hold_s: float = 0.05,
                 truth=None, spin_us: float = 0.0, clock=None, send_phase_us: float = 0.0):
        """``truth(out) -> bool``: the simulator's true joint angles (rad) now, for run reports (optional;
        lock-step rigs: read every tick, as the commands go out, and given to the law's next estimate)."""
        self.supervisor = supervisor
        self.controller = supervisor.law
        self.truth = truth
        self.bus = bus
        self.clock = clock if clock is not None else RealTimeClock(spin_us)
        self.send_phase_ns = int(round(send_phase_us * 1e3))   # the commands go out this long after the deadline
        self._wait_cap_s = WAIT_CAP_PERIODS / rate_hz if isinstance(self.clock, RealTimeClock) else float("inf")
        self.period_ns = int(round(1e9 / rate_hz))
        self.reply_timeout_s = reply_timeout_s
        self.publish = publish
        self.decimation = state_decimation
        self.notifier = notifier
        self.stats = LoopStats(rate_hz)
        self.timing = Timing()                  # the loop's: stamp, tick, time, timings
        self.motors = MotorState()              # the loop's: the replies corrected, its flags
        self.estimate = self.controller.estimated   # the law's
        self.command = self.controller.command      # the law's
        self.message = StateMessage(self.timing, self.motors, self.estimate, self.command)
        self.faults = FaultMonitor(supervisor.safety, rate_hz, bus)
        self.safe_stop = SafeStop(stop_hold_s)
        self.requests: deque[Request] = deque()
        self._stop_requested = False    # a plain flag: set from signal handlers, which may interrupt each other
        self.realtime: dict = {}
        n = len(self.motors.motor_angle)
        self._expect = np.ones(n, dtype=bool)          # motors the read waits for (all but in FAULT)
        self._enable_ticks = supervisor.safety.enable_valid_reply_ticks
        # an enable waits this many ticks for valid replies before it is refused (safety.enable_wait_s)
        self._enable_wait_ticks = max(2 * self._enable_ticks, int(round(supervisor.safety.enable_wait_s * rate_hz)))
        self._enable_waited = 0                         # ticks an enable has waited for the motors
        self.motors_answering = False                  # every motor answered validly enable_valid_reply_ticks in a row
        self._mu_step = np.zeros(n)
        self._all_fresh = False                        # motors.motor_fresh is all ones
        self._sample_lag_s = np.zeros(n)              # each motor's usual sampling instant after the deadline of
        self._lag_primed = False                       # the tick that commanded it (s, smoothed)
        self._sample_shift_s = np.zeros(n)            # this tick's sampling instants after the usual mean (s)
        self._sample_skew_s = np.zeros(n)             # each motor's usual sampling instant after the mean (s)
        self._skew_now = np.zeros(n)
        self._sent_deadline_s = 0.0                    # the deadline of the tick whose commands went out last
        self._command_out = np.zeros((5, n))            # the MIT command as sent (skew applied)
        self._command_out_held = self._command_out[:4]
        self._velocity_last = np.zeros(n)
        self._command_last = np.zeros((5, n))
        self._command_last_valid = False
        self._sent_s = 0.0                             # time.monotonic() when the last commands went out
        self._sent_once = False
        self._reply_us = NAN
        self._truth_next = np.zeros(n)                 # the truth read as the last commands went out
        self._truth = np.zeros(n)                      # ... and this tick's, the law's input
        self._truth_read = False
        self._expect_some = False                      # the next read waits for self._expect only
        self._motors_on = False
        # WATCHDOG=1 every half of systemd's interval, by the clock (a tick that overran still counts)
        self.watchdog_every_ns = (int(notifier.watchdog_interval_s / 2 * 1e9)
                                  if notifier is not None and notifier.watchdog_interval_s else 0)
        self._next_watchdog_ns = 0
        self.stopped_cleanly = False
        self._fault_reason = None
        self._n_requests = 0
        self._t0_s = 0.0
        self._periods = 0              # periods since the first deadline (a missed deadline counts too)
        self._deadline = None
        self.tick_count = 0
        self.on_first_tick = None      # called once after the first tick (READY=1)
        self.on_motors_answering = None   # called once, the first tick every motor has answered (ready)
        self.on_goal_change = None     # called in the tick whose supervisor's goal record changed
        self._goal_seen = None

    # ------------------------------------------------------------------ other threads
    def post(self, name: str, args: dict | None = None, timeout_s: float = 1.0) -> dict:
        """Hand a request to the loop and wait for its answer (called from other threads)."""
        request = self.request(name, args)
        if request.done.wait(timeout_s):
            return request.reply
        with request.lock:
            if request.reply is not None:
                return request.reply
            request.cancelled = True
        return {"ok": False, "reason": f"the control loop did not answer within {timeout_s} s (not applied)"}

    def request(self, name: str, args: dict | None = None) -> Request:
        """Queue a request without waiting; it is answered in the next tick (``.done``, ``.reply``)."""
        request = Request(name, args or {})
        self.requests.append(request)
        return request

    def request_stop(self) -> None:
        """Safe stop: decelerate, hold, disable, then :meth:`run` returns. Signal-handler safe, also when a
        second signal's handler interrupts the first: one attribute store, no lock (a lock such as a
        ``threading.Event``'s, taken again by the nested handler in the same thread, is never released)."""
        self._stop_requested = True

    # ------------------------------------------------------------------ the loop
    def run(self, realtime: dict | None = None, max_ticks: int | None = None) -> None:
        """Tick until stopped (and safely stopped) or ``max_ticks``; ``realtime``: configure_realtime's kwargs."""
        if realtime is not None:
            self.realtime = configure_realtime(**realtime)
            log.info("loop thread: %s", self.realtime)
        gc.collect()
        gc.freeze()
        gc.disable()
        switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(switch_interval, GIL_SWITCH_SHARE * self.period_ns * 1e-9))
        try:
            while max_ticks is None or self.tick_count < max_ticks:
                if self.tick():
                    return
        finally:
            sys.setswitchinterval(switch_interval)
            gc.enable()
            gc.unfreeze()

    def tick(self) -> bool:
        """One tick at the next deadline (waits for it by the clock); True once safely stopped."""
        clock, period, stats, timing = self.clock, self.period_ns, self.stats, self.timing
        tick = self.tick_count
        if self._deadline is None:
            self._deadline = clock.now_ns() + period
            self._t0_s = self._deadline * 1e-9
            stats._rate_ns = self._deadline
        deadline = self._deadline
        wake = clock.wait_until(deadline)
        jitter_us = (wake - deadline) * 1e-3
        compute_us = self._tick(deadline, tick)
        done = clock.now_ns()
        reply_us = self._reply_us
        if reply_us == reply_us:                        # (nan: a reply missing, or a bus double without stamps)
            stats.reply.add(reply_us)
        stats.ticks += 1
        stats.jitter.add(jitter_us)
        stats.compute.add(compute_us)
        stats.last_jitter_us, stats.last_compute_us = jitter_us, compute_us
        timing.jitter_us[0] = jitter_us
        timing.compute_us[0] = compute_us
        timing.overruns[0] = stats.overruns
        if tick % self.decimation == 0:
            self.message.assemble(self.supervisor.goal_id)
            if self.publish is not None:
                self.publish(self.message.tobytes())
        if tick == 0 and self.on_first_tick is not None:
            self.on_first_tick()
        goal = self.supervisor.goal                 # immutable: a change is a new record
        if goal is not self._goal_seen:
            self._goal_seen = goal
            if self.on_goal_change is not None:
                self.on_goal_change()
        if not self.motors_answering and tick % READY_CHECK_TICKS == 0 and self._all_answering():
            self._answering()
        if self.watchdog_every_ns and done >= self._next_watchdog_ns:
            self.notifier.watchdog()
            self._next_watchdog_ns = done + self.watchdog_every_ns
        if done - stats._rate_ns >= 1_000_000_000:
            self._once_a_second(deadline, done)
        self.tick_count = tick + 1
        deadline += period
        self._periods += 1
        late = done - deadline
        if late > 0:                    # missed the next deadline: skip to the one after now
            missed = late // period + 1
            stats.overruns += missed
            stats.overrun_streak += 1
            deadline += missed * period
            self._periods += missed
        else:
            stats.overrun_streak = 0
        timing.overrun_streak[0] = stats.overrun_streak
        self._deadline = deadline
        # done once a tick has read the replies to the motors' exit (its message, published, says motors off)
        if self._stop_requested and self.safe_stop.done(bool(self.command.flags[0] & FLAG_ENABLE
                                                             or self.motors.flags[0] & FLAG_MOTORS_ON)):
            self.stopped_cleanly = True
            return True
        return False

    def _once_a_second(self, deadline: int, done: int) -> None:
        stats, timing = self.stats, self.timing
        stats.tick_rate_hz = (stats.ticks - stats._rate_ticks) * 1e9 / (done - stats._rate_ns)
        stats._rate_ticks, stats._rate_ns = stats.ticks, done
        stats.spin_s = self.clock.spun_ns * 1e-9
        stats.jitter_p99_us = stats.jitter.percentile(99, stats.jitter.work)
        stats.compute_p99_us = stats.compute.percentile(99, stats.compute.work)
        timing.jitter_p99_us[0], timing.compute_p99_us[0] = stats.jitter_p99_us, stats.compute_p99_us
        timing.tick_rate_hz[0] = stats.tick_rate_hz
        # The collector is off in the loop; once a second, with time to spare before the next deadline,
        # the young generations are collected here (cycles must not pile up for days).
        if deadline + self.period_ns - self.clock.now_ns() > GC_SLACK_NS:
            t_gc = time.monotonic_ns()
            gc.collect(1)
            stats.gc_max_us = max(stats.gc_max_us, (time.monotonic_ns() - t_gc) * 1e-3)

    def _tick(self, deadline_ns: int, tick: int) -> float:
        """Phases 2-5 of the module docstring; returns the compute time (us)."""
        c, bus, timing, motors, command = self.controller, self.bus, self.timing, self.motors, self.command
        now_s = deadline_ns * 1e-9
        timing.stamp_ns[0] = deadline_ns
        timing.tick[0] = tick & 0xFFFFFFFF
        # The controller's clock counts the periods since the first deadline, missed ones too: the plant
        # moved on through a missed deadline (the motors holding the last command), so does the reference.
        timing.time_s[0] = self._t0_s + self._periods * self.period_ns * 1e-9
        # 2: the replies to the commands sent at the end of the last tick: they had the whole period to
        # arrive (the wire's serial time and the motors' answers overlap the wait for this deadline, not
        # the tick). They are due reply_timeout after the commands went out: this tick waits for the late
        # ones until then, on the real-time clock at most WAIT_CAP_PERIODS of a period (the rest is the
        # compute's); a lock-step tick waits the whole timeout. The first tick has nothing answered yet: it
        # sends first. In FAULT the loop no
        # longer waits for motors past the watchdog (their silence is why it faulted): the others'
        # damping keeps its period.
        if not self._sent_once:
            self._send(command)
        self._n_requests = n_requests = len(self.requests)
        expect = self._expect if self._expect_some else None
        now = time.monotonic()
        state = bus.read(max(now, min(self._sent_s + self.reply_timeout_s, now + self._wait_cap_s)), expect)
        t_in = time.monotonic_ns()
        # the last reply, after the commands went out (us)
        self._reply_us = (state.stamp.max() - self._sent_s) * 1e6 if state.fresh.all() else NAN
        truth = self._truth_read
        if truth:
            np.copyto(self._truth, self._truth_next)
        # 4: the replies into the loop's motor state. A motor whose reply is missing keeps its last valid
        # state, moved on by its velocity for the ticks since, at most EXTRAPOLATE_TICKS (a lost reply must
        # not look like a stop; a silent motor must not look like it runs away).
        fresh = state.fresh
        missing = not fresh.all()
        motors.flags[0] = (FLAG_MOTORS_ON if self._motors_on else 0) | (FLAG_REPLY_MISSING if missing else 0)
        np.copyto(motors.motor_error, state.error_code, casting="unsafe")
        np.copyto(motors.motor_temperature, state.temperature, casting="same_kind")
        np.copyto(motors.motor_voltage, state.voltage, casting="same_kind")
        np.copyto(motors.motor_velocity, state.velocity)
        np.copyto(motors.motor_torque, state.torque)
        if missing:
            np.copyto(motors.motor_fresh, fresh)
        elif self._all_fresh is False:
            motors.motor_fresh.fill(1)
        self._all_fresh = not missing
        self._fault_reason = self.faults.check(motors, command, timing, state, now_s)
        if missing:
            mu_step = self._mu_step
            np.minimum(self.faults.misses, EXTRAPOLATE_TICKS, out=mu_step)
            mu_step *= state.velocity
            mu_step *= self.period_ns * 1e-9
            np.add(state.position, mu_step, out=motors.motor_angle)
        else:
            # each motor sampled at its own instant, later when the last tick's compute was longer: each
            # angle is taken to the motors' usual mean sampling instant (SKEW module note)
            lag, shift = self._sample_lag_s, self._sample_shift_s
            if state.stamp[0] == state.stamp[0]:      # stamps known (a bus without them: no skew)
                np.subtract(state.stamp, self._sent_deadline_s, out=shift)   # after the commanding deadline
                if self._lag_primed:
                    np.subtract(shift, lag, out=self._skew_now)
                    self._skew_now *= SKEW_SMOOTHING
                    lag += self._skew_now
                else:
                    np.copyto(lag, shift)
                    self._lag_primed = True
                usual = lag.mean()
                shift -= usual
                np.subtract(lag, usual, out=self._sample_skew_s)
            now = self._skew_now
            np.multiply(state.velocity, shift, out=now)
            np.subtract(state.position, now, out=motors.motor_angle)
            np.subtract(state.velocity, self._velocity_last, out=now)    # the velocity's change over the tick
            now *= shift
            now *= 1e9 / self.period_ns
            motors.motor_velocity -= now
        np.copyto(self._velocity_last, state.velocity)
        # 5: the controller (faults, requests and the safe stop in between)
        estimate = c.estimate(motors, timing, self._truth if truth else None)
        if self._fault_reason is not None or n_requests or self._stop_requested:
            self._between_tick()
        self.supervisor.after_control(int(c.control(estimate).events[0]))
        compute_us = (time.monotonic_ns() - t_in) * 1e-3
        # 3: the commands out at the send phase, or at once when the compute took longer (answered during
        # the wait for the next deadline)
        self._send(command, deadline_ns + self.send_phase_ns if self.send_phase_ns else 0)
        return compute_us

    def _send(self, command: Command, at_ns: int = 0) -> None:
        """The controller's MIT command (zeros while the motors are off: a reply is still due), or enter /
        exit motor mode when its wish (FLAG_ENABLE) changed, on the wire at ``at_ns`` (encoded before; 0: at
        once); which motors the next read waits for."""
        bus = self.bus
        # The truth as the commands go out: the plant's state that their replies will report (in lock-step
        # the simulator has stepped the plant to it: the truth waits for that), read in the next tick.
        self._truth_read = self.truth is not None and bool(self.truth(self._truth_next))
        want_on = bool(command.flags[0] & FLAG_ENABLE)
        if want_on != self._motors_on:
            if at_ns:
                self.clock.wait_until(at_ns)
            (bus.enable if want_on else bus.disable)()
            self._motors_on = want_on
        elif want_on and self._command_last_valid:
            # each motor's feed-forward torque where it acts: moved on along its rate by the motor's skew
            mit, out = command.mit, self._command_out
            np.subtract(mit, self._command_last, out=out)
            out *= self._sample_skew_s
            out *= 1e9 / self.period_ns
            self._command_out_held.fill(0.0)      # p_des, v_des, kp, kd as computed: only t_ff moves on
            out += mit
            np.copyto(self._command_last, mit)
            bus.write(out)
            if at_ns:
                self.clock.wait_until(at_ns)
            bus.flush()
        else:
            np.copyto(self._command_last, command.mit)
            self._command_last_valid = want_on
            bus.write(command.mit)
            if at_ns:
                self.clock.wait_until(at_ns)
            bus.flush()
        if not want_on:
            self._command_last_valid = False
        self._sent_s = time.monotonic()
        self._sent_deadline_s = self.timing.stamp_ns[0] * 1e-9
        self._sent_once = True
        self._expect_some = command.mode[0] == FAULT
        if self._expect_some:
            np.less(self.faults.misses, self.faults.miss_ticks_limit, out=self._expect)

    def _between_tick(self) -> None:
        """Between the law's estimate and control, once the tick's state is in: the fault found, the
        requests, the safe stop (each the supervisor's)."""
        c, supervisor = self.controller, self.supervisor
        if self._fault_reason is not None:
            supervisor.fault(self._fault_reason)
        for _ in range(self._n_requests):
            request = self.requests.popleft()
            if request.name == "enable" and c.mode is Mode.DISABLED and not self._motors_trusted(request):
                continue                  # answered (refused), or put back until the motors have answered
                                          # (in another mode the controller answers at once: FAULT is refused)
            self._answer(request)
        if self._stop_requested:
            request = self.safe_stop.step(c.mode, c.now_s)
            if request is not None:
                supervisor.handle(*request)

    def _answering(self) -> None:
        self.motors_answering = True
        if self.on_motors_answering is not None:
            self.on_motors_answering()

    def _all_answering(self) -> bool:
        """Every motor has answered validly in each of the last ``safety.enable_valid_reply_ticks`` ticks
        (checked each tick until it first holds, then never again)."""
        return all(m.valid_ticks >= self._enable_ticks    # counted whatever the calibration
                   for m in self.bus.health(self._enable_ticks).motors)

    def _motors_trusted(self, request: Request) -> bool:
        """Enable only motors that answered validly in each of the last ``safety.enable_valid_reply_ticks``
        ticks: refuse naming the others once ``safety.enable_wait_s`` has passed without (the motors may be
        booting, or still warming up), else wait a tick."""
        untrusted = self.bus.health(self._enable_ticks).untrusted()
        if not untrusted:
            self._enable_waited = 0
            if not self.motors_answering:     # every motor trusted: every motor answers (ready before HOLD)
                self._answering()
            return True
        if self._enable_waited < self._enable_wait_ticks:
            self._enable_waited += 1
            self.requests.append(request)          # answered in a later tick (the caller's post() waits)
            return False
        self._enable_waited = 0
        named = [(i, m.reason) for i, m in untrusted if not m.warming] or [(i, m.reason) for i, m in untrusted]
        with request.lock:
            if not request.cancelled:
                request.reply = {"ok": False, "reason": "; ".join(f"motor {self.bus.names[i]}: {why}" for i, why in named)
                                 + " (enable needs valid replies from every motor: safety.enable_valid_reply_ticks)"}
        request.done.set()
        return False

    def _answer(self, request: Request) -> None:
        with request.lock:
            if request.cancelled:
                return
            try:
                request.reply = self.supervisor.handle(request.name, request.args)
            except Exception as exc:   # a bug must not kill the loop: refuse the request, keep control
                log.exception("request %s failed", request.name)
                request.reply = {"ok": False, "reason": f"internal error: {exc!r}"}
        request.done.set()
