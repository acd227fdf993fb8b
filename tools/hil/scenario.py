"""Full scenario inside the VM: the daemon and the simulated motors as two processes on real SocketCAN.

    beltarm sim --config config/beltarm-vcan.yaml --interface socketcan --channels vcan0 vcan1 --zenoh
    beltarmd --config config/beltarm-vcan.yaml

Both use the default two-bus layout (motors 1-2 on can0 = vcan0, 3-4 on can1 = vcan1). Through zenoh, with
the client that beltarmctl is built on (``beltarmd.client.Client``, in this process: each Python start
costs 10-60 s under emulation), the scenario enables the arm, moves it to a goal, tracks a library
trajectory (the first one the daemon accepts), then makes one motor stop answering by dropping its
replies on the wire (tools/hil/wire.py), checks the safe stop (FAULT in time, motors off after the
damping), resets, enables again and disables (with ``--cli`` it also checks ``beltarmctl status --json``,
the command-line contract) and last sends the daemon SIGTERM. Beside the commands it records ``beltarm/<arm>/state`` and
judges the loop from it: ticks, the measured rate, the share of ticks with every reply in time, the
fault timing (tools/hil/scenario_checks.py).

Start-up is the expensive part under emulation, so the two processes are started first and the
scenario's own heavy imports (numpy, zenoh) overlap theirs; the effective configuration comes as JSON
from the host (tools/hil/runner.py writes SHARED/config.json), so no Pinocchio is loaded here.

Run by tools/hil/inside.sh (HIL_SHARED, HIL_RUN_ID, HIL_CHANNELS); the daemon's, the simulator's and
beltarmctl's output go to daemon.log, sim.log and ctl.log in the shared folder.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from verdict import StepFailed, Verdict
from wire import check_links

REPO = Path(__file__).resolve().parents[2]
BIN = REPO / ".venv" / "bin"
DEFAULT_CONFIG = REPO / "config" / "beltarm-vcan.yaml"
CONFIG_JSON = "config.json"   # written by the runner on the host: {"path": ..., "data": {...}}
TRAJECTORY_NPZ = "hil_trajectory.npz"  # planned by the runner at the loop's period, from GOAL to TRAJECTORY_END
GOAL_RAD = [0.4, -0.3, 0.3, 0.5]
TRAJECTORY_END_RAD = [-0.2, 0.3, -0.3, 0.0]
TRAJECTORY_S = 1.0
MAX_RMS_MRAD = 25.0          # tracking bounds at the least (the runner raises them to 3x the lock-step run's)
MAX_FINAL_MRAD = 20.0
STOP_TIMEOUT_S = 30.0         # SIGTERM to exit, judged only not to hang (as the campaign's SIGTERM scenarios,
                              # which judge the motors off within 2 s): under emulation the gateway's and
                              # the planner's processes take seconds to end (7-10 s in all, in the guest)


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="default: config/beltarm-vcan.yaml")
    p.add_argument("--goal", type=float, nargs=4, default=GOAL_RAD, metavar="Q",
                   help=f"goto target, joint angles in rad (default {' '.join(map(str, GOAL_RAD))})")
    p.add_argument("--trajectory", help="trajectory to track, library name or file (default: SHARED/"
                                        f"{TRAJECTORY_NPZ} when the runner planned it, else the first of the "
                                        "daemon's library that it accepts)")
    p.add_argument("--fault-motor", default="m3", help="the motor whose replies are dropped (default m3)")
    p.add_argument("--max-rms-mrad", type=float, default=MAX_RMS_MRAD,
                   help=f"tracking rms bound (default {MAX_RMS_MRAD:g} mrad; the runner passes its own)")
    p.add_argument("--max-final-mrad", type=float, default=MAX_FINAL_MRAD,
                   help=f"tracking final error bound (default {MAX_FINAL_MRAD:g} mrad; the runner passes its own)")
    p.add_argument("--cli", action="store_true",
                   help="also check beltarmctl status --json (one more Python start: 20-80 s under emulation)")
    p.add_argument("--min-in-time", type=float, default=None,
                   help="ticks with every reply in time, percent of the ticks with the motors on (default: "
                        "100 x (1 - safety.max_reply_loss_fraction), the daemon's own fault bound)")
    return p.parse_args()


def effective_config(path: Path, shared: Path) -> dict:
    """The validated config as a dict: the host's JSON of it when it is of this file, else loaded here."""
    written = shared / CONFIG_JSON
    if written.exists():
        payload = json.loads(written.read_text())
        if Path(payload["path"]) == path.resolve():
            return payload["data"]
    from beltarmd.description.config import load_config  # Pinocchio: tens of seconds under emulation
    return json.loads(json.dumps(load_config(path).to_dict(), default=str))


