"""The simulator's ground truth on zenoh: ``beltarm/<arm_id>/sim/truth``.

A record is 27 little-endian float64 (216 bytes), encoding ``application/octet-stream;beltarm.sim.truth.v3``:
``time`` (s, plant time), ``joint_angle[4]`` (rad), ``joint_velocity[4]`` (rad/s), ``belt_torque[4]`` (Nm),
``motor_angle[4]`` (rad), ``motor_velocity[4]`` (rad/s), ``motor_torque[4]`` (Nm, applied), ``monotonic_s``
(CLOCK_MONOTONIC, s: the wire time of the sample), ``motor`` (the index of the motor whose encoder was
sampled for a reply then, or -1: the plant followed the clock with the bus idle). A payload holds one or
more records (the simulator publishes them in batches); :func:`decode_truths` reads any number of payloads,
:func:`decode_truth` the last record of one.

Aligning the truth with the daemon's state stream: the state of tick k (``stamp_ns``, the tick's deadline)
carries the replies to the commands sent in tick k - 1, and each motor sampled its encoder at the end of its
command on the wire, so within the period before the stamp. :func:`truth_of_states` therefore takes, per
state and motor, that motor's last sample in ``(stamp - period, stamp]``, moved along its velocities to the
motor's usual sampling instant (a tick whose commands went out late sampled late): the truth of a state is
the mean of its four motors' samples (the plant at the state's usual mean sampling instant).
"""
from __future__ import annotations

import numpy as np

FIELDS = (("time", 1), ("joint_angle", 4), ("joint_velocity", 4), ("belt_torque", 4), ("motor_angle", 4),
          ("motor_velocity", 4), ("motor_torque", 4), ("monotonic_s", 1), ("motor", 1))
N_VALUES = sum(n for _, n in FIELDS)
SCHEMA = "beltarm.sim.truth.v3"


def truth_key(arm_id: str) -> str:
    return f"beltarm/{arm_id}/sim/truth"


def encode_truth(truth: dict) -> bytes:
    """A payload from a dict like ``SimHost.truth()`` (every field of :data:`FIELDS`)."""
    return np.concatenate([np.atleast_1d(np.asarray(truth[name], dtype="<f8")) for name, _ in FIELDS]).tobytes()


def decode_truth(payload) -> dict:
    """dict of floats / arrays of the last record of a truth payload (bytes or a zenoh ZBytes)."""
    raw = payload.to_bytes() if hasattr(payload, "to_bytes") else bytes(payload)
    if not raw or len(raw) % (8 * N_VALUES):
        raise ValueError(f"truth payload: expected a multiple of {N_VALUES} float64, got {len(raw)} bytes")
    values = np.frombuffer(raw, dtype="<f8")[-N_VALUES:]
    out, k = {}, 0
    for name, n in FIELDS:
        out[name] = float(values[k]) if n == 1 else values[k:k + n].copy()
        k += n
    return out


def decode_truths(payloads) -> dict:
    """Many truth payloads (bytes) into arrays: ``time`` (K,), ``joint_angle`` (K, 4), ... in the order given."""
    raw = b"".join(p.to_bytes() if hasattr(p, "to_bytes") else bytes(p) for p in payloads)
    values = np.frombuffer(raw, dtype="<f8").reshape(-1, N_VALUES)
    out, k = {}, 0
    for name, n in FIELDS:
        out[name] = values[:, k].copy() if n == 1 else values[:, k:k + n].copy()
        k += n
    return out


def truth_at(truth: dict, stamps_s) -> dict:
    """The truth records (``decode_truths``) that belong to state messages stamped ``stamps_s`` (s,
    CLOCK_MONOTONIC): for each stamp the latest record at or before it (module docstring); rows before
    the first record repeat it. Returns the same keys, one row per stamp."""
    order = np.argsort(truth["monotonic_s"], kind="stable")
    mono = truth["monotonic_s"][order]
    idx = np.searchsorted(mono, np.asarray(stamps_s, float), side="right") - 1
    idx = order[np.clip(idx, 0, len(mono) - 1)]
    return {name: values[idx] for name, values in truth.items()}


RESIDUAL_WINDOW_S = (0.1, 0.5)   # residual vibration: peak |theta_true - theta_goal| this long after the end


_RATES = {"joint_angle": "joint_velocity", "motor_angle": "motor_velocity"}   # a field and its rate of change
_TIMES = ("time", "monotonic_s")


