"""Smoke scenario inside the VM: real SocketCAN vcan0 and vcan1 carry python-can traffic between processes.

For each bus an echo process (forked, with its own socketcan socket) answers every request frame; the main
process sends N requests per bus, one at a time, and times each round trip. While one bus is exercised a
socket on the other bus listens: any frame there is cross-talk and fails the run. Frames are 8-byte
standard-id frames like the motors' (MIT protocol). Figures: round-trip p50/p99/max in microseconds.
Last, the fault the full scenario relies on: the echo's replies on the last bus are dropped on the wire
(tools/hil/wire.py) and must all vanish, then all come back once the filter is removed.

Run by tools/hil/inside.sh (it sets HIL_SHARED, HIL_RUN_ID, HIL_CHANNELS); ``--round-trips N``.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import struct
import sys
import time
from pathlib import Path

import can

from verdict import StepFailed, Verdict
from wire import check_links, drop_frames

REQUEST_ID = 0x010   # + bus index
REPLY_ID = 0x110     # + bus index
STOP_ID = 0x7FF
FRAME = struct.Struct("<IB3x")  # sequence number, bus index, padding: 8 bytes like a motor frame
IDLE_EXIT_S = 60.0   # an echo process that hears nothing this long exits by itself
FAULT_REQUESTS = 10  # requests sent while the replies are dropped on the wire, and as many after
REPLY_TIMEOUT_S = 5.0  # a reply later than this is lost (a starved emulator can stall for a second)


def percentile(sorted_values: list[float], p: float) -> float:
    """Nearest-rank percentile (numpy stays out: importing it takes tens of seconds under emulation)."""
    return sorted_values[min(len(sorted_values) - 1, max(0, round(p / 100 * len(sorted_values)) - 1))]


def echo(channel: str, index: int, ready, result) -> None:
    """Answer each request on `channel` with the same sequence number and this bus's index."""
    bus = can.Bus(interface="socketcan", channel=channel,
                  can_filters=[{"can_id": REQUEST_ID + index, "can_mask": 0x7FF},
                               {"can_id": STOP_ID, "can_mask": 0x7FF}])
    ready.set()
    answered = 0
    while True:
        msg = bus.recv(timeout=IDLE_EXIT_S)
        if msg is None or msg.arbitration_id == STOP_ID:
            break
        seq, _ = FRAME.unpack(msg.data)
        bus.send(can.Message(arbitration_id=REPLY_ID + index, data=FRAME.pack(seq, index), is_extended_id=False))
        answered += 1
    bus.shutdown()
    result.send(answered)


def round_trips(channel: str, other: str, index: int, n: int) -> dict:
    """n request/reply round trips on `channel`; a listener on `other` must hear nothing meanwhile."""
    bus = can.Bus(interface="socketcan", channel=channel,
                  can_filters=[{"can_id": REPLY_ID + index, "can_mask": 0x7FF}])
    listener = can.Bus(interface="socketcan", channel=other)
    rtt_ns: list[int] = []  # of the answered requests
    lost = wrong = 0
    try:
        for seq in range(n):
            request = can.Message(arbitration_id=REQUEST_ID + index, data=FRAME.pack(seq, index),
                                  is_extended_id=False)
            t0 = time.perf_counter_ns()
            bus.send(request)
            while True:  # until this request's reply; a late reply to a lost one is skipped, not matched
                remaining_s = REPLY_TIMEOUT_S - (time.perf_counter_ns() - t0) / 1e9
                reply = bus.recv(timeout=max(remaining_s, 0.0))
                if reply is None:
                    lost += 1
                    break
                got = FRAME.unpack(reply.data) if reply.dlc == 8 else None
                if got == (seq, index):
                    rtt_ns.append(time.perf_counter_ns() - t0)
                    break
                if got is None or got[1] != index or got[0] > seq:
                    wrong += 1
        cross_talk = 0
        while listener.recv(timeout=0.05) is not None:
            cross_talk += 1
    finally:
        bus.shutdown()
        listener.shutdown()
    us = sorted(t / 1e3 for t in rtt_ns) or [float("nan")]
    figures = {"round_trips": n, "lost": lost, "wrong": wrong, "cross_talk_frames": cross_talk,
               "rtt_p50_us": round(percentile(us, 50), 1), "rtt_p99_us": round(percentile(us, 99), 1),
               "rtt_max_us": round(us[-1], 1), "total_s": round(sum(rtt_ns) / 1e9, 3)}
    print(f"hil: {channel}: {n} round trips in {figures['total_s']} s, rtt p50 {figures['rtt_p50_us']} us, "
          f"p99 {figures['rtt_p99_us']} us, max {figures['rtt_max_us']} us; lost {lost}, wrong {wrong}, "
          f"cross-talk on {other} {cross_talk}", flush=True)
    if lost or wrong or cross_talk:
        raise StepFailed(f"{lost} replies lost, {wrong} wrong, {cross_talk} frames leaked onto {other}")
    return figures


