"""python-can stamps frames in wall-clock seconds (``time.time()``); the daemon times everything on
CLOCK_MONOTONIC. :func:`wall_minus_monotonic` is the one offset between the two that every bus of ours
stamps with (``unixcan``, the co-simulation's clock bus) and :class:`.motors.MotorBus` takes back off.

Taken at most once a second, as the tightest of three readings: one reading per frame differed from frame
to frame by however long the thread was preempted between the two clock reads (µs to ms on a loaded
machine), which showed as frames overlapping or gapping on the wire; one offset per process also makes
the round trip of a stamp through python-can exact.
"""
from __future__ import annotations

import time

REFRESH_S = 1.0
_OFFSET = [0.0, -1.0]               # time.time() - time.monotonic(), and when it was taken (monotonic)


def wall_minus_monotonic() -> float:
    """``time.time() - time.monotonic()`` (s), refreshed at most every ``REFRESH_S`` (module docstring)."""
    now = time.monotonic()
    if now - _OFFSET[1] >= REFRESH_S:
        best = None
        for _ in range(3):
            t0 = time.monotonic()
            wall = time.time()
            t1 = time.monotonic()
            if best is None or t1 - t0 < best[0]:
                best = (t1 - t0, wall - 0.5 * (t0 + t1))
        _OFFSET[0], _OFFSET[1] = best[1], now
    return _OFFSET[0]
