"""The one message format between the daemon's processes: a JSON header and the arrays out of band.

The control process, the gateway process and the planner process exchange start-up specs (the config),
goals, plans and prepared runs: trees of JSON values with numpy arrays in them (a 2 s plan at 1 kHz is
~1 MB of arrays). One frame carries one such tree:

======  ==========================================================================================
bytes   what
======  ==========================================================================================
16      ``b"BFR1"``, the array count (u32), the header's length (u64), little-endian
H       the header: UTF-8 JSON of the tree, each array replaced by ``{"$array": i, "dtype", "shape"}``
...     per array: its length (u64), zeros up to the next 64-byte boundary, its bytes (C order)
======  ==========================================================================================

Besides JSON's own values a tree holds numpy arrays of numbers (``dtype`` kinds b, i, u, f, c; never
objects), numpy scalars (as Python numbers), ``pathlib.Path`` (``{"$path": str}``), dicts with keys other than strings (``{"$items": [[key, value],
...]}``) and the two dataclasses
that cross processes, :class:`~beltarmd.description.config.ArmConfig` and
:class:`~beltarmd.planning.library.Trajectory` (``{"$type": name, "fields": {...}}``; an ArmConfig as its validated dict, the sections built again). Nothing else is
encoded, and decoding builds nothing else: no pickle, no code named by the sender. A frame that is not one
(magic, lengths, an array's dtype or size) raises :class:`FrameError`, naming what was wrong.

:func:`unpack` returns arrays that are views on the frame's buffer (no copy): on an ``mmap`` of a prepared
run's file, or on the bytes a socket gave.
"""
from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from ..errors import BeltarmError

MAGIC = b"BFR1"
ALIGN = 64
_HEAD = struct.Struct("<4sIQ")           # magic, array count, header length
_LEN = struct.Struct("<Q")
ARRAY_KINDS = "biufc"                    # numbers only: an object array cannot come from a buffer anyway


class FrameError(BeltarmError):
    """Bytes that are not a frame (or hold something a frame may not)."""


def _types() -> dict:
    from ..description.config import ArmConfig
    from ..planning.library import Trajectory
    return {"ArmConfig": ArmConfig, "Trajectory": Trajectory}


def _pad(n: int) -> int:
    return (-n) % ALIGN


def pack(message) -> bytes:
    """``message`` as one frame (module docstring); TypeError for a value a frame cannot hold."""
    arrays: list[np.ndarray] = []
    types = None

    def encode(value):
        nonlocal types
        if value is None or isinstance(value, (bool, int, float, str)):
            return value
        if isinstance(value, dict):
            if all(isinstance(k, str) and not k.startswith("$") for k in value):
                return {k: encode(v) for k, v in value.items()}
            return {"$items": [[encode(k), encode(v)] for k, v in value.items()]}   # other keys (ints)
        if isinstance(value, (list, tuple)):
            return [encode(v) for v in value]
        if isinstance(value, np.ndarray):
            if value.dtype.kind not in ARRAY_KINDS:
                raise TypeError(f"frame: arrays of {value.dtype} cannot be sent (numbers only)")
            arrays.append(np.ascontiguousarray(value))
            return {"$array": len(arrays) - 1, "dtype": value.dtype.str, "shape": list(value.shape)}
        if isinstance(value, np.generic):
            return value.item()
        if isinstance(value, Path):
            return {"$path": str(value)}
        types = types or _types()
        for name, cls in types.items():
            if type(value) is cls:
                fields = value._frame_fields() if hasattr(value, "_frame_fields") else vars(value)
                return {"$type": name, "fields": {k: encode(v) for k, v in fields.items()}}
        raise TypeError(f"frame: a {type(value).__name__} cannot be sent")

    header = json.dumps(encode(message), allow_nan=True, separators=(",", ":")).encode()
    parts = [_HEAD.pack(MAGIC, len(arrays), len(header)), header]
    offset = _HEAD.size + len(header)
    for a in arrays:
        parts.append(_LEN.pack(a.nbytes))
        offset += _LEN.size
        parts.append(bytes(_pad(offset)))
        offset += _pad(offset)
        parts.append(a.reshape(-1).data.cast("B") if a.nbytes else b"")   # a view: the join is the one copy
        offset += a.nbytes
    return b"".join(parts)


