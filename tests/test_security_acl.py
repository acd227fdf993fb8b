"""Who may move the arm: mutual TLS + zenoh access control on a running beltarmd (loopback, certificates
made here with the openssl CLI, the README's layout: only the daemon's certificate names the host).

An operator (certificate CN "operator") may enable and move the arm; a viewer reads state and status and
may estop, nothing else; a certificate of the same CA with another name gets nothing; a plain TCP session
does not even connect. estop, once sent, holds against later goals until reset.

The attacks of issue 17, each refused: a viewer answering queries (a queryable on status/estop), publishing
fake state and truth, declaring a token under an operator's name (to keep a dead-man goal alive); another
operator doing the same; a same-CA certificate listening as the daemon.
"""
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

from campaign.harness import (DaemonProcess, connect, free_port, make_certificates, wait_ready,  # noqa: E402
                              write_config)

from beltarmd.client import Client, ClientError  # noqa: E402
from beltarmd.errors import BeltarmError, ConfigError  # noqa: E402
from beltarmd.io.zenoh_interface import STATE_DTYPE, key, session_config  # noqa: E402
from beltarmd.io.zenoh_security import tls_link  # noqa: E402
from beltarmd.sim.truth import truth_key  # noqa: E402

BELTARMCTL = Path(sys.executable).parent / "beltarmctl"


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    d = tmp_path_factory.mktemp("security")
    certs = make_certificates(d / "certs", ["daemon", "operator", "operator2", "viewer", "stranger", "other-arm"],
                              servers={"daemon": ("localhost", "127.0.0.1"), "other-arm": ("arm2.example",)})
    cert, private_key = certs["daemon"]
    config = write_config(d, "arm1", {"security": {
        "tls": {"root_ca_certificate": certs["ca"], "certificate": cert, "private_key": private_key},
        "access_control": {"enabled": True, "operators": ["operator", "operator2"], "viewers": ["viewer"]}}})
    endpoint = f"tls/127.0.0.1:{free_port()}"
    daemon = DaemonProcess(config, listen=endpoint, log_path=d / "daemon.log")
    clients = {}
    try:
        for name in ("operator", "operator2", "viewer", "stranger"):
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
    _reset(operator)                                         # after damping_time_s, reset clears it


def _reset(operator, timeout_s=10.0):
    """``reset`` once the FAULT's damping is over (refused before); DISABLED then."""
    end = time.monotonic() + timeout_s
    while not (reply := operator.reset())["ok"] and time.monotonic() < end:
        time.sleep(0.1)
    assert reply["ok"] and operator.status()["mode"] == "DISABLED", reply


def _enable(operator, timeout_s=10.0):
    end = time.monotonic() + timeout_s
    while operator.status()["mode"] in ("MOVING", "TRACKING") and time.monotonic() < end:
        time.sleep(0.05)                        # a stop under way ends in HOLD
    if operator.status()["mode"] == "FAULT":
        _reset(operator)
    if operator.status()["mode"] == "DISABLED":
        assert operator.enable()["ok"]
    assert operator.status()["mode"] == "HOLD"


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


# ------------------------------------------------------------------------------------------ the attacks
def _session(secured, who):
    """A raw zenoh session with ``who``'s certificate (an attacker need not use our Client)."""
    return zenoh.open(session_config({"mode": "client", "listen": [], "connect": [secured["endpoint"]]}, extra={
        "transport/link/tls": tls_link(secured["certs"]["ca"], *secured["certs"][who])}))


def test_viewer_cannot_answer_the_operators_queries(secured):
    operator = secured["operator"]
    asked = []

    def fake(query):
        asked.append(str(query.key_expr))
        query.reply(query.key_expr, '{"ok": false, "mode": "FAKE", "reason": "answered by the viewer"}')
    attacker = _session(secured, "viewer")
    fakes = [attacker.declare_queryable(key("arm1", name), fake) for name in ("status", "estop", "goto")]
    try:
        time.sleep(0.5)
        _enable(operator)
        for _ in range(5):                      # the daemon's replies only: a second replier would raise
            assert operator.status()["mode"] == "HOLD"
        assert operator.estop()["ok"]
        assert operator.status()["mode"] == "FAULT"
    finally:
        for q in fakes:
            q.undeclare()
        attacker.close()
    assert asked == []                          # the daemon never routed a query to the viewer's queryable
    _reset(operator)


def test_viewer_cannot_publish_fake_state_or_truth(secured):
    operator = secured["operator"]
    fake = np.zeros(1, STATE_DTYPE)
    fake["mode"], fake["seq"] = 4, 4242424242
    fake = fake.tobytes()
    received = {"state": [], "truth": []}
    subs = [operator.session.declare_subscriber(key("arm1", "state"),
                                                lambda s: received["state"].append(s.payload.to_bytes())),
            operator.session.declare_subscriber(truth_key("arm1"),
                                                lambda s: received["truth"].append(s.payload.to_bytes()))]
    attacker = _session(secured, "viewer")
    state_pub = attacker.declare_publisher(key("arm1", "state"))
    truth_pub = attacker.declare_publisher(truth_key("arm1"))
    try:
        time.sleep(0.3)
        for _ in range(300):
            state_pub.put(fake)
            truth_pub.put(b"fake truth")
            time.sleep(0.002)
    finally:
        for e in (state_pub, truth_pub, *subs):
            e.undeclare()
        attacker.close()
    assert len(received["state"]) > 100 and len(received["truth"]) > 10     # the daemon's flow on
    assert fake not in received["state"] and b"fake truth" not in received["truth"]


