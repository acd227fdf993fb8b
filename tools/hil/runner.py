"""Host side of ``tools/hil-vcan``: provision, boot the VM, run a scenario in it, judge its verdict.

1. Provision (tools/hil/provision.py): qemu, kmod, busybox-static, Debian's kernel with vcan, virtme-ng.
2. Boot that kernel with virtme-run under pure emulation (TCG, ``--disable-kvm``: the CPU has no vmx/svm
   and qemu hangs with KVM), the host's file system as the guest's root, read-only except a fresh shared
   folder (``--rwdir``).
3. In the guest, tools/hil/inside.sh brings up vcan0 and vcan1 and runs the scenario with the project's
   ``.venv`` python; the scenario writes ``verdict.json`` into the shared folder step by step.
4. Outside, the verdict is read and judged (virtme-run's own exit status is not: it is 255 on success).
   The run passes when the verdict belongs to this run, finished, and every step held, all within the
   time budget. The last line printed is the summary; the exit status is 0 only when the run passed.

The guest's console goes to SHARED/console.log; the shared folder is kept when the run fails (or --keep).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import secrets
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import provision
import verdict as verdict_file
from beltarmd.errors import BeltarmError

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
SMOKE = HERE / "smoke.py"
FULL = HERE / "scenario.py"
VCAN_CONFIG = REPO / "config" / "beltarm-vcan.yaml"
DAEMON_FILES = (REPO / "beltarmd" / "daemon" / "main.py", REPO / "beltarmd" / "cli" / "beltarmctl.py")
KERNEL_LINE = re.compile(r"^\[\s*\d+\.\d+\]")  # "[    1.234567] ..." printk lines


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="tools/hil-vcan",
        description="Hardware-in-the-loop over real SocketCAN (vcan0, vcan1) in a VM booting Debian's kernel.",
        epilog="Arguments after '--' go to the scenario (e.g. -- --round-trips 5000 for the smoke scenario).")
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--smoke", action="store_true",
                       help="the smoke scenario: python-can round trips between processes on vcan0 and vcan1")
    which.add_argument("--scenario", type=Path, metavar="FILE",
                       help="another guest-side scenario script (default: tools/hil/scenario.py, the daemon "
                            "end to end, once beltarmd's daemon exists; the smoke scenario before)")
    parser.add_argument("--budget", type=float, default=600.0, metavar="S",
                        help="the whole run, provisioning included, must finish within S seconds (default 600; a busy host slows the emulated guest 2-5x)")
    parser.add_argument("--cpus", type=int, default=2, help="guest CPUs (default 2)")
    parser.add_argument("--memory", default="2G", help="guest memory (default 2G)")
    parser.add_argument("--keep", action="store_true", help="keep the shared folder (verdict, logs) on success too")
    parser.add_argument("--verbose", action="store_true", help="also echo the guest kernel's log lines")
    args, rest = parser.parse_known_args(argv)
    if rest and rest[0] == "--":
        rest = rest[1:]
    elif rest:
        parser.error(f"unrecognized arguments: {' '.join(rest)} (scenario arguments go after '--')")
    args.scenario_args = rest
    return args


def choose_scenario(args: argparse.Namespace) -> tuple[Path, str]:
    """(scenario script, label for the summary)."""
    if args.smoke:
        return SMOKE, "HIL vcan smoke"
    if args.scenario:
        path = args.scenario.resolve()
        if not path.is_file():
            raise SystemExit(f"hil-vcan: scenario {args.scenario} not found")
        return path, f"HIL vcan {path.stem}"
    missing = [str(p.relative_to(REPO)) for p in DAEMON_FILES if not p.exists()]
    if missing:
        print(f"hil-vcan: the daemon is not there yet ({', '.join(missing)} missing): "
              f"running the smoke scenario instead of the full one", flush=True)
        return SMOKE, "HIL vcan smoke"
    return FULL, "HIL vcan"


HIL_CONFIG = "beltarm-hil.yaml"  # in the shared folder: config/beltarm-vcan.yaml, runs also from that folder


def prepare_full(shared: Path) -> list[str]:
    """Host-side preparation of the full scenario: FMU built, effective config written, trajectory planned.
    Returns the scenario's arguments for them (``--config SHARED/beltarm-hil.yaml``).

    The guest sees the repository read-only, so the FMU (build/fmu/) and the simulated arm's library
    (build/simhost/) must exist before the VM starts; the
    config goes as JSON into the shared folder so that the scenario needs no Pinocchio to read it. The
    daemon tracks only trajectories planned at its loop period, and the library's are at 1 ms, so a
    trajectory at the VM's period is planned here (``beltarm plan``, a second natively), into the shared
    folder, which the config the guest's daemon runs (``beltarm-hil.yaml`` there: config/beltarm-vcan.yaml
    plus that folder in ``control.extra_trajectory_dirs``) lets ``run`` name.
    """
    import scenario
    from beltarmd.description.config import load_config
    from beltarmd.plant import ensure_fmu
    hil_config = shared / HIL_CONFIG
    hil_config.write_text(f"# written by tools/hil/runner.py: {VCAN_CONFIG.relative_to(REPO)}, and `run` may name the\n"
                          f"# trajectory planned into this folder\nextends: {json.dumps(str(VCAN_CONFIG))}\n"
                          f"control:\n  extra_trajectory_dirs: [\".\"]\n"
                          # the guest's /tmp is read-only and the shared folder 9p: no Unix socket there
                          f"zenoh:\n  listen: [\"tcp/127.0.0.1:7447\"]\n")
    config = load_config(hil_config)
    print(f"hil-vcan: plant FMU {ensure_fmu(config).relative_to(REPO)}", flush=True)
    from beltarmd.sim.host import library_path        # the simulated arm, built here (the guest cannot write)
    print(f"hil-vcan: simulated arm {library_path().relative_to(REPO)}", flush=True)
    (shared / scenario.CONFIG_JSON).write_text(json.dumps({"path": str(config.path), "data": config.to_dict()},
                                                          default=str))
    dt = config.control.period_s
    cmd = [str(REPO / ".venv" / "bin" / "beltarm"), "plan", "--config", str(VCAN_CONFIG), "--quiet", "--json",
           "--q0", *map(str, scenario.GOAL_RAD), "--qf", *map(str, scenario.TRAJECTORY_END_RAD),
           "--tf", str(scenario.TRAJECTORY_S), "--dt", f"{dt:g}", "--output", str(shared / scenario.TRAJECTORY_NPZ)]
    proc = subprocess.run(cmd, text=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    if proc.returncode != 0:
        raise provision.ProvisionError(f"planning the HIL trajectory failed: {' '.join(cmd)}\n{proc.stdout[-800:]}")
    print(f"hil-vcan: trajectory {scenario.TRAJECTORY_NPZ} planned at dt {dt:g} s: "
          f"{proc.stdout.strip().splitlines()[-1]}", flush=True)
    return ["--config", str(hil_config), *tracking_bounds(shared / scenario.TRAJECTORY_NPZ)]


LOCK_STEP_FACTOR = 3.0   # the guest's tracking bounds: this many times the same trajectory's lock-step errors


def tracking_bounds(trajectory: Path) -> list[str]:
    """The guest's tracking bounds from this run's lock-step co-simulation of the same trajectory at the
    same rate (``beltarm cosim``, here on the host): LOCK_STEP_FACTOR times its rms and final errors, at
    least the scenario's defaults. Under emulation the guest's loop misses deadlines and some replies
    come late; what it tracks is judged against what the law gives on time, not against a fixed figure."""
    import scenario
    cmd = [str(REPO / ".venv" / "bin" / "beltarm"), "cosim", "--config", str(VCAN_CONFIG),
           "--trajectory", str(trajectory), "--json"]
    proc = subprocess.run(cmd, text=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    if proc.returncode != 0:
        raise provision.ProvisionError(f"the lock-step run of the HIL trajectory failed: {' '.join(cmd)}\n"
                                       f"{proc.stdout[-800:]}")
    figures = json.loads(proc.stdout.strip().splitlines()[-1])
    rms, final = figures["rms_error_rad"] * 1e3, figures["final_error_rad"] * 1e3
    max_rms = max(scenario.MAX_RMS_MRAD, LOCK_STEP_FACTOR * rms)
    max_final = max(scenario.MAX_FINAL_MRAD, LOCK_STEP_FACTOR * final)
    print(f"hil-vcan: lock-step at the same rate ({figures['feedback']}): rms {rms:.1f} mrad, final {final:.1f} "
          f"mrad; the guest's bounds {max_rms:.1f} / {max_final:.1f} mrad ({LOCK_STEP_FACTOR:g}x, at least "
          f"{scenario.MAX_RMS_MRAD:g} / {scenario.MAX_FINAL_MRAD:g})", flush=True)
    return ["--max-rms-mrad", f"{max_rms:.2f}", "--max-final-mrad", f"{max_final:.2f}"]


def boot(virtme: Path, kernel: str, shared: Path, run_id: str, scenario: Path, scenario_args: list[str],
         args: argparse.Namespace, timeout_s: float) -> dict:
    """Run the scenario in a VM; stream the guest's lines. Returns timings and how virtme-run ended."""
    inside = ["sh", str(HERE / "inside.sh"), str(REPO), str(shared), run_id, str(scenario), *scenario_args]
    cmd = [str(virtme), "--kimg", kernel, "--mods", "auto", "--disable-kvm", "--memory", args.memory,
           "--cpus", str(args.cpus), "--show-boot-console", "--rwdir", str(shared),
           "--script-sh", shlex.join(inside)]
    start = time.monotonic()
    timing = {"guest_ready_s": None, "timed_out": False}
    with open(shared / "console.log", "w") as log:
        # Its own session so that a timeout kills qemu with it; stdin closed (it is the script's stdin).
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True, errors="replace", start_new_session=True, cwd=REPO)
        killer = threading.Timer(timeout_s, _kill_group, (proc, timing))
        killer.start()
        try:
            for line in proc.stdout:
                log.write(line)
                if timing["guest_ready_s"] is None and line.startswith("hil: guest ready"):
                    timing["guest_ready_s"] = time.monotonic() - start
                if args.verbose or not KERNEL_LINE.match(line):
                    print(f"  | {line.rstrip()}", flush=True)
            proc.wait()
        finally:
            killer.cancel()
            if proc.poll() is None:
                _kill_group(proc, timing)
            _end_group(proc)      # whatever virtme-run left running (a qemu still emulating: 2 cores busy)
    timing["vm_s"] = time.monotonic() - start
    timing["virtme_status"] = proc.returncode
    return timing