def truth_of_states(states, truth: dict, period_s: float | None = None) -> dict:
    """The truth records (``decode_truths``) that belong to state records (``STATE_DTYPE``), one row per state
    (module docstring): per motor its last sample in ``(stamp - period_s, stamp]`` (``period_s``: the states'
    median stamp step), its angles and times moved along their rates to the motor's usual (median) sampling
    instant before the stamp, the four averaged; ``"matched"`` (bool per state) says where every motor had a sample
    there. A state without all four takes the mean of those it has, or the last record at or before its stamp."""
    stamps = np.asarray(states["stamp_ns"], float) * 1e-9
    if period_s is None:
        steps = np.diff(stamps)
        period_s = float(np.median(steps)) if len(steps) else 1e-3
    mono, motor = truth["monotonic_s"], truth["motor"]
    names = [name for name, _ in FIELDS]
    total = {name: np.zeros((len(stamps),) + np.shape(truth[name])[1:]) for name in names}
    count = np.zeros(len(stamps))
    for i in range(4):
        rows = np.flatnonzero(motor == i)
        rows = rows[np.argsort(mono[rows], kind="stable")]
        at = np.searchsorted(mono[rows], stamps, side="right") - 1
        ok = (at >= 0) & (mono[rows][np.clip(at, 0, None)] > stamps - period_s) if len(rows) else np.zeros(len(stamps), bool)
        picked = rows[np.clip(at, 0, None)] if len(rows) else np.zeros(len(stamps), int)
        # each sample taken to the motor's usual sampling instant along its own velocities: a tick whose
        # commands went out late sampled later, and the plant moved on meanwhile (an aligned truth compares
        # the plant with the reference at one instant, not the spread of the host's send times)
        moved = mono[picked] - stamps
        moved = moved - (float(np.median(moved[ok])) if ok.any() else 0.0)
        for name in names:
            value = truth[name][picked]
            if name in _RATES:
                value = value - truth[_RATES[name]][picked] * moved[:, None]
            elif name in _TIMES:
                value = value - moved
            total[name] += np.where(ok.reshape((-1,) + (1,) * (value.ndim - 1)), value, 0.0)
        count += ok
    order = np.argsort(mono, kind="stable")
    last = order[np.clip(np.searchsorted(mono[order], stamps, side="right") - 1, 0, len(mono) - 1)]
    out = {}
    for name in names:
        fallback = truth[name][last]
        shape = (-1,) + (1,) * (fallback.ndim - 1)
        out[name] = np.where((count > 0).reshape(shape), total[name] / np.maximum(count, 1).reshape(shape), fallback)
    return {**out, "matched": count == 4}


def estimate_against_truth(states, truth: dict, select=None) -> dict:
    """The daemon's measured joint angles (``states``: state records, ``STATE_DTYPE``) against the truth
    (``decode_truths``) that belongs to each (:func:`truth_of_states`); ``select`` (bool per record) picks some.
    Returns ``{"n", "rms_rad", "max_rad", "final_rad", "unmatched"}`` of the errors' norms over the joints
    (``unmatched``: states with a missing reply, aligned by their tick: :func:`truth_of_states`)."""
    if select is not None:
        states = states[np.asarray(select, bool)]
    if len(states) == 0 or len(truth.get("monotonic_s", ())) == 0:
        return _figures(np.zeros((0, 4)), np.zeros(0, bool))
    matched = truth_of_states(states, truth)
    return _figures(np.asarray(states["joint_angle"], float) - matched["joint_angle"], matched["matched"])


def _figures(err: np.ndarray, matched: np.ndarray) -> dict:
    """rms, max and final of the errors' norms over the joints (as the run report has them)."""
    if len(err) == 0:
        return {"n": 0, "rms_rad": float("nan"), "max_rad": float("nan"), "final_rad": float("nan"), "unmatched": 0}
    norms = np.linalg.norm(err, axis=1)
    return {"n": int(len(err)), "rms_rad": float(np.sqrt(np.mean(norms ** 2))), "max_rad": float(norms.max()),
            "final_rad": float(norms[-1]), "unmatched": int(np.count_nonzero(~matched))}


def tracking_against_truth(states, truth: dict, select=None) -> dict:
    """The plant's truth against the daemon's reference: the reference of each state record is the one
    for the next tick (``command_delay_ticks``), so it is compared with the truth that belongs to the next
    record. ``select`` (bool per record) picks the records whose reference counts (e.g. TRACKING).
    Returns ``{"n", "rms_rad", "max_rad", "final_rad", "unmatched"}`` of the errors' norms over the joints
    (``unmatched``: records whose successor had a missing reply, aligned by its tick)."""
    if len(states) < 2 or len(truth.get("monotonic_s", ())) == 0:
        return _figures(np.zeros((0, 4)), np.zeros(0, bool))
    keep = np.ones(len(states) - 1, bool) if select is None else np.asarray(select, bool)[:-1]
    matched = truth_of_states(states, truth)          # (all of them: one usual sampling instant)
    err = matched["joint_angle"][1:][keep] - np.asarray(states["reference_joint_angle"][:-1][keep], float)
    return _figures(err, matched["matched"][1:][keep])


def residual_against_truth(truth: dict, end_s: float, goal_angle) -> float:
    """Residual vibration (rad): the truth's peak deviation from ``goal_angle`` (norm over the joints) over
    ``RESIDUAL_WINDOW_S`` after ``end_s`` (CLOCK_MONOTONIC s, the motion's end); nan without a record there."""
    mono = truth["monotonic_s"]
    after = truth["joint_angle"][(mono >= end_s + RESIDUAL_WINDOW_S[0]) & (mono <= end_s + RESIDUAL_WINDOW_S[1])]
    return float(np.linalg.norm(after - np.asarray(goal_angle), axis=1).max()) if len(after) else float("nan")


class TruthLog:
    """Every truth record of an arm's simulator, subscribed on zenoh (``session``, ``arm_id``):
    :meth:`arrays` decodes them (``decode_truths``)."""

    def __init__(self, session, arm_id: str):
        import threading
        self._chunks: list[bytes] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(truth_key(arm_id), self._on_sample)

    def _on_sample(self, sample) -> None:
        payload = sample.payload.to_bytes()
        with self._lock:
            self._chunks.append(payload)

    def __len__(self) -> int:
        with self._lock:
            return len(self._chunks)

    def arrays(self, start: int = 0) -> dict:
        with self._lock:
            chunks = self._chunks[start:]
        return decode_truths(chunks)

    def close(self) -> None:
        self._sub.undeclare()
