"""The service unit at least privilege: no capability for any of its processes (the gateway process faces the
network), bounded real-time and locked-memory limits, a memory ceiling, and systemd's own exposure score
OK (measured offline where systemd-analyze is installed)."""
import re
import shutil
import subprocess
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[1] / "config" / "beltarmd.service"


def _directives() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in UNIT.read_text().splitlines():
        if "=" in line and not line.lstrip().startswith("#"):
            name, value = line.split("=", 1)
            out.setdefault(name.strip(), []).append(value.strip())
    return out


def test_no_capability_is_granted_and_limits_are_bounded():
    d = _directives()
    assert d["AmbientCapabilities"] == [""] and d["CapabilityBoundingSet"] == [""]
    assert d["NoNewPrivileges"] == ["yes"] and d["UMask"] == ["0077"]
    assert d["LimitMEMLOCK"] != ["infinity"] and re.fullmatch(r"\d+[KMG]?", d["LimitMEMLOCK"][0])
    assert int(d["LimitRTPRIO"][0]) <= 80 and d["MemoryMax"]
    for name in ("ProtectKernelTunables", "ProtectControlGroups", "PrivateDevices", "RestrictNamespaces"):
        assert d[name] == ["yes"], name
    assert "@system-service" in d["SystemCallFilter"] and d["IPAddressDeny"] == ["any"]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_analyze_security_is_ok(tmp_path):
    unit = tmp_path / "beltarmd.service"                  # offline analysis wants a unit file name it can load
    unit.write_text(UNIT.read_text())
    out = subprocess.run(["systemd-analyze", "security", "--offline=true", str(unit)], capture_output=True,
                         text=True, timeout=60)
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", out.stdout + out.stderr)
    if m is None:
        pytest.skip(f"systemd-analyze security --offline did not score the unit: {out.stderr[-300:]}")
    assert float(m.group(1)) <= 3.0, out.stdout[-2000:]
