"""Who may move the arm: zenoh mutual TLS and access control for the daemon's session.

With ``security.tls`` set, every endpoint is ``tls/...`` and both sides present certificates signed by
the configured CA (mutual TLS). With ``security.access_control.enabled``, the daemon's session filters
what it receives and sends (zenoh ACL, enforced by the daemon itself): clients whose certificate common
name is in ``operators`` may query the command keys (enable, goto, run, estop, ...); those in ``viewers``
may only subscribe to state and liveliness. Everyone else gets nothing. ``estop`` is open to every
authorised client (viewers included): stopping the arm is never a privilege.
"""
from __future__ import annotations

COMMAND_MESSAGES = ["query", "reply", "declare_queryable"]
READ_MESSAGES = ["put", "declare_subscriber", "liveliness_token", "declare_liveliness_subscriber",
                 "liveliness_query", "reply", "query"]


def access_control(arm_id: str, operators: list[str], viewers: list[str]) -> dict:
    """The zenoh 1.x ``access_control`` block for one arm (default deny)."""
    prefix = f"beltarm/{arm_id}"
    read_keys = [f"{prefix}/state", f"{prefix}/alive", f"{prefix}/status", f"{prefix}/list",
                 f"{prefix}/sim/truth"]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {"id": "read", "permission": "allow", "flows": ["egress", "ingress"], "messages": READ_MESSAGES,
             "key_exprs": read_keys},
            {"id": "estop", "permission": "allow", "flows": ["egress", "ingress"], "messages": COMMAND_MESSAGES,
             "key_exprs": [f"{prefix}/estop"]},
            {"id": "command", "permission": "allow", "flows": ["egress", "ingress"],
             "messages": COMMAND_MESSAGES, "key_exprs": [f"{prefix}/**"]},
        ],
        "subjects": [
            {"id": "operators", "cert_common_names": list(operators) or ["<none>"]},
            {"id": "readers", "cert_common_names": sorted(set(operators) | set(viewers)) or ["<none>"]},
        ],
        "policies": [
            {"rules": ["command"], "subjects": ["operators"]},
            {"rules": ["read", "estop"], "subjects": ["readers"]},
        ],
    }


def tls_link(root_ca_certificate: str, certificate: str, private_key: str) -> dict:
    """``transport/link/tls``: mutual TLS with one certificate for listening and connecting."""
    return {
        "root_ca_certificate": root_ca_certificate,
        "enable_mtls": True,
        "listen_certificate": certificate,
        "listen_private_key": private_key,
        "connect_certificate": certificate,
        "connect_private_key": private_key,
        "verify_name_on_connect": False,
    }
