"""Who may move the arm: zenoh mutual TLS and access control for the daemon's session.

Off by default: the daemon then listens on loopback only (``zenoh.listen``: ``tcp/127.0.0.1:7447``).
The config's ``security`` section switches it on:

* ``security.tls`` (root_ca_certificate, certificate, private_key): every endpoint is ``tls/...`` and both
  sides present certificates signed by that CA (mutual TLS). Clients: ``beltarmctl --tls-ca/--tls-cert/
  --tls-key`` or ``Client(tls=(ca, cert, key))``.
* ``security.access_control`` (enabled, operators, viewers): the daemon's session filters what it receives
  and sends (zenoh ACL, default deny, enforced by the daemon itself). Sessions whose certificate common
  name is in ``operators`` may query every key of the arm (enable, goto, run, reset, ...); those in
  ``viewers`` may only subscribe to state and liveliness, query ``status`` and ``list``, and ``estop``:
  stopping the arm is never a privilege. Everyone else gets nothing.

Behind a router (several arms, one ``zenohd``), the ACL sees the direct neighbour's certificate only: the
router enforces the per-arm rules (:func:`fleet_access_control`), and each daemon lists the router's common
name among its ``operators``.
"""
from __future__ import annotations

import ipaddress
import logging
from pathlib import Path

from ..errors import ConfigError

log = logging.getLogger("beltarmd")

COMMAND_MESSAGES = ["query", "reply", "declare_queryable"]
READ_MESSAGES = ["put", "declare_subscriber", "liveliness_token", "declare_liveliness_subscriber",
                 "liveliness_query", "reply", "query", "declare_queryable"]
ALL_MESSAGES = sorted(set(COMMAND_MESSAGES) | set(READ_MESSAGES) | {"delete"})
NOBODY = "<none>"          # a subject needs at least one name; no certificate carries this one


def _arm_rules(arm_id: str, operators, viewers, daemons=()) -> dict:
    """Rules, subjects and policies of one arm, their ids suffixed with the arm id (so arms merge)."""
    prefix = f"beltarm/{arm_id}"
    read_keys = [f"{prefix}/state", f"{prefix}/alive", f"{prefix}/status", f"{prefix}/list",
                 f"{prefix}/sim/truth", f"{prefix}/client/*"]
    operators, viewers, daemons = list(operators), list(viewers), list(daemons)
    rules = [
        {"id": f"read-{arm_id}", "permission": "allow", "flows": ["egress", "ingress"], "messages": READ_MESSAGES,
         "key_exprs": read_keys},
        {"id": f"estop-{arm_id}", "permission": "allow", "flows": ["egress", "ingress"],
         "messages": COMMAND_MESSAGES, "key_exprs": [f"{prefix}/estop"]},
        {"id": f"command-{arm_id}", "permission": "allow", "flows": ["egress", "ingress"],
         "messages": COMMAND_MESSAGES, "key_exprs": [f"{prefix}/**"]},
    ]
    subjects = [
        {"id": f"operators-{arm_id}", "cert_common_names": operators or [NOBODY]},
        {"id": f"readers-{arm_id}", "cert_common_names": sorted(set(operators) | set(viewers)) or [NOBODY]},
    ]
    policies = [
        {"rules": [f"command-{arm_id}"], "subjects": [f"operators-{arm_id}"]},
        {"rules": [f"read-{arm_id}", f"estop-{arm_id}"], "subjects": [f"readers-{arm_id}"]},
    ]
    if daemons:    # a router: the arm's daemon may publish, declare and answer everything of its arm
        rules.append({"id": f"daemon-{arm_id}", "permission": "allow", "flows": ["egress", "ingress"],
                      "messages": ALL_MESSAGES, "key_exprs": [f"{prefix}/**"]})
        subjects.append({"id": f"daemons-{arm_id}", "cert_common_names": daemons})
        policies.append({"rules": [f"daemon-{arm_id}"], "subjects": [f"daemons-{arm_id}"]})
    return {"rules": rules, "subjects": subjects, "policies": policies}


def access_control(arm_id: str, operators: list[str], viewers: list[str]) -> dict:
    """The zenoh 1.x ``access_control`` block of one daemon (default deny)."""
    return {"enabled": True, "default_permission": "deny", **_arm_rules(arm_id, operators, viewers)}


def fleet_access_control(arms: dict[str, dict]) -> dict:
    """The ``access_control`` block of a router in front of several arms: ``{arm_id: {"operators": [...],
    "viewers": [...], "daemons": [CN of that arm's daemon]}}``; the rules of each arm apply to it only."""
    out = {"enabled": True, "default_permission": "deny", "rules": [], "subjects": [], "policies": []}
    for arm_id, who in arms.items():
        part = _arm_rules(arm_id, who.get("operators", ()), who.get("viewers", ()), who.get("daemons", ()))
        for k in ("rules", "subjects", "policies"):
            out[k] += part[k]
    return out


def tls_link(root_ca_certificate: str, certificate: str, private_key: str) -> dict:
    """``transport/link/tls``: mutual TLS with one certificate for listening and connecting."""
    for what, path in (("root CA certificate", root_ca_certificate), ("certificate", certificate),
                       ("private key", private_key)):
        if not Path(path).is_file():
            raise ConfigError(f"TLS {what} {path!r}: no such file")
    return {
        "root_ca_certificate": str(root_ca_certificate),
        "enable_mtls": True,
        "listen_certificate": str(certificate),
        "listen_private_key": str(private_key),
        "connect_certificate": str(certificate),
        "connect_private_key": str(private_key),
        "verify_name_on_connect": False,
    }


def check_endpoints(endpoints, tls: bool, what: str) -> None:
    """With TLS every endpoint must be ``tls/...``; without it none may be (it would not connect)."""
    for ep in endpoints:
        if tls and not ep.startswith("tls/"):
            raise ConfigError(f"{what}: endpoint {ep!r} is not tls/...: with security.tls every endpoint is TLS")
        if not tls and ep.startswith("tls/"):
            raise ConfigError(f"{what}: endpoint {ep!r} needs certificates (security.tls, or --tls-ca/--tls-cert/"
                              f"--tls-key for a client)")


def _is_loopback(endpoint: str) -> bool:
    host = endpoint.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def daemon_session_extra(config, listen, connect) -> dict:
    """The zenoh config entries (path -> value) the ``security`` section asks for; checks the endpoints.

    ``listen``/``connect``: the endpoints the session will use. Listening beyond loopback without TLS
    and access control is allowed but logged as a warning.
    """
    section = config["security"]
    tls, acl = section["tls"], section["access_control"]
    base = Path(config.path).parent
    extra = {}
    if tls["certificate"]:
        paths = [str((base / tls[k]).resolve()) for k in ("root_ca_certificate", "certificate", "private_key")]
        extra["transport/link/tls"] = tls_link(*paths)
    check_endpoints(list(listen) + list(connect), bool(extra), "security")
    if acl["enabled"]:
        extra["access_control"] = access_control(config.arm_id, acl["operators"], acl["viewers"])
    elif any(not _is_loopback(ep) for ep in listen):
        log.warning("listening on %s without security.access_control: anyone who reaches it may move the arm",
                    ", ".join(ep for ep in listen if not _is_loopback(ep)))
    return extra
