"""The simulated arm as a child process: ``beltarm sim`` started the way ``beltarmd`` starts it.

:class:`SimProcess` runs ``python -m beltarmd.cli.beltarm sim --config FILE --zenoh --with-parent
--ready-fd N`` with ``$BELTARM_CAN_DIR`` set to a private runtime dir (mode 0700, removed at the end), so
that its ``unixcan`` wires (``beltarmd.io.can.unixcan``) are this parent's alone; it sets the same variable
in this process, so the parent's own ``can.Bus(interface="unixcan", ...)`` find them. :meth:`wait_ready`
returns once the wires answer. The child ends with its parent: PR_SET_PDEATHSIG, and end of file on its
stdin (a pipe only the parent holds, which the kernel closes whenever the parent ends, SIGKILL included).
"""
from __future__ import annotations

import logging
import os
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time

from ..errors import BeltarmError

log = logging.getLogger(__name__)

STARTUP_TIMEOUT_S = 180.0      # imports, and building the plant FMU on first use (gcc): a minute on a loaded VM


class SimProcess:
    """``beltarm sim`` as this process's child (module docstring).

    ``SimProcess(config, fmu=None, connect=(), adapter_latency_us=0.0, extra_args=(), zenoh=True)``:
    ``connect``: the zenoh endpoints its session connects to (the daemon's listen endpoint); ``extra_args``:
    more ``beltarm sim`` options (faults, ``--initial``); ``zenoh`` False: no zenoh session (no truth, no
    run-time faults: the bring-up commands, which have no daemon to connect to); ``stdout``: where its
    standard output goes (Popen's: None inherits; the bring-up commands pass 2, stderr, so that their last
    line stays their JSON).
    """

    def __init__(self, config, fmu=None, connect=(), adapter_latency_us: float = 0.0, extra_args=(),
                 zenoh: bool = True, stdout=None):
        from ..io.can.unixcan import ENV_DIR
        if config.path is None or not os.path.isfile(config.path):
            raise BeltarmError("the simulated arm needs the configuration as a file (--config)")
        self.runtime_dir = tempfile.mkdtemp(prefix="beltarm-can-")
        os.environ[ENV_DIR] = self.runtime_dir
        args = [sys.executable, "-m", "beltarmd.cli.beltarm", "sim", "--config", str(config.path),
                *(["--zenoh"] if zenoh else []), "--with-parent", "--adapter-latency-us", f"{adapter_latency_us:g}",
                *extra_args]
        for ep in connect:
            args += ["--connect", ep]
        if fmu is not None:
            args += ["--fmu", str(fmu)]
        ready_r, ready_w = os.pipe()
        args += ["--ready-fd", str(ready_w)]
        try:
            self.proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=stdout, pass_fds=[ready_w],
                                         env={**os.environ, ENV_DIR: self.runtime_dir})
        except OSError:
            os.close(ready_r)
            shutil.rmtree(self.runtime_dir, ignore_errors=True)
            raise
        finally:
            os.close(ready_w)
        self._ready_r = ready_r
        self.pid = self.proc.pid

    def wait_ready(self, timeout_s: float = STARTUP_TIMEOUT_S) -> None:
        """Block until the simulator's buses answer; BeltarmError naming why when it ended or took too long."""
        end = time.monotonic() + timeout_s
        line = b""
        try:
            while not line.endswith(b"\n"):
                left = end - time.monotonic()
                if left <= 0:
                    self.close()
                    raise BeltarmError(f"the simulated arm (beltarm sim, pid {self.pid}) was not ready within "
                                       f"{timeout_s:g} s")
                ready, _, _ = select.select([self._ready_r], [], [], min(left, 0.5))
                if ready:
                    chunk = os.read(self._ready_r, 256)
                    if not chunk:
                        code = self.proc.wait()
                        self.close()
                        raise BeltarmError(f"the simulated arm (beltarm sim) ended while starting (exit code {code}); "
                                           "its messages are above")
                    line += chunk
        finally:
            if self._ready_r is not None:
                os.close(self._ready_r)
                self._ready_r = None

    def alive(self) -> bool:
        return self.proc.poll() is None

    def threads(self) -> list[int]:
        """The thread ids of the simulator process (for their scheduling)."""
        try:
            return [int(t) for t in os.listdir(f"/proc/{self.pid}/task")]
        except OSError:
            return []

    def close(self, timeout_s: float = 5.0) -> int | None:
        """End the simulator (its stdin closed: it stops; SIGTERM, SIGKILL if it must) and remove its runtime dir."""
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            try:
                self.proc.stdin.close()
            except OSError:
                pass
        code = None
        for sig in (None, signal.SIGTERM, signal.SIGKILL):
            if sig is not None and self.proc.poll() is None:
                self.proc.send_signal(sig)
            try:
                code = self.proc.wait(timeout_s)
                break
            except subprocess.TimeoutExpired:
                log.warning("the simulated arm (pid %d) did not end within %g s", self.pid, timeout_s)
        if getattr(self, "_ready_r", None) is not None:
            os.close(self._ready_r)
            self._ready_r = None
        shutil.rmtree(self.runtime_dir, ignore_errors=True)
        return code


__all__ = ["SimProcess"]