def wire_fault(channel: str, index: int) -> dict:
    """With the echo's replies dropped by a tc filter none arrive; once it is removed they all do."""
    bus = can.Bus(interface="socketcan", channel=channel,
                  can_filters=[{"can_id": REPLY_ID + index, "can_mask": 0x7FF}])

    def ask(first_seq: int) -> int:
        replies = 0
        for seq in range(first_seq, first_seq + FAULT_REQUESTS):
            bus.send(can.Message(arbitration_id=REQUEST_ID + index, data=FRAME.pack(seq, index),
                                 is_extended_id=False))
            replies += bus.recv(timeout=0.1) is not None
        return replies

    try:
        with drop_frames(channel, can_id=REPLY_ID + index) as dropped:
            during = ask(0)
            n_dropped = dropped()
        after = ask(FAULT_REQUESTS)
    finally:
        bus.shutdown()
    print(f"hil: {channel}: replies dropped on the wire: {during} of {FAULT_REQUESTS} arrived, tc dropped "
          f"{n_dropped}; filter removed: {after} of {FAULT_REQUESTS} arrived", flush=True)
    if during or n_dropped != FAULT_REQUESTS or after != FAULT_REQUESTS:
        raise StepFailed(f"with the drop filter {during} replies arrived and tc dropped {n_dropped} "
                         f"(want 0 and {FAULT_REQUESTS}); without it {after} of {FAULT_REQUESTS} arrived")
    return {"replies_during_fault": during, "dropped": n_dropped, "replies_after": after}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--round-trips", type=int, default=1000, help="per bus (default 1000)")
    args = parser.parse_args()
    channels = os.environ.get("HIL_CHANNELS", "vcan0 vcan1").split()
    verdict = Verdict.from_env("smoke")
    shared = Path(os.environ["HIL_SHARED"])

    with verdict.step("vcan links") as fig:
        fig.update(check_links(channels, shared))
    if not verdict.ok:
        return verdict.finish(f"{len(channels)} buses missing")

    ctx = mp.get_context("fork")  # a forked child skips the guest's slow Python start-up
    echoes = []
    with verdict.step("echo processes") as fig:
        for index, ch in enumerate(channels):
            ready, (receive, send) = ctx.Event(), ctx.Pipe(duplex=False)
            proc = ctx.Process(target=echo, args=(ch, index, ready, send), name=f"echo-{ch}", daemon=True)
            proc.start()
            if not ready.wait(10.0):
                raise StepFailed(f"echo process on {ch} did not open its socket within 10 s")
            echoes.append((ch, proc, receive))
            fig[ch] = f"pid {proc.pid}"

    results = {}
    for index, ch in enumerate(channels):
        with verdict.step(f"round trips {ch}") as fig:
            results[ch] = round_trips(ch, channels[(index + 1) % len(channels)], index, args.round_trips)
            fig.update(results[ch])

    faulted = channels[-1]
    with verdict.step(f"wire fault {faulted}") as fig:
        fig.update(wire_fault(faulted, len(channels) - 1))

    with verdict.step("echo processes stop") as fig:
        for index, (ch, proc, receive) in enumerate(echoes):
            with can.Bus(interface="socketcan", channel=ch) as bus:
                bus.send(can.Message(arbitration_id=STOP_ID, data=b"", is_extended_id=False))
            proc.join(5.0)
            answered = receive.recv() if receive.poll(1.0) else None
            fig[ch] = answered
            # dropped replies were still answered: the echo never knew they vanished
            expected = args.round_trips + (2 * FAULT_REQUESTS if ch == faulted else 0)
            if proc.exitcode != 0 or answered != expected:
                raise StepFailed(f"echo on {ch}: exit {proc.exitcode}, answered {answered} "
                                 f"of {expected} requests")

    total = sum(r["round_trips"] for r in results.values())
    p50 = max((r["rtt_p50_us"] for r in results.values()), default=float("nan"))
    p99 = max((r["rtt_p99_us"] for r in results.values()), default=float("nan"))
    return verdict.finish(f"{len(channels)} buses, {total} round trips, rtt p50 {p50 / 1e3:.2f} ms, "
                          f"p99 {p99 / 1e3:.2f} ms, 0 lost, wire fault held" if verdict.ok else
                          f"{len(channels)} buses, {len(results)} exercised")


if __name__ == "__main__":
    sys.exit(main())
