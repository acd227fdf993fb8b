"""The real-time loop: one tick per period on absolute deadlines, measured.

Each tick (period T = 1 / ``control.rate_hz``, deadlines t_k = t_0 + k T on CLOCK_MONOTONIC):

1. sleep until ``control.spin_us`` before t_k, spin on the clock until t_k; jitter = wake-up time - t_k
2. send the motor commands computed in the last tick (MIT protocol: each command draws a reply)
3. collect the replies until all motors answered or t_k + ``reply_timeout``
4. state in -> joint state, fault checks (missing replies, motor errors, temperatures, overruns)
5. pending requests (goto, run, enable, ...) from the zenoh threads, then the controller: zeta
   (compute time = state in -> commands ready)
6. state published every ``zenoh.state_decimation`` ticks, WATCHDOG=1 at the systemd watchdog's pace

A tick that ends after t_{k+1} is an overrun: the loop skips the missed deadlines (it never bunches
ticks) and counts them. The controller's own clock advances one period per tick executed, so a missed
deadline delays references by a period rather than making them jump. Where permitted the loop thread runs SCHED_FIFO, pinned to one core, with memory
locked and a 1 ns timer slack; the garbage collector is frozen and disabled while it runs. Per tick
nothing is allocated but small Python floats, OSQP's result and the zenoh payload.
"""
from __future__ import annotations

import gc
import logging
import sys
import threading
import time
from collections import deque

import numpy as np

from ..control.controller import Controller
from ..control.modes import Mode
from ..io.zenoh_link import FLAG_FAULT, FLAG_LIMIT_ACTIVE, FLAG_MOTORS_ON, FLAG_REPLY_MISSING, StateEncoder
from .realtime import LatencyHistogram, configure_realtime, wait_until

log = logging.getLogger("beltarmd")

