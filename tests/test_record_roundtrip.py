"""The recorder on its own: state messages of the real encoder and controller into MCAP and back with
mcap's reader; every channel has a JSON schema that describes its messages; a recorder that falls behind
drops (and counts) the oldest states instead of delaying the loop."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from beltarmd.description.config import load_config
from beltarmd.io.zenoh_interface import STATE_DTYPE
from beltarmd.control.controller import Controller
from beltarmd.control.supervisor import GoalSupervisor
from beltarmd.control.operating_modes import Mode
from beltarmd.daemon import recorder as recorder_module
from beltarmd.daemon.recorder import SCHEMAS, Recorder, read_recording
from beltarmd.errors import BeltarmError
from beltarmd.control.record import StateMessage
from beltarmd.io.zenoh_interface import STATE_DTYPE

JSON_TYPES = {"integer": int, "number": (int, float), "string": str, "array": list, "object": dict,
              "null": type(None)}


def conforms(message: dict, schema: dict) -> list[str]:
    """What in ``message`` the schema does not describe (the subset of JSON Schema the recorder uses)."""
    problems = []
    props = schema["properties"]
    for name, value in message.items():
        if name not in props:
            problems.append(f"{name}: not in the schema")
            continue
        types = props[name].get("type")
        types = types if isinstance(types, list) else [types]
        if not any(isinstance(value, JSON_TYPES[t]) and not (t != "number" and isinstance(value, bool)) for t in types):
            problems.append(f"{name}: {value!r} is not {types}")
        if isinstance(value, list) and "minItems" in props[name] and len(value) != props[name]["minItems"]:
            problems.append(f"{name}: {len(value)} items")
    return problems


def feed(recorder, controller, rec, n, t0_ns, first_tick=0):
    """``n`` state messages as the loop publishes them (the controller's mode, made-up angles and timings)."""
    for k in range(first_tick, first_tick + n):
        rec.reference_joint_angle[:] = [0.001 * k, -0.002 * k, 0.5, -0.5]
        rec.joint_angle[:] = rec.reference_joint_angle + 1e-4
        rec.stamp_ns[0], rec.tick[0], rec.mode[0], rec.flags[0] = t0_ns + k * 1_000_000, k, controller.mode, 4
        rec.seq[0] += 1
        rec.jitter_us[0], rec.compute_us[0], rec.jitter_p99_us[0], rec.compute_p99_us[0] = 1.5, 20.0 + k % 7, 3.0, 40.0
        recorder.state(rec.tobytes())


def test_states_requests_modes_faults_round_trip(arm, config, tmp_path):
    controller = Controller(arm)
    supervisor = GoalSupervisor(controller)
    encoder = StateMessage()
    rec = Recorder(config, supervisor)
    path = tmp_path / "run.mcap"
    rec.start(path)
    t0 = time.monotonic_ns()
    feed(rec, controller, encoder, 50, t0)                       # DISABLED
    rec.request("enable", {}, supervisor.handle("enable", {}), t0 + 50_000_000)
    feed(rec, controller, encoder, 50, t0, first_tick=50)        # HOLD
    time.sleep(0.05)                                             # the writer sees the fault only while it is latched
    supervisor.fault("motor m2: no reply for 10 ticks")
    feed(rec, controller, encoder, 30, t0, first_tick=100)       # FAULT
    time.sleep(0.05)
    status = rec.stop()
    assert status["recording"] is False and status["dropped"] == 0

    with open(path, "rb") as f:                                  # mcap's own reader: schemas and channels
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        channels = {c.topic: c for c in summary.channels.values()}
        counts = summary.statistics.channel_message_counts
    assert set(channels) == {f"/beltarm/{config.arm_id}/{topic}" for topic in (*SCHEMAS, "tick", "plant")}
    for topic, (schema_name, _) in SCHEMAS.items():
        channel = channels[f"/beltarm/{config.arm_id}/{topic}"]
        assert channel.message_encoding == "json"
        assert summary.schemas[channel.schema_id].name == schema_name
        assert summary.schemas[channel.schema_id].encoding == "jsonschema"
    assert counts[channels[f"/beltarm/{config.arm_id}/state"].id] == 130
    tick = channels[f"/beltarm/{config.arm_id}/tick"]          # the same states as bytes, in batches
    assert tick.message_encoding == "numpy" and summary.schemas[tick.schema_id].name == "beltarm.tick.v3"
    assert 1 <= counts[tick.id] <= 130

    r = read_recording(path)
    assert r.meta["arm_id"] == config.arm_id and r.meta["source"] == "beltarmd"
    np.testing.assert_allclose(r.meta["structure_matrix"], arm.transmission.S)
    assert r.meta["reference_lead_s"] == pytest.approx(controller.lookahead_s)
    s = r.state
    np.testing.assert_array_equal(s["seq"], np.arange(1, 131))
    np.testing.assert_array_equal(s["tick"], np.arange(130))
    k = np.arange(130)[:, None]
    expected_ref = np.hstack([0.001 * k, -0.002 * k, np.full(k.shape, 0.5), np.full(k.shape, -0.5)])
    np.testing.assert_allclose(s["reference_joint_angle"], expected_ref)             # float64 in the ring
    np.testing.assert_allclose(s["joint_angle"], (expected_ref + 1e-4).astype(np.float32))   # float32 on the wire
    np.testing.assert_allclose(s["compute_us"], 20.0 + np.arange(130) % 7)
    assert list(s["mode_name"][[0, 60, 120]]) == ["DISABLED", "HOLD", "FAULT"]
    assert [(m["previous"], m["mode"]) for m in r.events["mode"]] == [(None, "DISABLED"), ("DISABLED", "HOLD"),
                                                                        ("HOLD", "FAULT")]
    assert [m["stamp_ns"] for m in r.events["mode"]] == [t0, t0 + 50_000_000, t0 + 100_000_000]
    assert r.events["request"] == [{"stamp_ns": t0 + 50_000_000, "name": "enable", "args": {},
                                    "reply": {"ok": True, "mode": "HOLD"}}]
    assert [f["reason"] for f in r.events["fault"]] == ["motor m2: no reply for 10 ticks"]
    assert r.truth is None                                       # no simulator fed it

    with open(path, "rb") as f:                                  # every message is described by its schema
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "numpy":              # the state messages' bytes: whole messages
                assert len(message.data) % STATE_DTYPE.itemsize == 0
                continue
            problems = conforms(json.loads(message.data), json.loads(schema.data))
            assert not problems, (channel.topic, problems)


def test_truth_round_trips_as_values_and_as_json(arm, config, tmp_path):
    """The simulator's truth: read back from its values' batches (``plant``), equal to what was recorded
    and to its JSON twin for viewers (``truth``)."""
    from beltarmd.daemon.recorder import TRUTH_DTYPE
    from beltarmd.sim.truth import FIELDS, N_VALUES
    rec = Recorder(config, GoalSupervisor(Controller(arm)))
    path = tmp_path / "truth.mcap"
    rec.start(path)
    t0 = time.monotonic_ns()
    values = np.random.default_rng(3).normal(size=(200, N_VALUES))
    for k, v in enumerate(values):
        rec.truth(v.astype("<f8").tobytes(), t0 + k * 1_000_000)
        if k == 100:
            time.sleep(0.05)                                     # two or more batches
    time.sleep(0.05)
    rec.stop()
    r = read_recording(path)
    np.testing.assert_array_equal(r.truth["stamp_ns"], t0 + np.arange(200) * 1_000_000)
    k = 0
    for name, n in FIELDS:
        np.testing.assert_array_equal(r.truth[name], values[:, k] if n == 1 else values[:, k:k + n])
        k += n
    with open(path, "rb") as f:
        reader = make_reader(f)
        counts = reader.get_summary().statistics.channel_message_counts
        channels = {c.topic: c.id for c in reader.get_summary().channels.values()}
        json_truth = [json.loads(m.data) for _, c, m in reader.iter_messages() if c.topic.endswith("/truth")]
    assert counts[channels[f"/beltarm/{config.arm_id}/truth"]] == 200
    assert 2 <= counts[channels[f"/beltarm/{config.arm_id}/plant"]] < 200
    np.testing.assert_allclose([m["joint_angle"] for m in json_truth], r.truth["joint_angle"])
    assert TRUTH_DTYPE.itemsize == 8 + 8 * N_VALUES


def test_a_recorder_behind_drops_the_oldest_states(arm, config, tmp_path, monkeypatch):
    monkeypatch.setattr(recorder_module, "FLUSH_INTERVAL_S", 60.0)     # the writer thread waits: we outrun it
    controller = Controller(arm)
    supervisor = GoalSupervisor(controller)
    rec = Recorder(config, supervisor)
    capacity = rec._mask + 1
    rec.start(tmp_path / "behind.mcap")
    feed(rec, controller, StateMessage(), capacity + 100, time.monotonic_ns())
    assert rec.stop()["dropped"] == 100
    s = read_recording(tmp_path / "behind.mcap").state
    np.testing.assert_array_equal(s["seq"], np.arange(101, capacity + 101))   # the newest kept, in order


def test_recorder_refusals(config, tmp_path, monkeypatch):
    config = load_config(config.path, overrides={"control": {"recording_dir": str(tmp_path)}})   # the record query's directory
    rec = Recorder(config)
    assert rec.command({"action": "stop"}) == {"ok": False, "reason": "record stop: not recording"}
    assert "recordings end in .mcap" in rec.command({"action": "start", "path": "x.txt"})["reason"]
    assert "needs" in rec.command({"action": "start"})["reason"]
    assert "action must be" in rec.command({"action": "pause"})["reason"]
    assert "not a bare file name" in rec.command({"action": "start", "path": str(tmp_path / "run.mcap")})["reason"]
    assert rec.command({"action": "start", "path": "a.mcap"})["recording"] is True
    assert "already recording" in rec.command({"action": "start", "path": "b.mcap"})["reason"]
    assert rec.command({})["recording"] is True
    rec.close()
    assert not (tmp_path / "b.mcap").exists()
    with pytest.raises(BeltarmError, match="not a readable MCAP"):
        (tmp_path / "junk.mcap").write_bytes(b"not mcap at all")
        read_recording(tmp_path / "junk.mcap")


def test_state_dtype_fields_all_in_the_schema():
    props = SCHEMAS["state"][1]["properties"]
    assert set(STATE_DTYPE.names) | {"mode_name", "reference_joint_angle"} == set(props)
    assert props["mode_name"]["enum"] == [m.name for m in Mode]
