"""What the daemon's helper processes give up once they are set up: the gateway process faces the network and
the planner runs numerics on what clients send; neither needs a capability or real-time scheduling.

:func:`drop_privileges` empties the calling process's capability sets (effective, permitted, inheritable,
ambient, and the bounding set where it may), sets ``no_new_privs`` (no exec can give them back) and lowers
``RLIMIT_RTPRIO`` to 0 (it cannot make itself or another process of its user SCHED_FIFO). Linux only; each
step that the kernel refuses is skipped and reported.
"""
from __future__ import annotations

import ctypes
import os
import resource

PR_CAPBSET_DROP = 24
PR_SET_NO_NEW_PRIVS = 38
PR_CAP_AMBIENT, PR_CAP_AMBIENT_CLEAR_ALL = 47, 4
_LINUX_CAPABILITY_VERSION_3 = 0x20080522
LAST_CAP = 63


class _Header(ctypes.Structure):
    _fields_ = [("version", ctypes.c_uint32), ("pid", ctypes.c_int)]


class _Data(ctypes.Structure):
    _fields_ = [("effective", ctypes.c_uint32), ("permitted", ctypes.c_uint32), ("inheritable", ctypes.c_uint32)]


def drop_privileges() -> list[str]:
    """Give up capabilities and real-time scheduling for good (see the module docstring); the steps the
    kernel refused, as text (empty: all done)."""
    refused = []
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_CAP_AMBIENT, PR_CAP_AMBIENT_CLEAR_ALL, 0, 0, 0) != 0:
        refused.append(f"ambient capabilities: {os.strerror(ctypes.get_errno())}")
    for cap in range(LAST_CAP + 1):      # needs CAP_SETPCAP: done while the process still has it
        if libc.prctl(PR_CAPBSET_DROP, cap, 0, 0, 0) != 0 and ctypes.get_errno() not in (22, 1):
            refused.append(f"bounding set: {os.strerror(ctypes.get_errno())}")
            break
    header, data = _Header(_LINUX_CAPABILITY_VERSION_3, 0), (_Data * 2)()
    if libc.capset(ctypes.byref(header), data) != 0:
        refused.append(f"capabilities: {os.strerror(ctypes.get_errno())}")
    if libc.prctl(PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) != 0:
        refused.append(f"no_new_privs: {os.strerror(ctypes.get_errno())}")
    try:
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    except (ValueError, OSError) as exc:
        refused.append(f"RLIMIT_RTPRIO: {exc}")
    return refused


def capabilities_of(pid: int | str = "self") -> dict[str, int]:
    """The ``Cap*`` lines of ``/proc/<pid>/status`` as integers (``CapEff``, ``CapPrm``, ``CapBnd``, ...)."""
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("Cap"):
                name, value = line.split(":")
                out[name] = int(value.strip(), 16)
    return out
