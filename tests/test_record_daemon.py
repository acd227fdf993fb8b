"""`beltarmd --record FILE.mcap` and the zenoh `record` query on the embedded default (simulated arm + FMU,
zenoh on a port of the test's own, multicast scouting off), read back with mcap's reader."""
from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from beltarmd.io.zenoh_interface import STATE_DTYPE
from beltarmd.client import Client, ClientError
from beltarmd.daemon.recorder import TRUTH_DTYPE, read_recording

BELTARMD = Path(sys.executable).parent / "beltarmd"


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def connect(endpoint: str, proc, timeout_s: float = 30.0) -> Client:
    end = time.monotonic() + timeout_s
    while True:
        assert proc.poll() is None, proc.stdout.read()
        try:
            client = Client(endpoint, timeout_s=2.0, raise_refused=False)
            while client.status()["loop"]["ticks"] < 10:       # the loop runs (and publishes)
                assert time.monotonic() < end, "the loop never ticked"
                time.sleep(0.02)
            return client
        except ClientError:
            if time.monotonic() > end:
                raise
            time.sleep(0.2)


@pytest.fixture
def daemon(tmp_path):
    """beltarmd recording from the start to first.mcap; stopped with SIGTERM (a safe stop)."""
    endpoint = free_endpoint()
    config = tmp_path / "beltarm.yaml"         # the default, recording_dir here (the record query's directory)
    config.write_text(f"extends: {Path(__file__).resolve().parents[1] / 'config' / 'beltarm.yaml'}\n"
                      f"control:\n  recording_dir: {tmp_path}\n")
    proc = subprocess.Popen([str(BELTARMD), "--config", str(config), "--listen", endpoint, "--no-realtime", "--record",
                             str(tmp_path / "first.mcap")], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    client = None
    try:
        client = connect(endpoint, proc)
        yield proc, client
    finally:
        if client is not None:
            client.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=30)


def wait_mode(client: Client, mode: str, timeout_s: float = 3.0) -> None:
    end = time.monotonic() + timeout_s
    while client.status()["mode"] != mode:
        assert time.monotonic() < end, f"never reached {mode}"
        time.sleep(0.02)


def test_record_from_start_then_stop_and_start_over_zenoh(daemon, tmp_path):
    proc, client = daemon
    first, second = tmp_path / "first.mcap", tmp_path / "second.mcap"
    status = client.request("record")
    assert status["ok"] and status["recording"] is True and status["path"] == str(first)
    assert client.enable()["ok"]
    wait_mode(client, "HOLD")
    end = time.monotonic() + 10.0                     # some 100 states recorded (however fast the loop runs)
    while client.request("record")["messages"] < 200 and time.monotonic() < end:
        time.sleep(0.05)
    stopped = client.request("record", action="stop")
    assert stopped["ok"] and stopped["recording"] is False and stopped["messages"] > 100
    assert client.request("record", action="stop")["reason"] == "record stop: not recording"

    assert client.request("record", action="start", path="second.mcap")["recording"] is True
    refused = client.request("record", action="start", path="third.mcap")
    assert refused["ok"] is False and "already recording" in refused["reason"]
    assert client.estop()["ok"]
    wait_mode(client, "FAULT")
    end = time.monotonic() + 10.0                     # the estop's fault written by the recorder's thread
    while client.request("record")["messages"] < 50 and time.monotonic() < end:
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)                  # the daemon finishes the open recording as it stops
    out, _ = proc.communicate(timeout=30)            # the exit is not real time (closing zenoh): no hang
    assert proc.returncode == 0, out
    assert not (tmp_path / "third.mcap").exists()

    # first: DISABLED -> HOLD, the enable request, the state stream without a gap
    with open(first, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    assert {t.rsplit("/", 1)[-1] for t in topics} == {"state", "tick", "truth", "plant", "request", "goal", "mode", "fault"}
    assert all(s.encoding == "jsonschema" and json.loads(s.data)["type"] == "object"
               for t, s in topics.items() if not t.endswith(("/tick", "/plant")))
    tick = next(s for t, s in topics.items() if t.endswith("/tick"))     # the raw channels: their dtype as JSON
    assert np.dtype([tuple(f) for f in json.loads(tick.data)]) == STATE_DTYPE
    plant = next(s for t, s in topics.items() if t.endswith("/plant"))
    assert np.dtype([tuple(f) for f in json.loads(plant.data)]) == TRUTH_DTYPE
    rec = read_recording(first)
    assert rec.meta["source"] == "beltarmd" and rec.meta["rate_hz"] == 1000.0
    seq = rec.state["seq"]
    assert len(seq) == stopped["messages"] - sum(len(v) for v in rec.events.values())
    np.testing.assert_array_equal(np.diff(seq), 1)     # every published state is in the file
    assert [r["name"] for r in rec.events["request"]] == ["enable"]
    assert rec.events["request"][0]["reply"] == {"ok": True, "mode": "HOLD"}
    modes = [m["mode"] for m in rec.events["mode"]]
    assert modes[:2] == ["DISABLED", "HOLD"]
    # the daemon has no truth (the simulator is hardware in a process of its own, with its own zenoh stream)
    assert rec.truth is None
    hold = rec.state["mode_name"] == "HOLD"
    np.testing.assert_allclose(rec.state["reference_joint_angle"][hold][-1], rec.state["joint_angle"][hold][-1],
                               atol=0.02)              # holding where it was enabled

    # second: the estop as a request, a mode change and a fault, then the safe stop's disable
    rec = read_recording(second)
    assert [r["name"] for r in rec.events["request"]] == ["estop"]
    assert "FAULT" in [m["mode"] for m in rec.events["mode"]]
    assert rec.events["fault"][0]["reason"] == "estop"
    np.testing.assert_array_equal(np.diff(rec.state["seq"]), 1)
    assert rec.state["seq"][0] > seq[-1]                # the same publication counter, later


def test_record_to_a_bad_path_is_a_user_error(tmp_path):
    proc = subprocess.run([str(BELTARMD), "--listen", free_endpoint(), "--no-realtime", "--record",
                           str(tmp_path / "run.txt")], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "recordings end in .mcap" in proc.stderr and "Traceback" not in proc.stderr
