"""The verdict file a scenario writes inside the VM and the runner checks outside it.

virtme-run's exit status says nothing about the guest (it returns 255 even on success), so a scenario
records each step in ``verdict.json`` in the shared folder, rewriting the file after every step: a run that
crashes or is killed leaves the steps it finished, and the runner sees which one was missing.

Layout::

    {"run_id": "...", "scenario": "smoke", "finished": true,
     "steps": [{"name": "...", "ok": true, "detail": "...", "seconds": 0.8, "figures": {...}}, ...],
     "summary": "2 buses, 2000 round trips, ..."}
"""
from __future__ import annotations

import json
import os
import time
import traceback
from contextlib import contextmanager
from pathlib import Path

VERDICT_NAME = "verdict.json"


class StepFailed(Exception):
    """Raised inside a step to fail it with this message (no traceback in the verdict)."""


class Verdict:
    """Steps of one scenario run, written to ``shared_dir/verdict.json`` as they finish."""

    def __init__(self, shared_dir: str | Path, run_id: str, scenario: str):
        self.path = Path(shared_dir) / VERDICT_NAME
        self.data = {"run_id": run_id, "scenario": scenario, "finished": False, "steps": [], "summary": ""}
        self._write()

    @classmethod
    def from_env(cls, scenario: str) -> "Verdict":
        """The verdict of the run the guest-side driver (inside.sh) started: HIL_SHARED, HIL_RUN_ID."""
        return cls(os.environ["HIL_SHARED"], os.environ["HIL_RUN_ID"], scenario)

    @property
    def ok(self) -> bool:
        return bool(self.data["steps"]) and all(s["ok"] for s in self.data["steps"])

    @contextmanager
    def step(self, name: str):
        """Run a block as one step; yields a dict for its figures. Any exception fails the step."""
        record = {"name": name, "ok": False, "detail": "", "seconds": 0.0, "figures": {}}
        print(f"hil: step {name} ...", flush=True)
        start = time.monotonic()
        try:
            yield record["figures"]
            record["ok"] = True
        except StepFailed as exc:
            record["detail"] = str(exc)
        except Exception as exc:  # a scenario bug or an unexpected failure: keep the evidence
            record["detail"] = f"{type(exc).__name__}: {exc}"
            traceback.print_exc()
        finally:
            record["seconds"] = round(time.monotonic() - start, 3)
            if record["ok"] and not record["detail"]:
                record["detail"] = "ok"
            self.data["steps"].append(record)
            self._write()
            print(f"hil: step {name}: {'ok' if record['ok'] else 'FAILED: ' + record['detail']}"
                  f" ({record['seconds']:.2f} s)", flush=True)

    def finish(self, summary: str) -> int:
        """Mark the run complete with its summary figures; returns the exit status for the scenario."""
        self.data["finished"] = True
        self.data["summary"] = summary
        self._write()
        return 0 if self.ok else 1

    def _write(self) -> None:
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.data, indent=1))
        os.replace(tmp, self.path)  # the runner never reads a half-written file


def check(shared_dir: str | Path, run_id: str) -> tuple[dict | None, list[str]]:
    """Read and judge a verdict outside the VM: (data or None, problems). No problems means it passed."""
    path = Path(shared_dir) / VERDICT_NAME
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        return None, [f"no verdict file: the scenario never started ({path} missing)"]
    except (OSError, ValueError) as exc:
        return None, [f"unreadable verdict {path}: {exc}"]
    problems = []
    if data.get("run_id") != run_id:
        problems.append(f"verdict belongs to run {data.get('run_id')!r}, not this run {run_id!r}")
    steps = data.get("steps") or []
    if not steps:
        problems.append("the verdict records no steps")
    problems += [f"step {s.get('name')!r} failed: {s.get('detail')}" for s in steps if not s.get("ok")]
    if not data.get("finished"):
        problems.append(f"the scenario did not finish (last step recorded: "
                        f"{steps[-1]['name'] if steps else 'none'})")
    return data, problems
