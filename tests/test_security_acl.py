"""Who may move the arm: mutual TLS + zenoh access control on a running beltarmd (loopback, certificates
made here with the openssl CLI).

An operator (certificate CN "operator") may enable and move the arm; a viewer reads state and status and
may estop, nothing else; a certificate of the same CA with another name gets nothing; a plain TCP session
does not even connect. estop, once sent, holds against later goals until reset.
"""
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

from campaign.harness import (DaemonProcess, connect, free_port, make_certificates, wait_ready,  # noqa: E402
                              write_config)

from beltarmd.client import Client, ClientError  # noqa: E402
from beltarmd.errors import BeltarmError, ConfigError  # noqa: E402

BELTARMCTL = Path(sys.executable).parent / "beltarmctl"


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    d = tmp_path_factory.mktemp("security")
    certs = make_certificates(d / "certs", ["daemon", "operator", "viewer", "stranger"])
    cert, key = certs["daemon"]
    config = write_config(d, "arm1", {"security": {
        "tls": {"root_ca_certificate": certs["ca"], "certificate": cert, "private_key": key},
        "access_control": {"enabled": True, "operators": ["operator"], "viewers": ["viewer"]}}})
    endpoint = f"tls/127.0.0.1:{free_port()}"
    daemon = DaemonProcess(config, listen=endpoint, log_path=d / "daemon.log")
    clients = {}
    try:
        for name in ("operator", "viewer", "stranger"):
            clients[name] = connect(endpoint, "arm1", daemon, timeout_s=1.5, client_id=name,
                                    tls=(certs["ca"], *certs[name]))
        wait_ready(clients["operator"], daemon)
        yield {"endpoint": endpoint, "certs": certs, "daemon": daemon, **clients}
    finally:
        for c in clients.values():
            c.close()
        assert daemon.stop() == 0, daemon.output()[-2000:]


def _states(client, seconds=0.5):
    return list(client.states(seconds))


def test_viewer_reads_state_but_cannot_enable_or_move(secured):
    viewer, operator = secured["viewer"], secured["operator"]
    assert len(_states(viewer)) > 100                       # state flows to a viewer (1 kHz)
    assert viewer.status()["mode"] == "DISABLED"           # and status answers it
    for name, args in (("enable", {}), ("goto", {"joint_angle": [0.2, 0.2, 0.0, 0.0]}), ("reset", {}),
                       ("disable", {})):
        with pytest.raises(ClientError, match="no beltarmd answered"):
            viewer.request(name, **args)
    assert operator.status()["mode"] == "DISABLED"          # nothing the viewer sent took effect


def test_operator_commands_and_viewer_estop_latches(secured):
    viewer, operator = secured["viewer"], secured["operator"]
    assert operator.enable()["ok"]
    reply = operator.goto([0.2, 0.1, 0.0, 0.0])
    assert reply["ok"], reply
    assert viewer.estop()["ok"]                              # stopping is never a privilege
    status = operator.status()
    assert status["mode"] == "FAULT" and status["goal"]["state"] == "aborted"
    refused = operator.goto([0.0, 0.0, 0.0, 0.0])            # a later goal cannot override the estop
    assert not refused["ok"] and "FAULT" in refused["reason"]
    assert not operator.enable()["ok"]
    end = time.monotonic() + 10.0                            # damping_time_s of the loop's ticks (waited for:
    while operator.status()["motors_on"] and time.monotonic() < end:    # a busy machine's loop runs late)
        time.sleep(0.05)
    assert operator.reset()["ok"] and operator.status()["mode"] == "DISABLED"


def test_unknown_certificate_gets_nothing(secured):
    stranger = secured["stranger"]
    assert _states(stranger, 0.5) == []
    for name in ("status", "enable", "estop"):
        with pytest.raises(ClientError):
            stranger.request(name)


def test_plain_tcp_session_cannot_reach_the_daemon(secured):
    port = secured["endpoint"].rsplit(":", 1)[1]
    with pytest.raises(BeltarmError, match="cannot reach a beltarmd"):   # the TLS listener refuses it
        Client(f"tcp/127.0.0.1:{port}", "arm1", timeout_s=1.0, liveliness=False)


def test_beltarmctl_tls_options(secured):
    ca, (cert, key) = secured["certs"]["ca"], secured["certs"]["operator"]
    base = [str(BELTARMCTL), "--connect", secured["endpoint"], "--tls-ca", ca, "--tls-cert", cert, "--tls-key", key]
    out = subprocess.run(base + ["status", "--json"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    assert '"mode"' in out.stdout
    vcert, vkey = secured["certs"]["viewer"]
    out = subprocess.run([str(BELTARMCTL), "--connect", secured["endpoint"], "--tls-ca", ca, "--tls-cert", vcert,
                          "--tls-key", vkey, "--query-timeout", "1", "enable"], capture_output=True, text=True,
                         timeout=30)
    assert out.returncode == 2 and "no beltarmd answered" in out.stderr
    out = subprocess.run([str(BELTARMCTL), "--connect", secured["endpoint"], "--tls-ca", ca, "status"],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "all of --tls-ca" in out.stderr


def test_security_config_is_checked(tmp_path, write_config):
    from beltarmd.description.config import load_config
    path = write_config(lambda d: d.setdefault("security", {}).update(
        {"access_control": {"enabled": True, "operators": ["op"]}}))
    with pytest.raises(ConfigError, match="needs tls"):
        load_config(path)
    path = write_config(lambda d: d.setdefault("security", {}).update({"tls": {"certificate": "x.pem"}}))
    with pytest.raises(ConfigError, match="security.tls.*all of"):
        load_config(path)


def test_tls_endpoints_need_certificates(write_config, tmp_path):
    from beltarmd.description.config import load_config
    from beltarmd.io.zenoh_security import daemon_session_extra
    config = load_config(write_config())
    assert daemon_session_extra(config, ["tcp/127.0.0.1:7447"], []) == {}     # the default: nothing to add
    with pytest.raises(ConfigError, match="needs certificates"):
        daemon_session_extra(config, ["tls/127.0.0.1:7447"], [])
    with pytest.raises(ConfigError, match="needs certificates"):
        Client("tls/127.0.0.1:7447", "arm1")
