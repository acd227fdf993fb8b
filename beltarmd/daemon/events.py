"""What the daemon tells its operator: one log line per event, written off the loop's thread.

The loop never writes a log line itself (a write to a full pipe or a slow journal would block its tick).
What happens in a tick (a mode change, a fault with its reason, an estop, an aborted goal, the first tick)
is handed to :meth:`EventLog.post`: one ``deque.append`` of a small tuple, which never blocks and keeps
at most ``MAX_PENDING`` events (the oldest are counted as lost). A thread of normal priority drains the
queue every ``DRAIN_INTERVAL_S`` and logs each event as one line on the ``beltarmd`` logger (stderr, or
the journal under systemd). Requests refused in the request threads (which are not the loop) are logged
there, refused goals at most ``REFUSED_GOALS_PER_S`` a second (a goal flood would otherwise flood the log), other
refused commands at most ``REFUSED_COMMANDS_PER_S``;
repeated estops of an arm already in FAULT at most ``REPEATED_ESTOPS_PER_S`` a second, the rest counted in one
line. A client's text (an estop reason, a refusal's reason) is logged printable and cut
(``beltarmd.bounds.printable``): a newline in it cannot forge a log line.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import deque

from ..bounds import MAX_REPLY_REASON, printable
from ..queries import COMMANDS

log = logging.getLogger("beltarmd")

MAX_PENDING = 1024
DRAIN_INTERVAL_S = 0.05
REFUSED_GOALS_PER_S = 5
REFUSED_COMMANDS_PER_S = 20      # other refused commands (enable, reset, ...) logged per second
REPEATED_ESTOPS_PER_S = 5


class _Window:
    """At most ``per_s`` lines a second; the rest counted and summed up in one line when the next second
    begins."""

    def __init__(self, per_s: int = REFUSED_COMMANDS_PER_S):
        self.per_s, self.start_s, self.count, self.suppressed = per_s, 0.0, 0, 0

    def admit(self) -> bool:
        now = time.monotonic()
        if now - self.start_s >= 1.0:
            if self.suppressed:
                log.warning("... %d more commands refused in the last second (not logged)", self.suppressed)
            self.start_s, self.count, self.suppressed = now, 0, 0
        self.count += 1
        if self.count <= self.per_s:
            return True
        self.suppressed += 1
        return False


class EventLog:
    def __init__(self):
        self._pending: deque = deque(maxlen=MAX_PENDING)
        self._posted = 0                 # events posted (the loop's thread only)
        self._logged = 0                 # events taken off the queue (the drain thread only)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._goal_window_s = 0.0
        self._goal_refusals = 0
        self._goal_suppressed = 0
        self._other_refusals = _Window()  # the request threads
        self._estop_window_s = 0.0       # the drain thread only
        self._estops = 0
        self._estops_suppressed = 0

    # ------------------------------------------------------------------ the loop's side (never blocks)
    def post(self, kind: str, *fields) -> None:
        """Queue an event; ``kind`` is "mode", "goal" or "ready" (see :meth:`_line`)."""
        self._posted += 1
        self._pending.append((kind, fields))

    def on_mode_change(self, old, new, request: str, reason: str | None) -> None:
        """``ModeMachine.on_change``."""
        self.post("mode", old, new, request, reason)

    def on_note(self, kind: str, text: str) -> None:
        """``ModeMachine.on_note`` (goal aborted, not reached)."""
        self.post(kind, text)

    # ------------------------------------------------------------------ request threads
    def observe(self, answer):
        """Wrap the daemon's ``answer(name, args, received_s)``: refused commands are logged."""
        def answer_and_log(name: str, args: dict, received_s: float) -> dict:
            reply = answer(name, args, received_s)
            if name in COMMANDS and isinstance(reply, dict) and reply.get("ok") is False:
                self.refused(name, reply.get("reason"))
            return reply
        return answer_and_log

    def refused(self, name: str, reason) -> None:
        reason = printable(reason, MAX_REPLY_REASON)
        if name not in ("goto", "run"):
            if self._other_refusals.admit():
                log.warning("refused %s: %s", name, reason)
            return
        now = time.monotonic()
        if now - self._goal_window_s >= 1.0:
            if self._goal_suppressed:
                log.info("... %d more goals refused in the last second (not logged)", self._goal_suppressed)
            self._goal_window_s, self._goal_refusals, self._goal_suppressed = now, 0, 0
        self._goal_refusals += 1
        if self._goal_refusals <= REFUSED_GOALS_PER_S:
            log.info("refused %s: %s", name, reason)
        else:
            self._goal_suppressed += 1

    # ------------------------------------------------------------------ the drain thread
    def start(self) -> "EventLog":
        self._thread = threading.Thread(target=self._run, name="beltarmd-events", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        self.drain()

    def _run(self) -> None:
        while not self._stop.wait(DRAIN_INTERVAL_S):
            self.drain()

    def drain(self) -> None:
        while True:
            try:
                kind, fields = self._pending.popleft()
            except IndexError:
                break
            self._logged += 1
            if self._repeated_estop(kind, fields):
                continue
            level, line = self._line(kind, fields)
            log.log(level, "%s", line)
        lost = self._posted - self._logged - len(self._pending)
        if lost > 0:
            self._logged += lost
            log.warning("%d events were not logged (more than %d at once)", lost, MAX_PENDING)

    def _repeated_estop(self, kind: str, fields) -> bool:
        """True for an estop (or a fault) of an arm in FAULT beyond ``REPEATED_ESTOPS_PER_S`` (not logged, counted)."""
        now = time.monotonic()
        if now - self._estop_window_s >= 1.0:
            if self._estops_suppressed:
                log.error("... %d more estops of the arm in FAULT in the last second (not logged)",
                          self._estops_suppressed)
            self._estop_window_s, self._estops, self._estops_suppressed = now, 0, 0
        if kind != "mode" or fields[2] not in ("estop", "fault") or fields[0] != fields[1]:
            return False
        self._estops += 1
        if self._estops <= REPEATED_ESTOPS_PER_S:
            return False
        self._estops_suppressed += 1
        return True

    @staticmethod
    def _line(kind: str, fields) -> tuple[int, str]:
        if kind == "mode":
            old, new, request, reason = fields
            reason = None if reason is None else printable(reason)
            if request == "estop":
                why = "requested by a client" if reason in (None, "estop") else reason
                return logging.ERROR, f"estop: {why} ({old.name} -> {new.name})"
            if request == "fault":
                return logging.ERROR, f"fault: {reason} ({old.name} -> {new.name})"
            return logging.INFO, f"mode {old.name} -> {new.name} ({request})"
        if kind == "info":
            return logging.INFO, str(fields[0])
        if kind == "ready":
            return logging.INFO, f"ready: {fields[0]}"
        if kind == "goal_aborted":
            return logging.WARNING, f"goal aborted: {printable(fields[0], MAX_REPLY_REASON)}"
        return logging.WARNING, printable(" ".join(str(f) for f in (kind, *fields)), MAX_REPLY_REASON)