def test_viewer_or_other_operator_cannot_keep_an_operators_deadman_goal_alive(secured):
    operator = secured["operator"]
    _enable(operator)
    mover = Client(secured["endpoint"], "arm1", timeout_s=1.5, client_id="mover",
                   tls=(secured["certs"]["ca"], *secured["certs"]["operator"]))
    assert mover.token_name == "operator/mover"
    forgers = [_session(secured, who) for who in ("viewer", "operator2")]
    tokens = [s.liveliness().declare_token(key("arm1", f"client/{mover.token_name}")) for s in forgers]
    try:
        far = [1.2, 1.0, -0.5, 0.4]
        reply = mover.goto(far, deadman=True)
        assert reply["ok"], reply
        time.sleep(0.3)
        assert operator.status()["goal"]["state"] == "moving"
        mover.close()                           # its token goes; the forged ones were never let in
        end = time.monotonic() + 5.0
        while (goal := operator.status()["goal"])["state"] == "moving" and time.monotonic() < end:
            time.sleep(0.05)
        assert goal["state"] == "aborted" and "operator/mover is gone" in goal["reason"], goal
    finally:
        for t in tokens:
            t.undeclare()
        for s in forgers:
            s.close()


def test_fire_and_forget_goal_outlives_its_client(secured):
    operator = secured["operator"]
    _enable(operator)
    sender = Client(secured["endpoint"], "arm1", timeout_s=1.5, client_id="sender",
                    tls=(secured["certs"]["ca"], *secured["certs"]["operator"]))
    target = [0.3, 0.2, 0.0, 0.0]
    reply = sender.goto(target)                 # no wait, no deadman: the goal is the daemon's now
    sender.close()
    assert reply["ok"], reply
    goal = operator.wait_goal(reply["goal_id"], reply["duration_s"] + 5.0)
    assert goal["state"] == "reached", goal


def test_wildcard_requests_of_a_viewer_get_nothing(secured):
    operator = secured["operator"]
    assert operator.disable()["ok"]
    attacker = _session(secured, "viewer")
    try:
        replies = list(attacker.get("beltarm/arm1/*", timeout=1.0))    # would reach enable, goto, ...
        got = []
        sub = attacker.declare_subscriber("beltarm/**", lambda s: got.append(str(s.key_expr)))
        time.sleep(0.3)
        sub.undeclare()
    finally:
        attacker.close()
    assert [r for r in replies if r.ok is not None] == [] and got == []
    assert operator.status()["mode"] == "DISABLED"


@pytest.mark.parametrize("posing_as", ["viewer", "other-arm"])
def test_same_ca_certificate_cannot_pose_as_the_daemon(secured, posing_as):
    """A listener with another certificate of the CA that an operator is directed to (a wrong --connect,
    DNS, ARP): a client's (no server use, no host name) or another daemon's (a server, another host name).
    The operator's TLS refuses it: the daemon's name is checked on connect."""
    asked = []
    endpoint = f"tls/127.0.0.1:{free_port()}"
    rogue = zenoh.open(session_config({"mode": "peer", "listen": [endpoint], "connect": []}, extra={
        "transport/link/tls": tls_link(secured["certs"]["ca"], *secured["certs"][posing_as])}))
    q = rogue.declare_queryable(key("arm1", "estop"),
                                lambda query: (asked.append(1), query.reply(query.key_expr, '{"ok": true}')))
    try:
        with pytest.raises(ClientError, match="cannot reach"):
            Client(endpoint, "arm1", timeout_s=1.0, tls=(secured["certs"]["ca"], *secured["certs"]["operator"])).estop()
    finally:
        q.undeclare()
        rogue.close()
    assert asked == []


def test_a_second_replier_is_an_error_even_without_access_control():
    """Defence in depth: two queryables answering one key (no ACL here) make the Client raise."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    base = {"mode": "peer", "listen": [endpoint], "connect": []}
    a = zenoh.open(session_config(base))
    b = zenoh.open(session_config({"mode": "client", "listen": [], "connect": [endpoint]}))
    qa = a.declare_queryable(key("x", "status"), lambda q: q.reply(q.key_expr, '{"ok": true, "mode": "HOLD"}'))
    client = Client(endpoint, "x", timeout_s=1.0, liveliness=False)
    try:
        assert client.status()["mode"] == "HOLD"                 # one replier: its answer
        qb = b.declare_queryable(key("x", "status"), lambda q: q.reply(q.key_expr, '{"ok": true, "mode": "FAULT"}'))
        time.sleep(0.3)
        with pytest.raises(ClientError, match="2 repliers answered"):
            client.status()
        qb.undeclare()
    finally:
        client.close()
        qa.undeclare()
        b.close()
        a.close()


def test_acl_names_must_be_key_chunks():
    from beltarmd.io.zenoh_security import access_control
    for bad in ("op/x", "op*", "", "two words"):
        with pytest.raises(ConfigError, match="cannot name a client"):
            access_control("arm1", [bad], [])
    acl = access_control("arm1", ["op"], ["v"])
    ingress = {(m, k) for r in acl["rules"] if r["flows"] == ["ingress"] for m in r["messages"] for k in r["key_exprs"]}
    assert ("liveliness_token", "beltarm/arm1/client/op/**") in ingress
    assert not any(m in ("put", "reply", "declare_queryable") for m, _ in ingress)    # nobody publishes or serves