GIL_SWITCH_INTERVAL_S = 5e-5  # Python's default 5 ms would let a zenoh or simulator thread delay a tick
EXTRAPOLATE_TICKS = 3           # a missing reply: the motor's angle moved on by its velocity, this long at most
GC_SLACK_NS = 200_000           # collect garbage only with this much time left in the tick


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

    def summary(self) -> dict:
        """The ``loop`` block of ``status`` (percentiles computed now, in the caller's thread)."""
        j, c = self.jitter, self.compute
        return {"rate_hz": self.rate_hz, "ticks": self.ticks, "overruns": self.overruns,
                "jitter_p50_us": j.percentile(50), "jitter_p99_us": j.percentile(99),
                "jitter_p999_us": j.percentile(99.9), "jitter_max_us": j.max_us,
                "compute_p50_us": c.percentile(50), "compute_p99_us": c.percentile(99),
                "compute_p999_us": c.percentile(99.9), "compute_max_us": c.max_us, "gc_max_us": self.gc_max_us}

    def reset(self) -> None:
        self.jitter.reset()
        self.compute.reset()
        self.overruns = 0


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
    """Runs ``controller`` against ``bus`` (a MotorBus) at ``rate_hz``; ``publish(bytes)`` gets the state."""

    def __init__(self, controller: Controller, bus, rate_hz: float, reply_timeout_s: float = 5e-4,
                 publish=None, state_decimation: int = 1, notifier=None, stop_hold_s: float = 0.05,
                 truth=None, spin_us: float = 0.0):
        """``truth(out) -> bool``: the simulator's true joint angles (rad) now, for run reports (optional)."""
        self.controller = controller
        self.truth = truth
        self.bus = bus
        self.period_ns = int(round(1e9 / rate_hz))
        self.spin_ns = int(round(spin_us * 1e3))   # sleep-then-spin wake-up (realtime.wait_until)
        self.reply_timeout_s = reply_timeout_s
        self.publish = publish
        self.decimation = state_decimation
        self.notifier = notifier
        self.stats = LoopStats(rate_hz)
        self.encoder = StateEncoder()
        self.requests: deque[Request] = deque()
        self._stop = threading.Event()
        self.stop_hold_s = stop_hold_s
        self.realtime: dict = {}
        safety = controller.safety
        self._miss_ticks_limit = safety["missing_reply_ticks"]
        self._miss_time_limit_s = safety["missing_reply_time_s"]
        self._max_temperature = safety["max_motor_temperature_C"]
        self._overrun_limit = safety["overrun_streak_limit"]
        n = len(controller.zeta_cmd)
        self._misses = np.zeros(n, dtype=np.int64)     # ticks since each motor's last valid reply
        self._expect = np.ones(n, dtype=bool)          # motors collect waits for (all but in FAULT)
        self._mu = np.zeros(n)
        # reply loss policy: FAULT when a motor missed more than this fraction of a window's ticks
        self._loss_limit = safety["max_reply_loss_fraction"]
        self._loss_window = max(1, int(round(safety["reply_loss_window_s"] * rate_hz)))
        self._window_ticks = 0
        self._window_missed = np.zeros(n, dtype=np.int64)
        self._bus_off_seen = 0          # bus-off transitions already judged
        self._last_fresh_s = np.zeros(n)
        self._zeros = np.zeros(n)
        self._motors_on = False
        self._reply_missing = False
        # WATCHDOG=1 every half of systemd's interval, by the clock (a tick that overran still counts)
        self.watchdog_every_ns = (int(notifier.watchdog_interval_s / 2 * 1e9)
                                  if notifier is not None and notifier.watchdog_interval_s else 0)
        self._next_watchdog_ns = 0
        self.stopped_cleanly = False
        self._stop_phase, self._stop_t = None, 0.0
        self._compute_us = 0.0
        self._t0_s = 0.0
        self.on_first_tick = None      # called once after the first tick (READY=1)

    # ------------------------------------------------------------------ other threads
    def post(self, name: str, args: dict | None = None, timeout_s: float = 1.0) -> dict:
        """Hand a request to the loop and wait for its answer (called from zenoh's threads)."""
        request = Request(name, args or {})
        self.requests.append(request)
        if request.done.wait(timeout_s):
            return request.reply
        with request.lock:
            if request.reply is not None:
                return request.reply
            request.cancelled = True
        return {"ok": False, "reason": f"the control loop did not answer within {timeout_s} s (not applied)"}

    def request_stop(self) -> None:
        """Safe stop: decelerate, hold, disable, then :meth:`run` returns (signal-handler safe)."""
        self._stop.set()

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
        sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)   # another thread holding the GIL yields it sooner
        try:
            self._run(max_ticks)
        finally:
            sys.setswitchinterval(switch_interval)
            gc.enable()
            gc.unfreeze()

    def _run(self, max_ticks):
        period, spin_ns = self.period_ns, self.spin_ns
        stats = self.stats
        deadline = time.monotonic_ns() + period
        self._t0_s = deadline * 1e-9
        tick = 0
        while max_ticks is None or tick < max_ticks:
            wake = wait_until(deadline, spin_ns)
            jitter_us = (wake - deadline) * 1e-3
            self._tick(deadline, tick)
            done = time.monotonic_ns()
            compute_us = self._compute_us
            stats.ticks += 1
            stats.jitter.add(jitter_us)
            stats.compute.add(compute_us)
            stats.last_jitter_us, stats.last_compute_us = jitter_us, compute_us
            if self.publish is not None and tick % self.decimation == 0:
                self._publish(deadline, tick, jitter_us, compute_us)
            if tick == 0 and self.on_first_tick is not None:
                self.on_first_tick()
            if self.watchdog_every_ns and done >= self._next_watchdog_ns:
                self.notifier.watchdog()
                self._next_watchdog_ns = done + self.watchdog_every_ns
            if tick % 1000 == 999:
                stats.jitter_p99_us = stats.jitter.percentile(99)
                stats.compute_p99_us = stats.compute.percentile(99)
                # The collector is off in the loop; once a second, with time to spare before the next
                # deadline, the young generations are collected here (cycles must not pile up for days).
                if deadline + period - time.monotonic_ns() > GC_SLACK_NS:
                    t_gc = time.monotonic_ns()
                    gc.collect(1)
                    stats.gc_max_us = max(stats.gc_max_us, (time.monotonic_ns() - t_gc) * 1e-3)
            tick += 1
            deadline += period
            late = done - deadline
            if late > 0:                    # missed the next deadline: skip to the one after now
                missed = late // period + 1
                stats.overruns += missed
                stats.overrun_streak += 1
                deadline += missed * period
            else:
                stats.overrun_streak = 0
            if self._stop.is_set() and self._safe_stop_step(self.controller.now_s):
                self.stopped_cleanly = True
                return

    def _tick(self, deadline_ns: int, tick: int) -> None:
        c, bus = self.controller, self.bus
        now_s = deadline_ns * 1e-9
        # The controller's clock counts ticks, not wall time: a missed deadline delays the reference
        # by a period instead of making it jump (and a lock-step simulator only steps per tick).
        c.wall_s = now_s
        control_s = self._t0_s + tick * self.period_ns * 1e-9
        # 2-3: commands out (computed last tick), replies in. The truth before the commands: in lock-step
        # the simulator has finished the last step and not begun the next, so it is the state at t_k.
        # Requests are answered after the state is in; only those already here now, so that one which
        # starts a run finds this tick's truth read.
        n_requests = len(self.requests)
        c.truth_valid = (self.truth(c.theta_true) if self.truth is not None and (c.wants_truth or n_requests)
                         else False)
        want_on = c.motors_on
        if want_on != self._motors_on:
            (bus.enable if want_on else bus.disable)()
            self._motors_on = want_on
        elif want_on:
            bus.send_commands(self._zeros, c.motor_velocity_ref, self._zeros, c.motor_kd, c.zeta_cmd)
        else:
            bus.send_commands(self._zeros, self._zeros, self._zeros, self._zeros, self._zeros)
        # replies are due reply_timeout after the commands actually went out (a late tick still waits). In
        # FAULT the loop no longer waits for motors past the watchdog (their silence is why it faulted):
        # the others' damping keeps its period.
        expect = None
        if c.mode is Mode.FAULT:
            np.less(self._misses, self._miss_ticks_limit, out=self._expect)
            expect = self._expect
        state = bus.collect(time.monotonic() + self.reply_timeout_s, expect)
        t_in = time.monotonic_ns()
        # 4: joint state and faults. A motor whose reply is missing keeps its last valid state, moved on
        # by its velocity for the ticks since, at most EXTRAPOLATE_TICKS (a lost reply must not look like
        # a stop; a silent motor must not look like it runs away).
        fresh = state.fresh
        np.add(self._misses, 1, out=self._misses)
        np.copyto(self._misses, 0, where=fresh)
        np.copyto(self._last_fresh_s, now_s, where=fresh)
        np.minimum(self._misses, EXTRAPOLATE_TICKS, out=self._mu)
        self._mu *= state.velocity
        self._mu *= self.period_ns * 1e-9
        self._mu += state.position
        c.update_state(control_s, self._mu, state.velocity, state.torque)
        self._check_faults(state, now_s)
        c.state_fresh = not self._reply_missing
        # 5: requests, then the controller
        for _ in range(n_requests):
            self._answer(self.requests.popleft())
        c.step()
        self._compute_us = (time.monotonic_ns() - t_in) * 1e-3

    def _answer(self, request: Request) -> None:
        with request.lock:
            if request.cancelled:
                return
            try:
                request.reply = self.controller.handle(request.name, request.args)
            except Exception as exc:   # a bug must not kill the loop: refuse the request, keep control
                log.exception("request %s failed", request.name)
                request.reply = {"ok": False, "reason": f"internal error: {exc!r}"}
        request.done.set()

    def _check_faults(self, state, now_s: float) -> None:
        c = self.controller
        fresh = state.fresh
        self._reply_missing = not fresh.all()          # (self._misses was counted in _tick)
        if c.mode is Mode.FAULT or not self._motors_on:
            if self._window_ticks:
                self._window_ticks = 0
                self._window_missed[:] = 0
            return
        names = self.bus.names
        self._window_ticks += 1
        if self._reply_missing:
            np.add(self._window_missed, 1, out=self._window_missed)
            np.subtract(self._window_missed, fresh, out=self._window_missed)
            off = sum(self.bus.stats.bus_off.values())
            if off != self._bus_off_seen:          # an error frame said bus-off (or a send found it down)
                self._bus_off_seen = off
                down = [name for name, st in self.bus.bus_state().items() if st == "bus-off"]
                if down:
                    c.fault(f"bus {', '.join(down)}: bus-off")
                    return
            worst = int(self._misses.argmax())
            silent_s = now_s - self._last_fresh_s[worst]
            # both: a stall of the whole process (one long tick) is not a motor gone silent
            if self._misses[worst] >= self._miss_ticks_limit and silent_s >= self._miss_time_limit_s:
                c.fault(f"motor {names[worst]}: no reply for {int(self._misses[worst])} ticks "
                        f"({silent_s * 1e3:.1f} ms; safety.missing_reply_ticks/_time_s)")
                return
        if self._window_ticks >= self._loss_window:
            worst = int(self._window_missed.argmax())
            lost = self._window_missed[worst] / self._window_ticks
            self._window_ticks = 0
            self._window_missed[:] = 0
            if lost > self._loss_limit:    # stale data, even flagged, must not become the normal case
                c.fault(f"motor {names[worst]}: {lost:.1%} of its replies lost in the last "
                        f"{self._loss_window} ticks (safety.max_reply_loss_fraction = {self._loss_limit})")
                return
        if state.error_code.max() > 0:
            i = int(state.error_code.argmax())
            c.fault(f"motor {names[i]} reports error code {int(state.error_code[i])}")
        elif state.temperature.max() > self._max_temperature:   # nan compares False
            i = int(np.nanargmax(state.temperature))
            c.fault(f"motor {names[i]} at {state.temperature[i]:.0f} C "
                    f"(safety.max_motor_temperature_C = {self._max_temperature})")
        elif self.stats.overrun_streak >= self._overrun_limit:
            c.fault(f"{self.stats.overrun_streak} deadlines missed in a row (safety.overrun_streak_limit)")

    def _publish(self, deadline_ns, tick, jitter_us, compute_us) -> None:
        c, stats = self.controller, self.stats
        flags = ((FLAG_LIMIT_ACTIVE if c.limit_active else 0) | (FLAG_FAULT if c.modes.faults else 0)
                 | (FLAG_MOTORS_ON if self._motors_on else 0) | (FLAG_REPLY_MISSING if self._reply_missing else 0))
        goal_id = c.goal.id if c.goal is not None else 0
        self.publish(self.encoder.encode(deadline_ns, tick, int(c.mode), flags, goal_id, c, stats.overruns,
                                         jitter_us, compute_us, stats.jitter_p99_us, stats.compute_p99_us))

    def _safe_stop_step(self, now_s: float) -> bool:
        """SIGTERM: stop any motion (jerk-limited), hold ``stop_hold_s``, disable. True once the motors are off."""
        c = self.controller
        if self._stop_phase is None:
            c.handle("stop", {"shutdown": True, "reason": "daemon stopping"})
            self._stop_phase = "decelerate"
        if self._stop_phase == "decelerate" and c.mode is not Mode.MOVING:
            self._stop_phase, self._stop_t = "hold", now_s
        if self._stop_phase == "hold" and (c.mode is not Mode.HOLD or now_s - self._stop_t >= self.stop_hold_s):
            if c.mode in (Mode.HOLD, Mode.MOVING, Mode.TRACKING):
                c.handle("disable", {})
            self._stop_phase = "disable"
        # done once the motors are off (a FAULT first finishes its damping)
        return self._stop_phase == "disable" and not c.motors_on and not self._motors_on
