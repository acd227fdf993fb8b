"""Run preparation outside the control process: in the gateway process, handed over as one file.

A ``run`` query needs its trajectory loaded and checked (``TrajectoryLibrary.load``) and the
feed-forward correction computed (``control.tracking.trajectory_correction``: Pinocchio's RNEA over every
sample, ~0.1 s of Python). In the control process that work took the GIL from the 1 kHz loop for its whole
duration. Here the gateway process does it (:class:`RunPreparer`, one worker thread of its own) and writes
the result to a file in a private 0700 directory of the daemon (:func:`write_prepared`: one frame of
:mod:`.frames`, the arrays out of band, each 64-byte aligned); the forwarded query carries only the
file's name. The control process reads it back (:func:`read_prepared`: a private mapping of the whole
file, made without the GIL, then arrays that are views on it, no copy) and removes it. What the loop
itself then checks (limits, the motor ranges, the approach) is unchanged.
"""
from __future__ import annotations

import logging
import mmap
import os
import tempfile
from concurrent.futures import ThreadPoolExecutor

from ..errors import BeltarmError, TrajectoryFileError
from .frames import FrameError, pack, unpack

log = logging.getLogger("beltarmd")


def write_prepared(directory: str, payload: dict) -> str:
    """``payload`` (a Trajectory, arrays: what a frame holds) to a new file in ``directory``; its path."""
    data = pack(payload)
    fd, path = tempfile.mkstemp(prefix="run-", suffix=".prepared", dir=directory)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    return path


def read_prepared(path: str, directory: str) -> dict:
    """The payload of a prepared file in ``directory`` (any other path is refused), which is removed;
    ``"mapping"``: the file's mapping, which the payload's arrays are views on (the caller unmaps it once
    they are gone: ``mapping.close()`` raises BufferError while any is alive)."""
    real = os.path.realpath(path)
    if os.path.dirname(real) != os.path.realpath(directory) or not os.path.basename(real).startswith("run-"):
        raise BeltarmError(f"run: {path!r} is not a prepared run of this daemon")
    try:
        with open(real, "rb", buffering=0) as f:
            n = os.fstat(f.fileno()).st_size
            if n == 0:
                raise BeltarmError(f"run: {path!r} is not a prepared run (empty)")
            # a private, writable mapping: no zero-filled buffer built under the GIL (megabytes of gains);
            # the pages are read in by the kernel (at once where the process locked its memory)
            data = mmap.mmap(f.fileno(), n, access=mmap.ACCESS_COPY)
    finally:
        try:
            os.unlink(real)
        except FileNotFoundError:
            pass
    try:
        payload = unpack(data)
    except FrameError as exc:      # the mapping goes with the last view on it
        raise BeltarmError(f"run: {path!r} is not a prepared run ({exc})") from None
    if not isinstance(payload, dict):
        raise BeltarmError(f"run: {path!r} is not a prepared run (no payload)")
    return {**payload, "mapping": data}


class RunPreparer:
    """The gateway process's run preparation (module docstring), in one worker thread.

    ``prepare(args, forward, refuse)``: loads ``args["trajectory"]`` and computes its correction, then
    ``forward(args + {"prepared": path, "name": ...})``; ``refuse(reply)`` with the reason when the file is
    bad. The models and imports are warmed up at once, so the first run does not wait for Pinocchio.
    """

    def __init__(self, config, directory: str):
        self.config = config
        self.directory = directory
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="beltarm-prepare")
        self._library = self._arm = None
        self._models: dict = {}
        self._pool.submit(self._warm)

    def _warm(self) -> None:
        try:
            from ..model.arm import load_arm
            from ..planning.library import TrajectoryLibrary
            self._library = TrajectoryLibrary(config=self.config)
            self._arm = load_arm(self.config)
        except Exception:
            log.exception("run preparation: the arm model could not be loaded")

    def prepare(self, args: dict, forward, refuse) -> None:
        self._pool.submit(self._prepare, args, forward, refuse)

    def _prepare(self, args: dict, forward, refuse) -> None:
        from ..control.tracking import add_belt_offsets, trajectory_correction
        which = args.get("trajectory")
        try:
            if not isinstance(which, str) or not which:
                refuse({"ok": False, "reason": "run: payload needs {\"trajectory\": name or path}"})
                return
            if self._arm is None:
                raise BeltarmError("the arm model is not loaded (see the log)")
            trajectory = self._library.load(which)
            correction = trajectory_correction(self.config, self._arm, trajectory, self._models)
            if trajectory.belt is not None:        # the belt tracker's offsets, here and not beside the loop
                add_belt_offsets(trajectory.belt)
            path = write_prepared(self.directory, {"trajectory": trajectory, "correction": correction})
        except TrajectoryFileError as exc:
            refuse({"ok": False, "reason": str(exc)})
            return
        except Exception as exc:       # nothing may escape: the query gets a reason
            log.exception("run preparation failed")
            refuse({"ok": False, "reason": f"run: preparation failed ({exc}); nothing applied"})
            return
        forward({**args, "prepared": path, "name": which})

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


__all__ = ["RunPreparer", "read_prepared", "write_prepared"]
