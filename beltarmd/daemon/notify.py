"""sd_notify by hand: READY=1, WATCHDOG=1, STOPPING=1 and STATUS= as datagrams to ``$NOTIFY_SOCKET``.

The protocol (sd_notify(3)): newline-separated ``KEY=VALUE`` assignments in one datagram on an
AF_UNIX SOCK_DGRAM socket whose path is ``$NOTIFY_SOCKET`` (a leading ``@`` means the abstract
namespace). ``$WATCHDOG_USEC`` (for ``$WATCHDOG_PID``, or any process when unset) asks for a keep-alive
at least that often; the loop sends one every half of it. Without ``$NOTIFY_SOCKET`` everything here
does nothing. Sending never blocks the loop: the socket is non-blocking and a full queue drops a ping.
"""
from __future__ import annotations

import os
import socket


class Notifier:
    def __init__(self, environ=None):
        env = os.environ if environ is None else environ
        path = env.get("NOTIFY_SOCKET", "")
        self.address = ("\0" + path[1:]) if path.startswith("@") else path
        self.watchdog_interval_s = 0.0
        usec, pid = env.get("WATCHDOG_USEC", ""), env.get("WATCHDOG_PID", "")
        if usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            self.watchdog_interval_s = int(usec) / 1e6
        self._sock = None
        if self.address:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)
        self._watchdog = b"WATCHDOG=1"

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def send(self, message: str | bytes) -> bool:
        """One datagram; False when there is no socket or it could not be sent now."""
        if self._sock is None:
            return False
        try:
            self._sock.sendto(message.encode() if isinstance(message, str) else message, self.address)
            return True
        except (BlockingIOError, ConnectionRefusedError, FileNotFoundError, OSError):
            return False

    def ready(self, status: str = "") -> bool:
        return self.send(f"READY=1\nMAINPID={os.getpid()}" + (f"\nSTATUS={status}" if status else ""))

    def watchdog(self) -> bool:
        return self.send(self._watchdog)

    def stopping(self, status: str = "") -> bool:
        return self.send("STOPPING=1" + (f"\nSTATUS={status}" if status else ""))

    def status(self, text: str) -> bool:
        return self.send(f"STATUS={text}")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
