"""The real-time OS set-up of a thread and the clock it waits on (no control code: the gateway process and the
fault campaign import this without the loop).

- :func:`configure_realtime`: SCHED_FIFO, pinned to one core, memory locked, 1 ns timer slack; each step
  tried on its own, what the system refuses logged and reported, never fatal.
- :func:`loop_core` / :func:`keep_off_core` / :func:`threads_onto_core`: the loop's core, another process
  kept off it, the loop's process's other threads put on it.
- :class:`RealTimeClock`: sleep-then-spin wake-up at an absolute CLOCK_MONOTONIC deadline. Waking from a sleep
  is itself slow on a VM (a bare Python loop at SCHED_FIFO 80 woke p50 52-57 us / p99 253-268 us late on
  the 2-vCPU development VM, where cyclictest woke p99 76 us): the thread sleeps until ``spin_ns`` before
  the deadline and spins on the clock for the rest (``control.spin_us``; 0 = plain sleep, the choice
  where the kernel is real-time and wakes in time on its own). The spin burns the loop's core, which is
  dedicated to it anyway.
- :class:`LockStepClock`: simulated time for lock-step runs (``beltarm cosim``, the tests): each wait
  returns at once with the clock at the deadline.
- :class:`LatencyHistogram`: running percentiles of a duration in 1 us bins (O(1), nothing allocated).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import time

import numpy as np

log = logging.getLogger("beltarmd")

MCL_CURRENT, MCL_FUTURE = 1, 2
PR_SET_TIMERSLACK = 29
PR_SET_NAME = 15
HISTOGRAM_BINS = 5000          # 1 us bins up to 5 ms; longer samples land in the last bin (max is exact)


def loop_core(cpu: int) -> int:
    """The core ``control.cpu`` names: itself, or for -1 the last this process may use."""
    return sorted(os.sched_getaffinity(0))[-1] if cpu < 0 else cpu


def keep_off_core(pid: int, core: int | None) -> bool:
    """Let process ``pid`` (best started just now: the threads it starts inherit this) run on every core
    but ``core``, the loop's; False where there is no other core (or ``core`` is None)."""
    others = os.sched_getaffinity(0) - {core}
    if core is None or not others:
        return False
    os.sched_setaffinity(pid, others)
    return True


# SCHED_FIFO priorities below the loop's (``control.realtime_priority``): the simulated motors (hardware that
# answers within microseconds) and the control process's other threads (they take the loop's GIL: a preempted
# holder would stall it), on the loop's core but one (:func:`threads_onto_core`); the gateway and the planner
# run SCHED_OTHER.
SIM_BELOW_LOOP = 1
HELPERS_BELOW_LOOP = 10


def below_loop(priority: int, by: int) -> int:
    """The SCHED_FIFO priority ``by`` under the loop's ``priority`` (at least 1); 0 (none) when the loop has none."""
    return max(1, priority - by) if priority > 1 else 0


def _libc():
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def name_this_thread(name: str) -> None:
    """The calling thread's name for the OS (``top -H``, ``perf``; 15 bytes at most), e.g. a worker's start."""
    _libc().prctl(PR_SET_NAME, name.encode()[:15], 0, 0, 0)


def threads_onto_core(core: int, keep=()) -> None:
    """This process's threads but the calling one (the loop) and ``keep`` (native ids) onto ``core``, the
    loop's; threads they start later inherit it.

    For the control process's long work beside the loop (a planned goto's acceptance, a status snapshot:
    1-5 ms of Python). It holds the loop's GIL whenever it runs, so beside the loop it would only take
    turns with it; on the other cores it preempted, at its SCHED_FIFO priority, the gateway and the clients
    answering there. On the loop's core it runs in the time the loop leaves. The thread answering short
    queries (``estop``) is kept: a loop's core kept busy (two daemons sharing it) must not delay a stop.
    """
    import threading
    keep = {threading.get_native_id(), *keep}
    for tid in map(int, os.listdir("/proc/self/task")):
        if tid in keep:
            continue
        try:
            os.sched_setaffinity(tid, {core})
        except ProcessLookupError:          # ended meanwhile
            pass
        except OSError as exc:
            log.warning("thread %d: cannot run on cpu %s (%s)", tid, core, exc)


def fifo_for_other_threads(priority: int) -> bool:
    """SCHED_FIFO ``priority`` for this process's threads but the calling one (zenoh's, a reader's, whose own
    threads inherit it).

    All of them may take the GIL: one preempted by an unrelated process while holding it would stall the
    real-time threads of this process (priority inversion). Logged where not permitted (False), never fatal.
    """
    import threading
    for tid in map(int, os.listdir("/proc/self/task")):
        if tid == threading.get_native_id():
            continue
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        except OSError as exc:
            log.warning("SCHED_FIFO for thread %d not permitted (%s)", tid, exc)
            return False
    return True