def _end_group(proc: subprocess.Popen) -> None:
    """Kill what is left of virtme-run's process group and wait until none of it runs."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        return
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)


def _kill_group(proc: subprocess.Popen, timing: dict) -> None:
    """Stop virtme-run and the qemu it started (its own process group)."""
    timing["timed_out"] = True
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    start = time.monotonic()
    scenario, label = choose_scenario(args)
    shared = Path(tempfile.mkdtemp(prefix="hil-vcan-"))
    try:
        kernel, virtme = provision.provision()
        if scenario == FULL and "--config" not in args.scenario_args:
            args.scenario_args = [*prepare_full(shared), *args.scenario_args]
        elif scenario == FULL:
            prepare_full(shared)
    except (provision.ProvisionError, BeltarmError) as exc:
        shutil.rmtree(shared, ignore_errors=True)
        print(f"hil-vcan: setup failed: {exc}", file=sys.stderr)
        print(f"{label}: setup failed: FAILED")
        return 1
    provision_s = time.monotonic() - start
    shown = scenario.relative_to(REPO) if scenario.is_relative_to(REPO) else scenario
    print(f"hil-vcan: kernel {kernel}, {virtme}; setup {provision_s:.1f} s; scenario {shown}", flush=True)

    run_id = secrets.token_hex(8)
    timing = boot(virtme, kernel, shared, run_id, scenario, args.scenario_args, args,
                  timeout_s=max(10.0, args.budget - (time.monotonic() - start)))
    total_s = time.monotonic() - start

    data, problems = verdict_file.check(shared, run_id)
    if timing["timed_out"]:
        problems.insert(0, f"the VM was stopped at the time budget ({args.budget:.0f} s in all)")
    elif total_s > args.budget:
        problems.append(f"took {total_s:.0f} s, over the {args.budget:.0f} s budget")
    for step in (data or {}).get("steps", []):
        print(f"hil-vcan: {'ok    ' if step['ok'] else 'FAILED'} {step['name']} ({step['seconds']:.1f} s)"
              f"{'' if step['ok'] else ': ' + step['detail']}")
    for problem in problems:
        print(f"hil-vcan: problem: {problem}")
    boot_s = timing["guest_ready_s"]
    print(f"hil-vcan: setup {provision_s:.1f} s, guest ready after {boot_s:.1f} s, " if boot_s is not None
          else f"hil-vcan: setup {provision_s:.1f} s, guest never got ready, ", end="")
    print(f"VM {timing['vm_s']:.1f} s (virtme-run status {timing['virtme_status']}, not judged), "
          f"total {total_s:.1f} s")
    if problems or args.keep:
        print(f"hil-vcan: verdict and console log kept in {shared}")
    else:
        shutil.rmtree(shared, ignore_errors=True)

    summary = (data or {}).get("summary") or "no summary"
    times = f"boot {boot_s:.0f} s, total {total_s:.0f} s" if boot_s is not None else f"total {total_s:.0f} s"
    print(f"{label}: {summary}; {times}: {'ok' if not problems else 'FAILED'}")
    return 0 if not problems else 1


if __name__ == "__main__":
    sys.exit(main())