def check_config(cfg: dict, path: Path, channels: list[str], fault_motor: str) -> dict:
    for name, bus in cfg["buses"].items():
        if bus["interface"] != "socketcan" or bus["channel"] not in channels:
            raise StepFailed(f"{path}: bus {name} is {bus['interface']} {bus['channel']}, "
                             f"expected socketcan on one of {channels}")
    if not cfg["zenoh"]["listen"]:
        raise StepFailed(f"{path}: zenoh.listen is empty; the client needs an endpoint")
    if fault_motor not in [m["name"] for m in cfg["motors"]]:
        raise StepFailed(f"--fault-motor {fault_motor}: the motors are {[m['name'] for m in cfg['motors']]}")
    return {"rate_hz": cfg["control"]["rate_hz"], "buses": {n: b["channel"] for n, b in cfg["buses"].items()},
            "endpoint": cfg["zenoh"]["listen"][0], "arm_id": cfg["arm_id"]}


class ArmProcesses:
    """The simulated motors and the daemon, each its own process with its log in the shared folder."""

    def __init__(self, config_path: Path, cfg: dict, shared: Path):
        channels = [b["channel"] for b in cfg["buses"].values()]
        # The simulated motors stand for hardware that answers within microseconds: in the VM they get a
        # real-time priority just below the daemon's loop (config control.realtime_priority), as beltarmd
        # gives its own simulator, above the daemon's other threads (p - 10) and the scenario's.
        # Only the motors' thread (beltarm sim --realtime-priority), kept off the loop's core as beltarmd keeps
        # its own; no zenoh (the scenario judges the daemon's state, not the simulator's truth): under
        # emulation the guest's CPU is what the simulated motors' replies wait for.
        priority = cfg["control"]["realtime_priority"]
        cpus = sorted(os.sched_getaffinity(0))
        loop_cpu = cpus[-1] if cfg["control"]["cpu"] < 0 else cfg["control"]["cpu"]   # as realtime.loop_core
        self.sim_cpus = [c for c in cpus if c != loop_cpu] or cpus
        self.commands = {
            "sim": [str(BIN / "beltarm"), "sim", "--config", str(config_path), "--interface", "socketcan",
                    "--channels", *channels, "--realtime-priority", str(max(0, priority - 1))],
            "daemon": [str(BIN / "beltarmd"), "--config", str(config_path)],
        }
        self.shared = shared
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self) -> dict:
        for name, cmd in self.commands.items():  # both start up at once
            log = open(self.shared / f"{name}.log", "w")
            log.write(f"$ {' '.join(cmd)}\n")
            log.flush()
            pin = (lambda: os.sched_setaffinity(0, self.sim_cpus)) if name == "sim" else None
            self.procs[name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO, preexec_fn=pin)
        return {name: proc.pid for name, proc in self.procs.items()}

    def cpu_use(self) -> dict:
        """Each process's threads: CPU seconds since it started and the share of one core, busiest first
        (/proc/PID/task/TID/stat), and the guest's load average: where the guest's time went."""
        tick = os.sysconf("SC_CLK_TCK")
        uptime_s = float(Path("/proc/uptime").read_text().split()[0])
        figures = {"loadavg": Path("/proc/loadavg").read_text().split()[:3]}
        for name, proc in self.procs.items():
            threads = []
            for task in Path(f"/proc/{proc.pid}/task").glob("*"):
                try:
                    fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
                    comm = (task / "comm").read_text().strip()
                except OSError:
                    continue
                cpu_s = (int(fields[11]) + int(fields[12])) / tick
                alive_s = max(uptime_s - int(fields[19]) / tick, 1e-3)
                threads.append((comm, round(cpu_s, 2), round(100.0 * cpu_s / alive_s, 1)))
            threads.sort(key=lambda t: -t[1])
            figures[name] = {"cpu_s": round(sum(t[1] for t in threads), 2), "threads": threads[:6]}
        return figures

    def check_alive(self) -> None:
        for name, proc in self.procs.items():
            if proc.poll() is not None:
                log = (self.shared / f"{name}.log").read_text(errors="replace").strip().splitlines()
                raise StepFailed(f"{name} exited with {proc.returncode}: " + " | ".join(log[-8:]))

    def stop(self) -> dict:
        """SIGTERM, the daemon first (safe stop, exit 0), then the simulator."""
        figures = {}
        for name in ("daemon", "sim"):
            proc = self.procs.get(name)
            if proc is None:
                continue
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            try:
                rc = proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                raise StepFailed(f"{name} still running {STOP_TIMEOUT_S:.0f} s after SIGTERM") from None
            figures[f"{name}_exit"], figures[f"{name}_stop_s"] = rc, round(time.monotonic() - t0, 2)
            if rc != 0 and not (name == "sim" and rc == -signal.SIGTERM):
                raise StepFailed(f"{name} exited {rc} on SIGTERM")
        return figures

    def kill(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def main() -> int:
    args = parse_args()
    verdict = Verdict.from_env("full")
    shared = Path(os.environ["HIL_SHARED"])
    if args.trajectory is None and (shared / TRAJECTORY_NPZ).exists():
        args.trajectory = str(shared / TRAJECTORY_NPZ)
    channels = os.environ.get("HIL_CHANNELS", "vcan0 vcan1").split()
    procs, checks = None, None

    def step(name: str, run) -> bool:
        with verdict.step(name) as fig:
            fig.update(run() or {})
        return verdict.data["steps"][-1]["ok"]

    cfg: dict = {}

    def load() -> dict:
        cfg.update(effective_config(args.config, shared))
        return check_config(cfg, args.config, channels, args.fault_motor)

    try:
        ok = step("vcan links", lambda: check_links(channels, shared))
        ok = ok and step("config", load)
        if ok:
            procs = ArmProcesses(args.config, cfg, shared)
            ok = step("processes started", procs.start)
        if ok:
            import scenario_checks  # numpy, zenoh, beltarmd.client: imported while the processes start
            checks = scenario_checks.ArmChecks(args, cfg, shared, procs.check_alive)
            ok = step("daemon up, state flowing", checks.connect)
        # Steps after a failed blocking one (connect, enable) would only fail again; the rest go on.
        if ok and step("enable", checks.enable):
            passed = step("goto", checks.goto)       # a check after a failed one starts from HOLD again
            passed = step("track trajectory", lambda: checks.track(after_failure=not passed))
            passed = step("fault: motor stops answering", lambda: checks.fault(after_failure=not passed))
            step("reset, enable, disable", checks.recover)
        if checks is not None and checks.client is not None:
            if args.cli:
                step("beltarmctl status --json", checks.cli_status)
            step("loop figures", checks.loop_figures)
        if procs is not None and procs.procs:
            step("CPU use", procs.cpu_use)
            step("SIGTERM", procs.stop)
    finally:
        if checks is not None:
            checks.close()
        if procs is not None:
            procs.kill()
    summary = checks.summary() if checks is not None else f"{len(cfg.get('buses', {}))} buses, not started"
    return verdict.finish(summary)


if __name__ == "__main__":
    sys.exit(main())
