"""What the daemon answered each client's last command, for a client whose query ended before the answer came.

A query the daemon answers after the client's zenoh timeout reaches nobody: zenoh ends the query on the
client's side with an error ("Timeout") and drops the late reply. So the gateway process keeps, per client
id (the payload's ``"client"``, which every query may carry), the reply to that client's last command
(enable, disable, estop, reset, goto, run) and a count of its commands, and a ``status`` query carrying the
same id gets it back as ``"last_command": {"n": count, "name": ..., "reply": {...}}``. The client
(:class:`beltarmd.client.Client`) reads it after a command timed out: the daemon's own answer, a refusal's
reason included, instead of "Timeout". At most ``MAX_CLIENTS`` ids are kept (the least recently heard
go first), so a client flood cannot grow it.
"""
from __future__ import annotations

import threading
from collections import OrderedDict

from ..queries import COMMANDS

MAX_CLIENTS = 256


class LastCommands:
    def __init__(self, max_clients: int = MAX_CLIENTS):
        self.max_clients = max_clients
        self._last: OrderedDict[str, dict] = OrderedDict()
        self._lock = threading.Lock()       # answers come from the gateway's main thread and zenoh's

    def answered(self, client: str | None, name: str, reply: dict) -> dict:
        """The reply to ``client``'s query ``name``: a command's kept, a ``status`` given ``last_command``."""
        if not client or not isinstance(reply, dict):
            return reply
        if name in COMMANDS:
            self.keep(client, name, reply)
        elif name == "status" and reply.get("ok"):
            last = self.last(client)
            if last is not None:
                reply = {**reply, "last_command": last}
        return reply

    def keep(self, client: str, name: str, reply: dict) -> None:
        with self._lock:
            previous = self._last.pop(client, None)
            self._last[client] = {"n": (previous["n"] if previous else 0) + 1, "name": name, "reply": reply}
            while len(self._last) > self.max_clients:
                self._last.popitem(last=False)

    def last(self, client: str) -> dict | None:
        with self._lock:
            return self._last.get(client)