def configure_realtime(priority: int, cpu: int, lock_memory: bool) -> dict:
    """SCHED_FIFO at ``priority``, the calling thread pinned to ``cpu`` (-1: the last), memory locked.

    Each step is tried on its own; what the system refuses is logged and reported, never fatal.
    """
    granted = {"sched_fifo": False, "cpu": None, "mlock": False, "timer_slack_ns": None}
    libc = _libc()
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            granted["sched_fifo"] = priority
        except (PermissionError, OSError) as exc:
            log.warning("SCHED_FIFO %d not permitted (%s): running with normal priority", priority, exc)
    try:
        core = loop_core(cpu)
        os.sched_setaffinity(0, {core})
        granted["cpu"] = core
    except (OSError, ValueError) as exc:
        log.warning("cannot pin the loop to cpu %s (%s)", cpu, exc)
    if lock_memory:
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            granted["mlock"] = True
        else:
            log.warning("mlockall not permitted (%s): memory may be paged", os.strerror(ctypes.get_errno()))
    if libc.prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0:
        granted["timer_slack_ns"] = 1
    return granted


class LockStepClock:
    """Simulated time: each wait returns at once with the clock at the deadline (no jitter, no overrun);
    starts at CLOCK_MONOTONIC now so that stamps look like the daemon's."""

    def __init__(self, start_ns: int | None = None):
        self.t_ns = time.monotonic_ns() if start_ns is None else int(start_ns)

    def now_ns(self) -> int:
        return self.t_ns

    def now_s(self) -> float:
        return self.t_ns * 1e-9

    spun_ns = 0

    def wait_until(self, deadline_ns: int) -> int:
        if deadline_ns > self.t_ns:
            self.t_ns = deadline_ns
        return self.t_ns


class RealTimeClock:
    """CLOCK_MONOTONIC, waited on by sleep-then-spin: :meth:`wait_until` sleeps until ``spin_us`` before the
    deadline, then spins on the clock (``spin_us`` = 0: sleeps all the way). ``spun_ns``: the time spent
    spinning so far (CPU time that is no work: the benchmark subtracts it from the loop thread's CPU)."""

    def __init__(self, spin_us: float = 0.0):
        self.spin_ns = int(round(spin_us * 1e3))
        self.now_ns = time.monotonic_ns
        self.spun_ns = 0

    def wait_until(self, deadline_ns: int) -> int:
        """Return at ``deadline_ns`` or just after it; the wake-up time (ns)."""
        monotonic_ns = time.monotonic_ns
        remaining = deadline_ns - self.spin_ns - monotonic_ns()
        if remaining > 0:
            time.sleep(remaining * 1e-9)
        start = now = monotonic_ns()
        while now < deadline_ns:
            now = monotonic_ns()
        self.spun_ns += now - start
        return now


class LatencyHistogram:
    """Running percentiles of a duration in 1 us bins (O(1) per sample, no allocation)."""

    def __init__(self, bins: int = HISTOGRAM_BINS):
        self.counts = np.zeros(bins, dtype=np.int64)
        self.work = np.zeros(bins, dtype=np.int64)   # the loop's percentile sums (it asks once a second)
        self.n = 0
        self.max_us = 0.0
        self._last = bins - 1

    def add(self, us: float) -> None:
        i = int(us) if us > 0.0 else 0
        self.counts[i if i < self._last else self._last] += 1
        self.n += 1
        if us > self.max_us:
            self.max_us = us

    def percentile(self, p: float, work: np.ndarray | None = None) -> float:
        """The p-th percentile (us, upper edge of its bin; the max if it falls in the overflow bin).
        ``work``: an int64 array of the bins' size for the sums (the loop passes ``self.work``: nothing
        allocated); other threads leave it out."""
        if self.n == 0:
            return 0.0
        cumulative = np.cumsum(self.counts, out=work)
        i = int(np.searchsorted(cumulative, p / 100.0 * cumulative[-1]))
        return self.max_us if i >= self._last else min(float(i + 1), self.max_us)

    def percentiles(self, ps) -> list[float]:
        """:meth:`percentile` of each of ``ps`` from one pass over the bins (other threads: ``status``)."""
        if self.n == 0:
            return [0.0] * len(ps)
        cumulative = np.cumsum(self.counts)
        total, last, top = cumulative[-1], self._last, self.max_us
        idx = np.searchsorted(cumulative, [p / 100.0 * total for p in ps]).tolist()
        return [top if i >= last else min(float(i + 1), top) for i in idx]