def unpack(buffer):
    """The tree of one frame (``bytes``, ``memoryview`` or ``mmap``); its arrays are views on ``buffer``."""
    view = memoryview(buffer)
    if view.nbytes < _HEAD.size:
        raise FrameError(f"frame: {view.nbytes} bytes, shorter than its {_HEAD.size}-byte head")
    magic, count, header_len = _HEAD.unpack_from(view)
    if magic != MAGIC:
        raise FrameError(f"frame: starts with {bytes(magic)!r}, not {MAGIC!r}")
    offset = _HEAD.size
    if offset + header_len > view.nbytes:
        raise FrameError(f"frame: header of {header_len} bytes past the frame's end ({view.nbytes} bytes)")
    try:
        tree = json.loads(bytes(view[offset:offset + header_len]))
    except (UnicodeDecodeError, ValueError) as exc:
        raise FrameError(f"frame: header is not JSON ({exc})") from None
    offset += header_len
    buffers = []
    for i in range(count):
        if offset + _LEN.size > view.nbytes:
            raise FrameError(f"frame: array {i} of {count} past the frame's end")
        (size,) = _LEN.unpack_from(view, offset)
        offset += _LEN.size
        offset += _pad(offset)
        if offset + size > view.nbytes:
            raise FrameError(f"frame: array {i} ({size} bytes) past the frame's end")
        buffers.append(view[offset:offset + size])
        offset += size
    types = None

    def decode(value):
        nonlocal types
        if isinstance(value, list):
            return [decode(v) for v in value]
        if not isinstance(value, dict):
            return value
        if "$array" in value:
            return _array(value, buffers)
        if "$items" in value:
            items = value["$items"]
            if not isinstance(items, list) or not all(isinstance(kv, list) and len(kv) == 2 for kv in items):
                raise FrameError("frame: $items is not a list of [key, value] pairs")
            try:
                return {_key(decode(k)): decode(v) for k, v in items}
            except TypeError as exc:
                raise FrameError(f"frame: a dict key that is no key ({exc})") from None
        if "$path" in value:
            return Path(value["$path"])
        if "$type" in value:
            types = types or _types()
            cls = types.get(value["$type"])
            if cls is None or not isinstance(value.get("fields"), dict):
                raise FrameError(f"frame: unknown type {value['$type']!r}")
            try:
                return getattr(cls, "_from_frame_fields", cls)(**{k: decode(v) for k, v in value["fields"].items()})
            except TypeError as exc:
                raise FrameError(f"frame: {value['$type']}: {exc}") from None
        return {k: decode(v) for k, v in value.items()}

    return decode(tree)


def _key(key):
    return tuple(key) if isinstance(key, list) else key     # a tuple key came as a list


def _array(spec: dict, buffers: list) -> np.ndarray:
    i, dtype, shape = spec.get("$array"), spec.get("dtype"), spec.get("shape")
    if not isinstance(i, int) or not 0 <= i < len(buffers):
        raise FrameError(f"frame: array index {i!r} not among its {len(buffers)} arrays")
    try:
        dtype = np.dtype(dtype)
    except TypeError:
        raise FrameError(f"frame: array {i}: dtype {dtype!r} is not one") from None
    if dtype.kind not in ARRAY_KINDS:
        raise FrameError(f"frame: array {i}: dtype {dtype} (numbers only)")
    if not isinstance(shape, list) or not all(isinstance(n, int) and n >= 0 for n in shape):
        raise FrameError(f"frame: array {i}: shape {shape!r}")
    if int(np.prod(shape, dtype=np.int64)) * dtype.itemsize != buffers[i].nbytes:
        raise FrameError(f"frame: array {i}: {buffers[i].nbytes} bytes for shape {shape} of {dtype}")
    return np.frombuffer(buffers[i], dtype=dtype).reshape(shape)


__all__ = ["FrameError", "pack", "unpack"]
