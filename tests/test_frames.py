"""The frames between the daemon's processes (beltarmd.daemon.frames): what goes in comes out, arrays as
views, and bytes that are not a frame (or name anything else) are refused with the reason."""
import json
import struct
from pathlib import Path

import numpy as np
import pytest

from beltarmd.daemon.frames import FrameError, pack, unpack
from beltarmd.description.config import load_config
from beltarmd.planning.library import Trajectory
from conftest import DEFAULT_CONFIG


def _trajectory(n=5):
    rng = np.random.default_rng(1)
    return Trajectory(time=np.arange(n + 1) * 1e-3, joint_angle=rng.normal(size=(n + 1, 4)),
                      joint_velocity=rng.normal(size=(n + 1, 4)), joint_torque=rng.normal(size=(n, 4)),
                      motor_torque=rng.normal(size=(n, 4)), feedback_gain=rng.normal(size=(n, 4, 8)),
                      gain_space="actuation", meta={"name": "x", "cost": 1.5}, belt=None)


def test_config_trajectory_and_arrays_come_back_equal():
    config = load_config(DEFAULT_CONFIG)
    traj = _trajectory()
    message = {"config": config, "trajectory": traj, "correction": np.eye(4, dtype=np.float32),
               "ids": np.arange(3, dtype=np.int16), "none": None, "inf": float("inf"), "path": Path("/tmp/x"),
               "numpy_scalar": np.float64(2.5), "tuple": (1, 2), "int_keys": {1: "a", 2: {"b": [1.0]}},
               "dollar": {"$array": "not an array"}}
    back = unpack(pack(message))
    assert back["config"].to_dict() == config.to_dict() and back["config"].control == config.control and back["config"].path == config.path
    assert back["config"].description_hash == config.description_hash
    for field in ("time", "joint_angle", "joint_velocity", "joint_torque", "motor_torque", "feedback_gain"):
        assert np.array_equal(getattr(back["trajectory"], field), getattr(traj, field)), field
    assert back["trajectory"].meta == traj.meta and back["trajectory"].gain_space == "actuation"
    assert back["correction"].dtype == np.float32 and np.array_equal(back["correction"], np.eye(4))
    assert back["ids"].dtype == np.int16 and back["ids"].tolist() == [0, 1, 2]
    assert back["none"] is None and back["inf"] == float("inf") and back["path"] == Path("/tmp/x")
    assert back["numpy_scalar"] == 2.5 and back["tuple"] == [1, 2]
    assert back["int_keys"] == {1: "a", 2: {"b": [1.0]}}
    assert back["dollar"] == {"$array": "not an array"}


def test_arrays_are_views_on_the_frame_aligned():
    frame = bytearray(pack({"a": np.arange(1000.0), "b": np.ones((3, 7))}))
    back = unpack(frame)
    for a in back.values():
        assert not a.flags.owndata
        assert (a.ctypes.data - np.frombuffer(frame, np.uint8).ctypes.data) % 64 == 0
    frame[-8:] = np.float64(42.0).tobytes()             # the last element of b, in place
    assert back["b"][-1, -1] == 42.0


def test_what_a_frame_cannot_hold_is_refused_when_sent():
    with pytest.raises(TypeError, match="object"):
        pack({"a": np.array([object()])})
    with pytest.raises(TypeError, match="set"):
        pack({"a": {1, 2}})


def _frame(header: dict, array: bytes | None = None, length: int | None = None) -> bytes:
    """A hand-made frame: ``header``, and one array of ``array`` bytes (its length field ``length``)."""
    h = json.dumps(header).encode()
    head = struct.pack("<4sIQ", b"BFR1", 0 if array is None else 1, len(h)) + h
    if array is None:
        return head
    head += struct.pack("<Q", len(array) if length is None else length)
    return head + bytes((-len(head)) % 64) + array


@pytest.mark.parametrize("data, reason", [
    (b"", "shorter"),
    (b"PICK" + bytes(12), "not b'BFR1'"),
    (struct.pack("<4sIQ", b"BFR1", 0, 10 ** 9), "past the frame's end"),
    (struct.pack("<4sIQ", b"BFR1", 0, 3) + b"{x}", "not JSON"),
    (_frame({"$type": "os.system", "fields": {}}), "unknown type 'os.system'"),
    (_frame({"$type": "Trajectory", "fields": {"nope": 1}}), "Trajectory"),
    (_frame({"$array": 0, "dtype": "<f8", "shape": [1]}), "not among its 0 arrays"),
    (_frame({"$array": 0, "dtype": "O", "shape": [1]}, bytes(8)), "numbers only"),
    (_frame({"$array": 0, "dtype": "<f8", "shape": [2]}, bytes(8)), "8 bytes for shape"),
    (_frame({"$array": 0, "dtype": "<f8", "shape": [1]}, bytes(8), length=800), "past the frame's end"),
    (_frame({"$items": [1, 2]}), "pairs"),
])
def test_bytes_that_are_not_a_frame_are_refused_naming_why(data, reason):
    with pytest.raises(FrameError, match=reason.replace("(", r"\(").replace(")", r"\)")):
        unpack(data)
