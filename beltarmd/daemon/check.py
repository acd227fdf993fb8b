"""``beltarmd check [--config FILE] [--json] [--print-config]``: validate a configuration without starting.

Checks: the description loads (schema, belt graph, URDF); every bus's worst-case load fits
(``beltarmd.io.can.busload``: refused above ``can.load_max_fraction``, warned above
``can.load_warn_fraction``); each motor type's position and velocity ranges cover what the motor reaches
within the joint limits and velocity limits (mu = S theta), else its replies would saturate; the
simulator's fault settings name configured buses; whether the motors need a calibration (real buses,
unknown simulated encoder offsets) and ``calibration.file`` matches (else a warning: enable would be
refused, ``beltarmd calibrate``); that ``control.recording_dir``, ``control.trajectory_dir`` and
``control.extra_trajectory_dirs`` are none of ``/`` and the system directories (:data:`SYSTEM_DIRS`, or inside
:data:`SYSTEM_TREES`) and, where they exist, not writable by group or others (someone else could plant a
trajectory the arm runs, or a symlink where a recording goes). It prints, per motor, the values to enter in the
motor's firmware menu (the MIT protocol carries no scale: the flash must hold the description's ranges).

``--json`` prints ``{"config": path, "arm_id": ..., "rate_hz": ..., "buses": [{"name", "bitrate",
"frames_per_tick", "load", "load_nominal", "motors"}], "motors": [{"name", "bus", "can_id", "type",
"reach_rad", "p_range", "reach_rad_s", "v_range", "firmware", "reply_bytes", "firmware_settings": [[menu key,
setting, value], ...]}], "calibration": {"needed", "file", "refusal"}, "warnings": [...], "errors": [...],
"ok": bool}``
(``load``: the worst-case fraction). ``--print-config`` prints the effective configuration (defaults filled
in, paths absolute, absent optional values left out) as YAML that loads back as the same description. Exit status: 0 ok (warnings allowed), 1 refused, 2 the configuration does not load.
"""
from __future__ import annotations

import argparse
import json
import os
import stat
import sys
from pathlib import Path

import numpy as np
import yaml

from ..cli.common import closed_pipe_quiet
from ..description.calibration import calibration_needed, read_calibration
from ..description.firmware import DERIVED_KEYS, FIRMWARE_VARIANTS, firmware_settings, motor_reach
from ..errors import BeltarmError


SYSTEM_DIRS = frozenset(map(Path, (
    "/", "/bin", "/boot", "/dev", "/etc", "/home", "/lib", "/lib32", "/lib64", "/media", "/mnt", "/opt", "/proc",
    "/root", "/run", "/sbin", "/srv", "/sys", "/tmp", "/usr", "/var", "/var/lib", "/var/log", "/var/tmp",
    "/var/cache", "/var/spool", "/usr/local", "/usr/share", "/usr/local/share")))
SYSTEM_TREES = tuple(map(Path, ("/bin", "/boot", "/dev", "/etc", "/lib", "/lib32", "/lib64", "/proc", "/sbin",
                                "/sys", "/usr/bin", "/usr/lib", "/usr/sbin", "/usr/include")))


def directory_problem(what: str, path) -> str | None:
    """Why ``path`` (resolved) must not be the ``what`` directory, or None."""
    path = Path(path)
    if path in SYSTEM_DIRS or any(path.is_relative_to(tree) for tree in SYSTEM_TREES):
        return f"{what}: {path} is a system directory; give a directory of the arm's own"
    try:
        st = os.stat(path)
    except OSError:
        return None                   # missing: nothing can be read or written there yet
    if stat.S_ISDIR(st.st_mode) and st.st_mode & 0o022:
        return (f"{what}: {path} is writable by {'others' if st.st_mode & 0o002 else 'its group'} (mode "
                f"{stat.S_IMODE(st.st_mode):04o}); chmod go-w it or give another")
    return None


