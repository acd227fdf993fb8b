"""Solved goals kept across restarts: the goal planner's warm starts, persisted.

The planner remembers its recent solutions (``profiles.GoalPlanner``: per knot count, torque box and loss
weight, up to ``MEMORY_SIZE`` each) and warm-starts a goal from the nearest one whose start and goal lie
within ``WARM_RADIUS_RAD`` of this goal's on every joint. :class:`GoalLibrary` writes that memory to one
file under the trajectory directory (``<control.trajectory_dir>/goal-library/solved.npz``, not a
trajectory file: the library lists only the directory's own ``*.npz``), so a pick cycle's goals start from
their plans again after the daemon restarts. An entry is keyed by its start and goal (8 angles, rad), its
knot count and knot (the duration), the torque box and the loss weight; it holds the quintic warm start
it was solved from, its controls, states and iLQR gains.

The file is written whole (a temporary file renamed over it) and read with ``allow_pickle=False``; a file
for another arm description (its hash) or knot, or one that does not read as this layout, is ignored (the
planner then starts from the quintic, as without a library).
"""
from __future__ import annotations

import logging
import os
import tempfile
from pathlib import Path

import numpy as np

from .ilqr import ILQRResult

log = logging.getLogger(__name__)

FILE_NAME = "solved.npz"
DIRECTORY = "goal-library"
LAYOUT = 1


def library_path(trajectory_dir) -> Path:
    return Path(trajectory_dir) / DIRECTORY / FILE_NAME


class GoalLibrary:
    """The persisted memory of ``path`` for an arm of ``description_hash`` planned on knots ``knot_s``."""

    def __init__(self, path, description_hash: str, knot_s: float):
        self.path = Path(path)
        self.description_hash, self.knot_s = str(description_hash), float(knot_s)
        self._warned = False

    def load(self) -> dict:
        """The memory as the planner keeps it: {(n, box, weight): [(ends (8,), quintic, ILQRResult)]}; {}
        if there is no file or it does not belong to this arm and knot."""
        if not self.path.is_file():
            return {}
        try:
            with np.load(self.path, allow_pickle=False) as f:
                data = {k: f[k] for k in f.files}
            if (int(data["layout"]) != LAYOUT or str(data["description_hash"]) != self.description_hash
                    or abs(float(data["knot_s"]) - self.knot_s) > 1e-12):
                log.info("goal library %s: another arm description, knot or layout: not used", self.path)
                return {}
            memory = {}
            for i in range(int(data["count"])):
                p = f"e{i}_"
                n = int(data[p + "n"])
                key = (n, tuple(float(x) for x in data[p + "box"]), float(data[p + "weight"]))
                xs, us, gains = data[p + "xs"], data[p + "us"], data[p + "gains"]
                if xs.shape != (n + 1, 8) or us.shape != (n, 4) or gains.shape != (n, 4, 8) \
                        or data[p + "quintic"].shape != (n, 4) or data[p + "ends"].shape != (8,):
                    raise ValueError(f"entry {i}: shapes")
                result = ILQRResult(xs=xs, us=us, gains=gains, cost=float(data[p + "cost"]), iterations=0,
                                    converged=True, solve_s=0.0)
                memory.setdefault(key, []).append((data[p + "ends"], data[p + "quintic"], result))
            return memory
        except (OSError, KeyError, ValueError, TypeError) as exc:
            log.warning("goal library %s does not read (%s): not used", self.path, exc)
            return {}

    def save(self, memory: dict) -> bool:
        """Write ``memory`` (the planner's) whole; False (logged once) if the directory is not writable."""
        arrays = {"layout": np.array(LAYOUT), "description_hash": np.array(self.description_hash),
                  "knot_s": np.array(self.knot_s)}
        i = 0
        for (n, box, weight), entries in memory.items():
            for ends, quintic, result in entries:
                p = f"e{i}_"
                arrays.update({p + "n": np.array(n), p + "box": np.asarray(box, float), p + "weight": np.array(weight),
                               p + "ends": np.asarray(ends, float), p + "quintic": np.asarray(quintic, float),
                               p + "xs": result.xs, p + "us": result.us, p + "gains": result.gains,
                               p + "cost": np.array(result.cost)})
                i += 1
        arrays["count"] = np.array(i)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=".solved-", suffix=".npz", dir=self.path.parent)
            try:
                with os.fdopen(fd, "wb") as f:
                    np.savez(f, **arrays)
                os.replace(tmp, self.path)
            except BaseException:
                os.unlink(tmp)
                raise
            return True
        except OSError as exc:
            if not self._warned:
                log.warning("goal library %s not written (%s): solved goals are not kept across restarts",
                            self.path, exc)
                self._warned = True
            return False
