"""Run beltarmd on the simulated arm as a separate process and watch it over zenoh (loopback only).

* :func:`free_port`, :func:`make_certificates` (openssl CLI), :func:`write_config` (the default description
  with overrides, e.g. another arm id or safety policy).
* :class:`DaemonProcess`: ``beltarmd --config ... --listen tcp/127.0.0.1:PORT`` started, waited for (its
  ``status`` answers), stopped with SIGTERM (exit status and output kept).
* :class:`Rig`: a daemon, a :class:`~beltarmd.client.Client`, the simulator's fault queryable
  (``beltarm/<arm>/sim/faults``, served by the simulator process that the daemon starts, on its own zenoh
  session), a :class:`StateLog` and the simulator's truth (:class:`~beltarmd.sim.truth.TruthLog`).

The campaign changes the simulator's faults over zenoh while the daemon runs, so the daemon under test
is exactly the one ``beltarmd`` starts, with its own process, threads and real-time settings.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[2]
DEFAULT_CONFIG = REPO / "config" / "beltarm.yaml"
BELTARMD = [sys.executable, "-m", "beltarmd.daemon.main"]

sys.path.insert(0, str(REPO))
from beltarmd.client import Client  # noqa: E402
from beltarmd.io.zenoh_interface import STATE_DTYPE, key  # noqa: E402
from beltarmd.sim.truth import TruthLog, estimate_against_truth  # noqa: E402

MODES = {"DISABLED": 0, "HOLD": 1, "MOVING": 2, "TRACKING": 3, "FAULT": 4}
FLAG_MOTORS_ON, FLAG_REPLY_MISSING = 4, 8


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_certificates(directory: Path, names, servers=(), hosts=("localhost", "127.0.0.1")) -> dict:
    """A CA and one certificate per common name in ``names`` (openssl CLI, RSA 2048, 2 days) in
    ``directory``; ``{"ca": path, name: (certificate, key), ...}``.

    The trust layout of the README: the names in ``servers`` (daemons, routers: what clients connect to)
    get ``hosts`` in their subjectAltName (``servers`` as a dict: ``{name: hosts}``) and may serve and
    connect (extendedKeyUsage serverAuth, clientAuth; keyUsage digitalSignature, keyEncipherment); every
    other certificate is a client's only (clientAuth, digitalSignature, no subjectAltName), so a client checking the name on connect (``verify_name_on_connect``)
    never takes it for the daemon."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)

    def openssl(*args):
        subprocess.run(["openssl", *args], cwd=directory, check=True, capture_output=True)
    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
            "-subj", "/CN=beltarm-test-ca")
    out = {"ca": str(directory / "ca.pem")}
    servers = servers if isinstance(servers, dict) else {name: hosts for name in servers}
    for name in names:
        san = ",".join(f"IP:{h}" if h.replace(".", "").isdigit() or ":" in h else f"DNS:{h}"
                       for h in servers.get(name, ()))
        ext = (f"subjectAltName={san}\nextendedKeyUsage=serverAuth,clientAuth\n"
               "keyUsage=critical,digitalSignature,keyEncipherment\n" if name in servers
               else "extendedKeyUsage=clientAuth\nkeyUsage=critical,digitalSignature\n")
        (directory / f"{name}.ext").write_text(ext)
        openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr",
                "-subj", f"/CN={name}")
        openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
                "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext")
        out[name] = (str(directory / f"{name}.pem"), str(directory / f"{name}.key"))
    return out


