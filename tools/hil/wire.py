"""Faults on the wire inside the VM: frames dropped by the kernel, as if a motor's reply never came.

A ``tc`` drop filter on the vcan device discards matching frames before they reach any socket, so the
daemon sees a real silence on a real SocketCAN bus, whatever the simulator does. This needs vcan loaded
with ``echo=1`` (tools/hil/inside.sh does): the driver then delivers frames to the other sockets after the
device's queueing discipline, as real CAN hardware does; with ``echo=0`` the CAN core loops frames back
itself, past any filter.

A MIT-protocol reply goes to the master id with the motor's id in data byte 0, so "motor 3 stops
answering" is ``drop_frames("vcan1", can_id=0, first_byte=3)``. A ``struct can_frame`` starts with the
32-bit ``can_id`` in host (little-endian) order; the data start at byte 8.

``check_links`` verifies the buses inside.sh brought up before a scenario uses them.
"""
from __future__ import annotations

import subprocess
from contextlib import contextmanager
from pathlib import Path

from verdict import StepFailed

DATA_OFFSET = 8  # offsetof(struct can_frame, data)


class LinkError(StepFailed):
    """A bus is missing or not a CAN device that is up."""


def _tc(*args: str) -> None:
    proc = subprocess.run(["tc", *args], text=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    if proc.returncode != 0:
        raise RuntimeError(f"tc {' '.join(args)} failed: {proc.stdout.strip()}")


def _dropped(channel: str) -> int:
    out = subprocess.run(["tc", "-s", "qdisc", "show", "dev", channel], text=True,
                         stdout=subprocess.PIPE).stdout
    # "Sent 0 bytes 0 pkt (dropped 5, overlimits 0 requeues 0)" of the root qdisc
    for line in out.splitlines():
        if "dropped" in line:
            return int(line.split("dropped")[1].split(",")[0])
    return 0


@contextmanager
def drop_frames(channel: str, can_id: int, first_byte: int | None = None):
    """Drop every standard frame with `can_id` (and data[0] == `first_byte`) sent on `channel`.

    Yields a function that returns how many frames were dropped so far. The filter goes away on exit.
    """
    can_id_be = int.from_bytes(can_id.to_bytes(4, "little"), "big")  # u32 matches read big-endian
    match = ["match", "u32", f"{can_id_be:#x}", "0xffffffff", "at", "0"]  # id, and EFF/RTR/ERR flags clear
    if first_byte is not None:
        match += ["match", "u8", f"{first_byte:#x}", "0xff", "at", str(DATA_OFFSET)]
    _tc("qdisc", "add", "dev", channel, "root", "handle", "1:", "prio")
    try:
        _tc("filter", "add", "dev", channel, "parent", "1:", "protocol", "all", "prio", "1", "u32", *match,
            "action", "drop")
        yield lambda: _dropped(channel)
    finally:
        _tc("qdisc", "del", "dev", channel, "root")


def check_links(channels: list[str], shared: Path) -> dict:
    """Each channel is a CAN device (ARPHRD_CAN = 280) that is up."""
    figures = {}
    for ch in channels:
        net = Path("/sys/class/net") / ch
        if not net.exists():
            raise LinkError(f"{ch} does not exist; setup log:\n{(shared / 'setup.log').read_text()}")
        kind = (net / "type").read_text().strip()
        flags = int((net / "flags").read_text(), 16)
        if kind != "280" or not flags & 1:  # IFF_UP
            raise LinkError(f"{ch}: type {kind} (want 280, CAN), flags {flags:#x} (want IFF_UP)")
        figures[ch] = "can, up"
    return figures