def check_config(config) -> dict:
    """The report of ``beltarmd check`` for a loaded config (see the module docstring)."""
    from ..io.can.busload import BusLoadError, bus_loads, check_bus_load

    report = {"config": str(config.path), "arm_id": config.arm_id, "rate_hz": config.control.rate_hz,
              "buses": [], "motors": [], "warnings": [], "errors": []}
    for b in bus_loads(config):
        report["buses"].append({"name": b.name, "bitrate": b.bitrate, "frames_per_tick": b.frames_per_tick,
                                "load": b.load, "load_nominal": b.load_nominal, "motors": list(b.motors)})
    try:
        report["warnings"] += check_bus_load(config)
    except BusLoadError as exc:
        report["errors"].append(str(exc))
    reach_p, reach_v = motor_reach(config)
    for i, m in enumerate(config.motors):
        t = config.motor_types[m.type]
        report["motors"].append({"name": m.name, "bus": m.bus, "can_id": m.can_id, "type": m.type,
                                 "reach_rad": float(reach_p[i]), "p_range": list(t.p_range),
                                 "reach_rad_s": float(reach_v[i]), "v_range": list(t.v_range),
                                 "firmware": t.firmware, "reply_bytes": t.reply_bytes,
                                 "firmware_settings": [list(r) for r in firmware_settings(
                                     t, m.can_id, config.can.reply_can_id)]})
        if FIRMWARE_VARIANTS[t.firmware].flash_ranges and m.can_id > 127:
            report["errors"].append(f"motor {m['name']}: CAN id {m['can_id']} is beyond the 0..127 the {t['firmware']} "
                                    f"firmware's menu accepts")
        if reach_p[i] > min(-t.p_range[0], t.p_range[1]):
            report["errors"].append(
                f"motor {m.name} ({m.type}) turns up to {reach_p[i]:.2f} rad within the joint limits, beyond "
                f"its position range {list(t.p_range)}: its replies would saturate. Remedy: a motor type with a wider "
                f"p_range (motor_types), or narrower control.joint_lower_rad/joint_upper_rad")
        if reach_v[i] > min(-t.v_range[0], t.v_range[1]):
            report["warnings"].append(
                f"motor {m.name} may turn at up to {reach_v[i]:.1f} rad/s at control.max_velocity_rad_s, "
                f"beyond its velocity range {list(t.v_range)}")
    calibration = read_calibration(config)
    report["calibration"] = {"needed": calibration_needed(config),
                             "file": None if config.calibration_file is None else str(config.calibration_file),
                             "refusal": calibration.refusal}
    if calibration.refusal is not None:
        report["warnings"].append(f"enable will be refused: {calibration.refusal}")
    unknown = sorted(set(config.sim.faults.bus_off) - set(config.buses))
    if unknown:
        report["errors"].append(f"sim.faults.bus_off: unknown bus(es) {unknown}; buses are {list(config.buses)}")
    for what, path in ([("control.recording_dir", config.recording_dir), ("control.trajectory_dir", config.trajectory_dir)]
                       + [(f"control.extra_trajectory_dirs[{i}]", d) for i, d in enumerate(config.extra_trajectory_dirs)]):
        problem = directory_problem(what, path)
        if problem:
            report["errors"].append(problem)
    from ..io.zenoh_security import _is_loopback
    open_listen = [ep for ep in config.zenoh.listen if not _is_loopback(ep)]
    if open_listen and not config.security.access_control.enabled:
        (report["warnings"] if config.security.allow_open else report["errors"]).append(
            f"zenoh.listen {open_listen} is beyond loopback without security.access_control: anyone who reaches "
            f"it could move the arm" + ("" if config.security.allow_open else
                                        "; set up security.tls and access_control, or security.allow_open: true"))
    report["ok"] = not report["errors"]
    return report


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="beltarmd check", description="validate a configuration without starting")
    p.add_argument("--config", help="arm description YAML (default: config/beltarm.yaml)")
    p.add_argument("--json", action="store_true", help="print the report as one JSON line")
    p.add_argument("--print-config", action="store_true", help="print the effective configuration as YAML")
    return p


def _without_absent(value):
    """The data without the keys whose value is None (absent: the loader fills them in again)."""
    if isinstance(value, dict):
        return {k: _without_absent(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_without_absent(v) for v in value]
    return value


def effective_config_yaml(config) -> str:
    """The effective configuration (defaults filled in, paths absolute) as YAML that loads back to the
    same description; absent optional values are left out rather than written as null."""
    data = config.to_dict()
    data["motor_types"] = {name: {k: v for k, v in t.items() if k not in DERIVED_KEYS}
                           for name, t in data["motor_types"].items()}
    control = data["control"] = dict(data["control"])   # paths relative to the config: absolute (load anywhere)
    control["recording_dir"] = str(config.recording_dir)
    control["extra_trajectory_dirs"] = [str(d) for d in config.extra_trajectory_dirs]
    return yaml.safe_dump(_without_absent(data), sort_keys=False, default_flow_style=None)


@closed_pipe_quiet
def main(argv=None) -> int:
    """Entry point of ``beltarmd check``; returns the exit status (0 ok, 1 refused, 2 does not load)."""
    from ..description.config import load_config

    args = build_parser().parse_args(sys.argv[1:] if argv is None else list(argv))
    try:
        config = load_config(args.config)
    except BeltarmError as exc:
        if args.json:
            print(json.dumps({"config": args.config, "ok": False, "errors": [str(exc)], "warnings": [],
                              "buses": [], "motors": []}))
        print(f"error: {exc}", file=sys.stderr)
        return 2
    report = check_config(config)
    if args.print_config:
        print(effective_config_yaml(config), end="")
    if args.json:
        print(json.dumps(report))
    elif not args.print_config:
        print(f"{report['config']}: arm {report['arm_id']}, {report['rate_hz']:g} Hz")
        for b in report["buses"]:
            print(f"  bus {b['name']}: {b['bitrate'] / 1e6:g} Mbit/s, {', '.join(b['motors']) or 'no motors'}, "
                  f"{b['frames_per_tick']} frames per tick, load {100 * b['load_nominal']:.1f} % "
                  f"(worst case {100 * b['load']:.1f} %)")
        print("  firmware settings to enter in each motor's menu (bgkatz: serial terminal, 'esc', 's' setup,"
              " then key + value + Enter; values act after a power cycle):")
        for m in report["motors"]:
            print(f"    {m['name']} ({m['type']}, firmware {m['firmware']}, {m['reply_bytes']}-byte replies): "
                  + ", ".join(f"{key} {name} = {value}" for key, name, value in m["firmware_settings"]))
    for w in report["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    for e in report["errors"]:
        print(f"error: {e}", file=sys.stderr)
    if not args.json and not args.print_config:
        print("ok" if report["ok"] else "refused")
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
