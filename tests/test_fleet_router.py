"""Several arms behind one router: two daemons (arm ids "left" and "right", each on its own simulated arm,
each its own process) connect to a zenoh session in router mode opened here (the stand-in for zenohd),
with mutual TLS on tls/127.0.0.1 and per-arm access control enforced by the router.

``beltarmctl --arm ID`` through the router reaches each; the operator of one arm cannot command the other;
a viewer reads both and commands neither.
"""
import itertools
import json
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

from campaign.harness import (DaemonProcess, connect, free_port, make_certificates, wait_ready,  # noqa: E402
                              write_config)

from beltarmd.client import ClientError  # noqa: E402
from beltarmd.description.config import load_config  # noqa: E402
from beltarmd.plant import ensure_fmu  # noqa: E402
from beltarmd.io.zenoh_interface import session_config  # noqa: E402
from beltarmd.io.zenoh_security import fleet_access_control, tls_link  # noqa: E402

BELTARMCTL = Path(sys.executable).parent / "beltarmctl"
ARMS = {"left": "op-left", "right": "op-right"}


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    d = tmp_path_factory.mktemp("fleet")
    certs = make_certificates(d / "certs", ["router", "daemon-left", "daemon-right", "op-left", "op-right", "viewer"],
                              servers=["router"])
    endpoint = f"tls/127.0.0.1:{free_port()}"
    acl = fleet_access_control({arm: {"operators": [op], "viewers": ["viewer"], "daemons": [f"daemon-{arm}"]}
                                for arm, op in ARMS.items()})
    router = zenoh.open(session_config({"mode": "router", "listen": [endpoint], "connect": []}, extra={
        "transport/link/tls": tls_link(certs["ca"], *certs["router"]), "access_control": acl}))
    daemons, clients = {}, {}
    try:
        for arm in ARMS:
            cert, key = certs[f"daemon-{arm}"]
            config = write_config(d, arm, {
                "zenoh": {"mode": "client", "listen": [], "connect": [endpoint]},
                "security": {"tls": {"root_ca_certificate": certs["ca"], "certificate": cert, "private_key": key},
                             # behind the router the daemon's neighbour is the router: it checks the callers
                             "access_control": {"enabled": True, "routers": ["router"]}}})
            ensure_fmu(load_config(config))       # built once here, not by two daemons at the same time
            daemons[arm] = DaemonProcess(config, log_path=d / f"{arm}.log")
        for name in ("op-left", "op-right", "viewer"):
            for arm in ARMS:
                clients[name, arm] = connect(endpoint, arm, timeout_s=1.5, client_id=f"{name}-{arm}",
                                             tls=(certs["ca"], *certs[name]))
        for arm, op in ARMS.items():
            wait_ready(clients[op, arm], daemons[arm])
        yield {"endpoint": endpoint, "certs": certs, "clients": clients, "daemons": daemons}
    finally:
        for c in clients.values():
            c.close()
        codes = {arm: p.stop() for arm, p in daemons.items()}
        router.close()
        assert codes == {arm: 0 for arm in ARMS}, {arm: p.output()[-1500:] for arm, p in daemons.items()}


def _ctl(fleet, who, arm, *command):
    ca, (cert, key) = fleet["certs"]["ca"], fleet["certs"][who]
    return subprocess.run([str(BELTARMCTL), "--connect", fleet["endpoint"], "--arm", arm, "--tls-ca", ca,
                           "--tls-cert", cert, "--tls-key", key, "--query-timeout", "1.5", *command],
                          capture_output=True, text=True, timeout=60)


def test_beltarmctl_reaches_each_arm_through_the_router(fleet):
    for arm in ARMS:
        out = _ctl(fleet, "viewer", arm, "status", "--json")
        assert out.returncode == 0, out.stderr
        assert json.loads(out.stdout.strip().splitlines()[-1])["mode"] == "DISABLED"
    out = _ctl(fleet, "op-left", "left", "enable")
    assert out.returncode == 0 and "HOLD" in out.stdout, out.stderr
    clients = fleet["clients"]
    assert clients["viewer", "left"].status()["arm_id"] == "left"
    assert clients["viewer", "right"].status()["arm_id"] == "right"
    assert clients["viewer", "right"].status()["mode"] == "DISABLED"     # each daemon has its own arm


def test_acl_is_per_arm(fleet):
    clients = fleet["clients"]
    out = _ctl(fleet, "op-left", "right", "enable")          # the left arm's operator, the right arm
    assert out.returncode == 2 and "no beltarmd answered" in out.stderr
    assert clients["viewer", "right"].status()["mode"] == "DISABLED"
    with pytest.raises(ClientError):
        clients["viewer", "left"].request("goto", joint_angle=[0.1, 0.0, 0.0, 0.0])
    assert clients["op-right", "right"].enable()["ok"]
    reply = clients["op-right", "right"].goto([0.2, 0.1, 0.0, 0.0], wait=True, timeout_s=10)
    assert reply["state"] == "reached", reply
    left = clients["viewer", "left"].status()
    assert left["goal"] is None and max(abs(q) for q in left["joint_angle"]) < 0.02   # the left arm did not move
    stream = clients["viewer", "right"].states(10.0)               # 51 of them, however fast the viewer reads
    states = list(itertools.islice(stream, 51))
    stream.close()
    assert len(states) == 51 and abs(states[-1]["joint_angle"][0] - 0.2) < 0.02
    assert clients["viewer", "left"].estop()["ok"]           # estop is open to every authorised client
    assert clients["viewer", "left"].status()["mode"] == "FAULT"
    assert clients["viewer", "right"].status()["mode"] == "HOLD"
