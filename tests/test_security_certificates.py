"""Certificates from the right CA but made for another purpose: no extendedKeyUsage, keyUsage keyCertSign
only, a client's certificate as the daemon's. The daemon refuses to serve with a certificate that lacks
serverAuth; the client library refuses to present one that lacks clientAuth or digitalSignature."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

from campaign.harness import free_port, make_certificates, write_config  # noqa: E402

from beltarmd.client import Client  # noqa: E402
from beltarmd.description.config import load_config  # noqa: E402
from beltarmd.errors import ConfigError  # noqa: E402
from beltarmd.io.zenoh_security import (CLIENT_AUTH, SERVER_AUTH, certificate_usage,  # noqa: E402
                                        check_certificate_usage, daemon_session_extra)


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    d = tmp_path_factory.mktemp("certs")
    out = make_certificates(d, ["daemon", "operator"], servers={"daemon": ("localhost", "127.0.0.1")})

    def rogue(name: str, ext: str) -> tuple[str, str]:
        """Signed by the same CA, with ``ext`` as its extensions (CN=operator: an operator's name)."""
        (d / f"{name}.ext").write_text(ext)
        subprocess.run(["openssl", "req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out",
                        f"{name}.csr", "-subj", "/CN=operator"], cwd=d, check=True, capture_output=True)
        subprocess.run(["openssl", "x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
                        "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext"],
                       cwd=d, check=True, capture_output=True)
        return str(d / f"{name}.pem"), str(d / f"{name}.key")
    out["no_eku"] = rogue("no_eku", "basicConstraints=CA:FALSE\n")
    out["cert_sign_only"] = rogue("cert_sign_only", "extendedKeyUsage=clientAuth\nkeyUsage=keyCertSign\n")
    out["server_only"] = rogue("server_only", "extendedKeyUsage=serverAuth\nsubjectAltName=IP:127.0.0.1\n")
    out["dir"] = d
    return out


def test_the_recipe_makes_what_is_checked(certs):
    eku, ku = certificate_usage(certs["daemon"][0])
    assert {CLIENT_AUTH, SERVER_AUTH} <= eku and "digitalSignature" in ku
    eku, ku = certificate_usage(certs["operator"][0])
    assert eku == {CLIENT_AUTH} and ku == {"digitalSignature"}
    check_certificate_usage(certs["daemon"][0], server=True)
    check_certificate_usage(certs["operator"][0])


@pytest.mark.parametrize("which, why", [("no_eku", "no extendedKeyUsage"), ("cert_sign_only", "lacks digitalSignature"),
                                        ("server_only", "lacks clientAuth")])
def test_a_client_certificate_made_for_another_purpose_is_not_presented(certs, which, why):
    with pytest.raises(ConfigError, match=why):
        Client(f"tls/127.0.0.1:{free_port()}", tls=(certs["ca"], *certs[which]), timeout_s=0.5)


@pytest.mark.parametrize("which", ["operator", "no_eku", "cert_sign_only"])
def test_the_daemon_refuses_to_serve_with_a_certificate_without_server_auth(certs, tmp_path, which):
    cert, key = certs[which]
    path = write_config(tmp_path, "arm1", {"security": {
        "tls": {"root_ca_certificate": certs["ca"], "certificate": cert, "private_key": key},
        "access_control": {"enabled": True, "operators": ["operator"], "viewers": []}}})
    config = load_config(path)
    with pytest.raises(ConfigError, match="serverAuth|digitalSignature"):
        daemon_session_extra(config, [f"tls/127.0.0.1:{free_port()}"], [])


def test_the_daemon_serves_with_its_own(certs, tmp_path):
    cert, key = certs["daemon"]
    path = write_config(tmp_path, "arm1", {"security": {
        "tls": {"root_ca_certificate": certs["ca"], "certificate": cert, "private_key": key},
        "access_control": {"enabled": True, "operators": ["operator"], "viewers": []}}})
    extra = daemon_session_extra(load_config(path), [f"tls/127.0.0.1:{free_port()}"], [])
    assert extra["transport/link/tls"]["listen_certificate"] == cert


@pytest.mark.xfail(strict=True, reason="zenoh's TLS layer checks a client's chain, not its key usages, and the "
                                       "daemon never sees the certificate: the CA's issuing policy is the gate")
def test_a_same_ca_certificate_without_client_auth_gets_no_operator_rights(certs, tmp_path):
    import zenoh

    from campaign.harness import DaemonProcess, connect, wait_ready
    from beltarmd.io.zenoh_interface import key, session_config
    cert, private_key = certs["daemon"]
    config = write_config(tmp_path, "arm1", {"security": {
        "tls": {"root_ca_certificate": certs["ca"], "certificate": cert, "private_key": private_key},
        "access_control": {"enabled": True, "operators": ["operator"], "viewers": []}}})
    endpoint = f"tls/127.0.0.1:{free_port()}"
    daemon = DaemonProcess(config, listen=endpoint, log_path=tmp_path / "daemon.log")
    try:
        wait_ready(connect(endpoint, "arm1", daemon, timeout_s=1.5, client_id="op",
                           tls=(certs["ca"], *certs["operator"])), daemon)
        rogue, rogue_key = certs["no_eku"]           # CN=operator, no extendedKeyUsage: presented by hand
        tls = {"root_ca_certificate": certs["ca"], "enable_mtls": True, "connect_certificate": rogue,
               "connect_private_key": rogue_key, "verify_name_on_connect": True}
        section = {"mode": "client", "listen": [], "connect": [endpoint], "multicast_scouting": False}
        with zenoh.open(session_config(section, extra={"transport/link/tls": tls})) as session:
            replies = [r for r in session.get(key("arm1", "enable"), timeout=3.0) if r.ok is not None]
        assert replies == []
    finally:
        daemon.stop()