def _merge(base: dict, override: dict) -> dict:
    out = dict(base)
    for k, v in override.items():
        out[k] = _merge(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
    return out


def write_config(directory: Path, arm_id: str = "arm1", overrides: dict | None = None,
                 trajectory_dir: Path | None = None) -> Path:
    """A copy of the default description in ``directory`` (paths made absolute) with ``overrides``
    merged in (mappings merge, values replace)."""
    data = yaml.safe_load(DEFAULT_CONFIG.read_text())
    data["arm_id"] = arm_id
    data["robot"]["urdf"] = str(DEFAULT_CONFIG.parent / data["robot"]["urdf"])
    data["control"]["trajectory_dir"] = str(trajectory_dir or DEFAULT_CONFIG.parent / data["control"]["trajectory_dir"])
    data = _merge(data, overrides or {})
    path = Path(directory) / f"beltarm-{arm_id}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


class DaemonProcess:
    """``beltarmd`` in its own process; :meth:`stop` sends SIGTERM (or ``sig``) and returns the exit status."""

    def __init__(self, config: Path, listen=None, connect=None, log_path: Path | None = None, extra_args=()):
        args = [*BELTARMD, "--config", str(config), *extra_args]
        for ep in ([listen] if isinstance(listen, str) else listen or []):
            args += ["--listen", ep]
        for ep in ([connect] if isinstance(connect, str) else connect or []):
            args += ["--connect", ep]
        self.log_path = Path(log_path) if log_path else Path(config).with_suffix(".log")
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(args, stdout=self._log, stderr=subprocess.STDOUT, cwd=REPO,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.returncode = None

    def alive(self) -> bool:
        return self.proc.poll() is None

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self, sig=signal.SIGTERM, timeout_s: float = 10.0) -> int:
        """Signal the daemon, wait for its exit (killed after ``timeout_s``); its exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.returncode = self.proc.returncode
        self._log.close()
        return self.returncode


def connect(endpoint: str, arm_id: str, daemon: DaemonProcess | None = None, wait_s: float = 300.0,
            **kwargs) -> Client:
    """A Client (``kwargs``) of the daemon at ``endpoint``, retried while the daemon starts (a client-mode
    session needs its peer to be there) and is alive; ``wait_s`` only catches a hang (a busy machine takes
    a minute to start one: imports, the FMU, the planner's warm-up)."""
    end = time.monotonic() + wait_s
    while True:
        if daemon is not None and not daemon.alive():
            raise RuntimeError(f"beltarmd exited ({daemon.proc.returncode}):\n{daemon.output()[-3000:]}")
        try:
            return Client(endpoint, arm_id, **{"raise_refused": False, **kwargs})   # scenarios judge refusals
        except Exception:
            if time.monotonic() > end:
                raise
            time.sleep(0.3)


def wait_ready(client: Client, daemon: DaemonProcess | None = None, timeout_s: float = 60.0) -> dict:
    """Poll ``status`` until the daemon answers (its loop runs); the status."""
    end = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < end:
        if daemon is not None and not daemon.alive():
            raise RuntimeError(f"beltarmd exited ({daemon.proc.returncode}):\n{daemon.output()[-3000:]}")
        try:
            status = client.request("status", timeout_s=1.0)
            if status.get("ok") and status["loop"]["ticks"] > 0:
                return status
        except Exception as exc:   # ClientError while it starts
            last = exc
        time.sleep(0.2)
    raise RuntimeError(f"beltarmd did not answer within {timeout_s} s ({last})")


class StateLog:
    """Every state message of an arm, as raw records (decoded on demand with :meth:`array`)."""

    def __init__(self, session, arm_id: str):
        self._chunks: list[bytes] = []
        self._lock = threading.Lock()
        self.recording = True            # before the subscriber: its first sample may come at once
        self._sub = session.declare_subscriber(key(arm_id, "state"), self._on_sample)

    def _on_sample(self, sample):
        if self.recording:
            payload = sample.payload.to_bytes()
            with self._lock:
                self._chunks.append(payload)

    def mark(self) -> int:
        """The number of messages so far (an index for :meth:`array`)."""
        with self._lock:
            return len(self._chunks)

    def array(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        with self._lock:
            chunks = self._chunks[start:stop]
        return np.frombuffer(b"".join(chunks), STATE_DTYPE) if chunks else np.zeros(0, STATE_DTYPE)

    def clear(self) -> None:
        with self._lock:
            self._chunks.clear()

    def close(self) -> None:
        self._sub.undeclare()


class Rig:
    """A daemon on the simulated arm, a client, the simulator's faults and the state log."""

    def __init__(self, workdir: Path, arm_id: str = "arm1", overrides: dict | None = None,
                 trajectory_dir: Path | None = None, name: str = "daemon", extra_args=()):
        self.workdir = Path(workdir)
        self.arm_id = arm_id
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.config_path = write_config(self.workdir, arm_id, overrides, trajectory_dir)
        self.daemon = DaemonProcess(self.config_path, listen=self.endpoint,
                                    log_path=self.workdir / f"{name}-{arm_id}.log", extra_args=extra_args)
        self.client = None
        self.log = None
        self.truth = None
        self._config = None
        try:
            self.client = connect(self.endpoint, arm_id, self.daemon, timeout_s=3.0, client_id="campaign")
            self.ready = wait_ready(self.client, self.daemon)
            self.log = StateLog(self.client.session, arm_id)
            self.truth = TruthLog(self.client.session, arm_id)
        except BaseException:
            self.close()
            raise

    def config(self):
        """The daemon's validated description (``load_config`` of the file it was started with)."""
        if self._config is None:
            from beltarmd.description.config import load_config
            self._config = load_config(self.config_path)
        return self._config

    # ------------------------------------------------------------------ the simulator's faults
    def faults(self, **values) -> dict:
        """Set simulator faults (names of ``beltarmd.sim.faults.Faults``); the faults now."""
        for reply in self.client.session.get(key(self.arm_id, "sim/faults"), payload=json.dumps(values),
                                             timeout=2.0):
            if reply.ok is None:
                raise ValueError(reply.err.payload.to_string())
            return json.loads(reply.ok.payload.to_string())
        raise RuntimeError("the simulator's fault queryable did not answer")

    def clear_faults(self) -> dict:
        return self.faults(drop_fraction=0.0, delay_s=0.0, silent_motors=[], corrupt_fraction=0.0,
                           out_of_range_fraction=0.0, unknown_id_fraction=0.0, bus_off=[], blocked_joint=None)

    # ------------------------------------------------------------------ commands
    def status(self) -> dict:
        """The control process's own status (``fresh``): the scenarios compare counters and states at the
        moments they cause, exact, not the gateway's snapshot of up to ``STATUS_REFRESH_S`` before."""
        return self.client.status(fresh=True)

    def request(self, name: str, **args) -> dict:
        return self.client.request(name, **args)

    def wait_mode(self, mode: str, timeout_s: float = 5.0) -> dict:
        end = time.monotonic() + timeout_s
        while True:
            s = self.status()
            if s["mode"] == mode or time.monotonic() > end:
                return s
            time.sleep(0.02)

    def recover(self) -> dict:
        """Whatever the mode: faults cleared, the arm in HOLD (reset after the damping, enable)."""
        self.clear_faults()
        end = time.monotonic() + 5.0
        while time.monotonic() < end:
            s = self.status()
            if s["mode"] == "HOLD":
                return s
            if s["mode"] == "FAULT":
                self.request("reset")
            elif s["mode"] == "DISABLED":
                self.request("enable")
            elif s["mode"] in ("MOVING", "TRACKING"):
                self.request("disable")
            time.sleep(0.05)
        raise RuntimeError(f"could not bring the arm back to HOLD: {self.status()}")

    # ------------------------------------------------------------------ the plant's truth
    def truth_mark(self) -> int:
        """The number of truth records so far (an index for :meth:`estimate_against_truth`)."""
        return len(self.truth)

    def estimate_against_truth(self, records: np.ndarray, select=None, start: int = 0) -> dict:
        """The state ``records``' joint angles against the truth (records from ``start``) at their stamps."""
        return estimate_against_truth(records, self.truth.arrays(start), select)

    def close(self) -> int | None:
        if self.truth is not None:
            self.truth.close()
            self.truth = None
        if self.log is not None:
            self.log.close()
            self.log = None
        if self.client is not None:
            try:
                self.client.close()
            except Exception:
                pass
            self.client = None
        return self.daemon.stop()


def jitter_figures(records: np.ndarray) -> dict:
    """Jitter percentiles (us) of the ticks in ``records`` (state messages, decimation 1), compute p99."""
    j = records["jitter_us"].astype(float)
    if len(j) == 0:
        return {"n": 0, "p50_us": float("nan"), "p99_us": float("nan"), "p999_us": float("nan"),
                "max_us": float("nan"), "compute_p99_us": float("nan")}
    return {"n": int(len(j)), "p50_us": float(np.percentile(j, 50)), "p99_us": float(np.percentile(j, 99)),
            "p999_us": float(np.percentile(j, 99.9)), "max_us": float(j.max()),
            "compute_p99_us": float(np.percentile(records["compute_us"].astype(float), 99))}
