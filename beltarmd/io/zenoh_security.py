"""Who may move the arm: zenoh mutual TLS and access control for the daemon's session.

Off by default: the daemon then listens on ``local``, a Unix socket only its user reaches (``zenoh.listen``;
``beltarmd.io.zenoh_interface.local_socket``).
The config's ``security`` section switches it on:

* ``security.tls`` (root_ca_certificate, certificate, private_key): every endpoint is ``tls/...`` and both
  sides present certificates signed by that CA (mutual TLS). Clients: ``beltarmctl --tls-ca/--tls-cert/
  --tls-key`` or ``Client(tls=(ca, cert, key))``. Whoever connects checks that the certificate it is shown
  names the endpoint's host (subjectAltName; ``verify_name_on_connect``). The layout: the CA gives a
  subjectAltName (and the serverAuth usage) only to daemons and routers; client certificates carry no
  host name (clientAuth only), so no client certificate can pose as the daemon.
* ``security.access_control`` (enabled, operators, viewers, routers): the daemon's session filters what it
  receives and sends (zenoh ACL, default deny, enforced by the daemon itself). Least privilege
  (:func:`_arm_rules`): viewers only consume (subscribe to state and truth, query ``status``/``list``,
  watch ``alive``, and ``estop``: stopping the arm is never a privilege); operators also query the
  command keys and declare their liveliness tokens under ``client/<their CN>/`` only. Nobody but the
  daemon declares queryables, replies, publishes state/truth or declares ``alive``. Everyone else gets
  nothing.

Behind a router (several arms, one ``zenohd``), the ACL sees the direct neighbour's certificate only: the
router enforces the per-arm rules (:func:`fleet_access_control`, where each arm's daemon is the
``daemons`` subject), and each daemon lists the router's common name among its ``routers``.
"""
from __future__ import annotations

import ipaddress
import logging
import re
from pathlib import Path

from ..errors import ConfigError

log = logging.getLogger("beltarmd")

# What each role may do, per key of ``beltarm/<arm_id>`` (zenoh 1.x ACL: a rule allows its ``messages`` on
# its ``key_exprs`` in a ``flow``; ``ingress`` is what the session receives FROM the subject, ``egress`` what
# it sends TO the subject; a key expression a client uses must be included in a rule's to match it).
STREAMS = ("state", "sim/truth")                      # published by the daemon (or its simulator) only
READER_QUERIES = ("status", "goal", "list", "estop")          # stopping the arm is never a privilege
COMMAND_QUERIES = ("enable", "disable", "reset", "goto", "run", "record", "sim/faults")
ALIVE = "alive"                                       # the daemon's liveliness token
CLIENT_TOKENS = "client/**"                           # clients' tokens: ``client/<common name>/<id>``
NOBODY = "<none>"          # a subject needs at least one name; no certificate carries this one
_NOT_IN_A_CHUNK = re.compile(r"[/*$?#\s]")


def _rule(rule_id: str, flow: str, messages, keys) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": list(messages),
            "key_exprs": list(keys)}


def _check_names(what: str, names) -> list[str]:
    names = list(names)
    for name in names:
        if not isinstance(name, str) or not name or _NOT_IN_A_CHUNK.search(name):
            raise ConfigError(f"security.access_control.{what}: {name!r} cannot name a client: a certificate "
                              f"common name here must be non-empty, without '/', '*', '$', '?', '#' or spaces "
                              f"(it becomes the key chunk of the client's token client/<name>/...)")
    return names


def certificate_common_name(path) -> str:
    """The subject common name of a PEM certificate (the name an ACL knows its holder by)."""
    import ssl
    try:    # CPython's own certificate decoder (the ssl module's, as its tests use it): no extra package
        subject = ssl._ssl._test_decode_cert(str(path))["subject"]
    except (OSError, ssl.SSLError, KeyError) as exc:
        raise ConfigError(f"TLS certificate {str(path)!r}: cannot read its subject ({exc})") from None
    for rdn in subject:
        for name, value in rdn:
            if name == "commonName":
                return value
    raise ConfigError(f"TLS certificate {str(path)!r} has no subject common name (CN)")


def _arm_rules(arm_id: str, operators, viewers, daemons=(), routers=(), simulators=()) -> dict:
    """Rules, subjects and policies of one arm, their ids suffixed with the arm id (so arms merge).

    * readers (operators and viewers): send subscriptions to ``state``/``sim/truth``, queries of
      :data:`READER_QUERIES`, liveliness subscriptions/queries of ``alive``; receive the publications,
      replies and the ``alive`` token. Nothing they publish, declare as queryable or reply is let in.
    * operators: also the queries of :data:`COMMAND_QUERIES`, and liveliness tokens under
      ``client/<their own common name>/**`` only (the dead-man stop).
    * ``daemons`` (a router's ACL: the arm's daemon behind it): the only ones whose queryables, replies,
      publications and ``alive`` token are let in; they are sent the queries and the clients' tokens.
    * ``routers`` (a daemon's ACL behind a router): the router forwards its clients' queries, subscriptions
      and tokens (it enforces the per-client rules itself) and is sent what the daemon publishes.
    """
    p = f"beltarm/{arm_id}"

    def keys(names):
        return [f"{p}/{n}" for n in names]
    operators = _check_names("operators", operators)
    viewers = _check_names("viewers", viewers)
    daemons, routers = list(daemons), list(routers)
    queries = READER_QUERIES + COMMAND_QUERIES
    a = arm_id
    rules = [
        _rule(f"read-subscribe-{a}", "ingress", ["declare_subscriber"], keys(STREAMS)),
        _rule(f"read-query-{a}", "ingress", ["query"], keys(READER_QUERIES)),
        _rule(f"read-alive-{a}", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], keys([ALIVE])),
        _rule(f"read-receive-{a}", "egress", ["put"], keys(STREAMS)),
        _rule(f"read-replies-{a}", "egress", ["reply", "declare_queryable"], keys(READER_QUERIES)),
        _rule(f"read-alive-token-{a}", "egress", ["liveliness_token"], keys([ALIVE])),
        _rule(f"command-query-{a}", "ingress", ["query"], keys(COMMAND_QUERIES)),
        _rule(f"command-replies-{a}", "egress", ["reply", "declare_queryable"], keys(COMMAND_QUERIES)),
    ]
    subjects = [
        {"id": f"operators-{a}", "cert_common_names": operators or [NOBODY]},
        {"id": f"readers-{a}", "cert_common_names": sorted(set(operators) | set(viewers)) or [NOBODY]},
    ]
    policies = [
        {"rules": [f"read-subscribe-{a}", f"read-query-{a}", f"read-alive-{a}", f"read-receive-{a}",
                   f"read-replies-{a}", f"read-alive-token-{a}"], "subjects": [f"readers-{a}"]},
        {"rules": [f"command-query-{a}", f"command-replies-{a}"], "subjects": [f"operators-{a}"]},
    ]
    for i, cn in enumerate(operators):     # each operator's tokens under its own name only
        rules.append(_rule(f"client-token-{a}-{i}", "ingress", ["liveliness_token"], keys([f"client/{cn}/**"])))
        subjects.append({"id": f"operator-{a}-{i}", "cert_common_names": [cn]})
        policies.append({"rules": [f"client-token-{a}-{i}"], "subjects": [f"operator-{a}-{i}"]})
    if daemons:
        rules += [
            _rule(f"daemon-serve-{a}", "ingress", ["declare_queryable", "reply"], keys(queries)),
            _rule(f"daemon-publish-{a}", "ingress", ["put"], keys(STREAMS)),
            _rule(f"daemon-alive-{a}", "ingress", ["liveliness_token"], keys([ALIVE])),
            _rule(f"daemon-watch-clients-{a}", "ingress", ["declare_liveliness_subscriber"], keys([CLIENT_TOKENS])),
            _rule(f"daemon-queries-{a}", "egress", ["query"], keys(queries)),
            _rule(f"daemon-client-tokens-{a}", "egress", ["liveliness_token"], keys([CLIENT_TOKENS])),
            _rule(f"daemon-subscribers-{a}", "egress", ["declare_subscriber"], keys(STREAMS)),
        ]
        subjects.append({"id": f"daemons-{a}", "cert_common_names": daemons})
        policies.append({"rules": [f"daemon-serve-{a}", f"daemon-publish-{a}", f"daemon-alive-{a}",
                                   f"daemon-watch-clients-{a}", f"daemon-queries-{a}", f"daemon-client-tokens-{a}",
                                   f"daemon-subscribers-{a}"], "subjects": [f"daemons-{a}"]})
    if simulators:   # ``beltarm sim``'s own session (the arm's certificate): truth and the fault hooks
        rules += [
            _rule(f"sim-publish-{a}", "ingress", ["put"], keys(["sim/truth"])),
            _rule(f"sim-serve-{a}", "ingress", ["declare_queryable", "reply"], keys(["sim/faults"])),
            _rule(f"sim-queries-{a}", "egress", ["query"], keys(["sim/faults"])),
            _rule(f"sim-subscribers-{a}", "egress", ["declare_subscriber"], keys(["sim/truth"])),
        ]
        subjects.append({"id": f"simulators-{a}", "cert_common_names": list(simulators)})
        policies.append({"rules": [f"sim-publish-{a}", f"sim-serve-{a}", f"sim-queries-{a}",
                                   f"sim-subscribers-{a}"], "subjects": [f"simulators-{a}"]})
    if routers:
        rules += [
            _rule(f"router-forward-{a}", "ingress", ["query"], keys(queries)),
            _rule(f"router-subscribe-{a}", "ingress", ["declare_subscriber"], keys(STREAMS)),
            _rule(f"router-alive-{a}", "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
                  keys([ALIVE])),
            _rule(f"router-client-tokens-{a}", "ingress", ["liveliness_token"], keys([CLIENT_TOKENS])),
            _rule(f"router-receive-{a}", "egress", ["put"], keys(STREAMS)),
            _rule(f"router-replies-{a}", "egress", ["reply", "declare_queryable"], keys(queries)),
            _rule(f"router-alive-token-{a}", "egress", ["liveliness_token"], keys([ALIVE])),
            _rule(f"router-watch-clients-{a}", "egress", ["declare_liveliness_subscriber"], keys([CLIENT_TOKENS])),
        ]
        subjects.append({"id": f"routers-{a}", "cert_common_names": routers})
        policies.append({"rules": [r["id"] for r in rules if r["id"].startswith("router-")],
                         "subjects": [f"routers-{a}"]})
    return {"rules": rules, "subjects": subjects, "policies": policies}


def access_control(arm_id: str, operators: list[str], viewers: list[str], routers: list[str] = (),
                   simulators: list[str] = ()) -> dict:
    """The zenoh 1.x ``access_control`` block of one daemon (default deny); ``simulators``: the common
    name the simulated arm's session presents (the daemon's own certificate's)."""
    return {"enabled": True, "default_permission": "deny",
            **_arm_rules(arm_id, operators, viewers, routers=routers, simulators=simulators)}


def fleet_access_control(arms: dict[str, dict]) -> dict:
    """The ``access_control`` block of a router in front of several arms: ``{arm_id: {"operators": [...],
    "viewers": [...], "daemons": [CN of that arm's daemon]}}``; the rules of each arm apply to it only."""
    out = {"enabled": True, "default_permission": "deny", "rules": [], "subjects": [], "policies": []}
    for arm_id, who in arms.items():
        part = _arm_rules(arm_id, who.get("operators", ()), who.get("viewers", ()), who.get("daemons", ()))
        for k in ("rules", "subjects", "policies"):
            out[k] += part[k]
    return out


# extendedKeyUsage purposes (RFC 5280 4.2.1.12) and keyUsage bits (4.2.1.3), as DER
CLIENT_AUTH, SERVER_AUTH = "1.3.6.1.5.5.7.3.2", "1.3.6.1.5.5.7.3.1"
KEY_USAGE_BITS = ("digitalSignature", "nonRepudiation", "keyEncipherment", "dataEncipherment", "keyAgreement",
                  "keyCertSign", "cRLSign", "encipherOnly", "decipherOnly")
_EKU_OID, _KU_OID = b"\x55\x1d\x25", b"\x55\x1d\x0f"


def _tlv(data: bytes, i: int) -> tuple[int, int, int]:
    """(tag, start of the value, end of the value) of the DER element at ``i``."""
    tag, n = data[i], data[i + 1]
    i += 2
    if n & 0x80:
        k = n & 0x7F
        n = int.from_bytes(data[i:i + k], "big")
        i += k
    if i + n > len(data):
        raise ValueError("truncated DER")
    return tag, i, i + n


def _children(data: bytes, start: int, end: int):
    while start < end:
        tag, a, b = _tlv(data, start)
        yield tag, a, b
        start = b


def _oid(raw: bytes) -> str:
    parts, value = [raw[0] // 40, raw[0] % 40], 0
    for byte in raw[1:]:
        value = (value << 7) | (byte & 0x7F)
        if not byte & 0x80:
            parts.append(value)
            value = 0
    return ".".join(map(str, parts))


def certificate_usage(path) -> tuple[set[str] | None, set[str] | None]:
    """(extendedKeyUsage purposes as dotted OIDs, keyUsage bit names) of a PEM certificate; None where the
    certificate has no such extension. ConfigError when it cannot be read."""
    import ssl
    try:
        der = ssl.PEM_cert_to_DER_cert(Path(path).read_text())
        _, a, b = _tlv(der, 0)                                  # Certificate
        _, a, b = _tlv(der, a)                                  # tbsCertificate
        eku = ku = None
        for tag, x, y in _children(der, a, b):
            if tag != 0xA3:                                     # [3] extensions
                continue
            _, x, y = _tlv(der, x)
            for _, e0, e1 in _children(der, x, y):              # Extension ::= SEQUENCE {oid, critical?, value}
                parts = list(_children(der, e0, e1))
                oid = der[parts[0][1]:parts[0][2]]
                _, v0, v1 = parts[-1]
                if oid == _EKU_OID:
                    _, s0, s1 = _tlv(der, v0)
                    eku = {_oid(der[o0:o1]) for _, o0, o1 in _children(der, s0, s1)}
                elif oid == _KU_OID:
                    _, s0, s1 = _tlv(der, v0)
                    bits = der[s0 + 1:s1]
                    ku = {name for i, name in enumerate(KEY_USAGE_BITS)
                          if i // 8 < len(bits) and bits[i // 8] & (0x80 >> (i % 8))}
        return eku, ku
    except (OSError, ValueError, IndexError) as exc:
        raise ConfigError(f"TLS certificate {str(path)!r}: cannot read its extensions ({exc})") from None


def check_certificate_usage(path, server: bool = False) -> None:
    """ConfigError unless the certificate may authenticate a client (extendedKeyUsage clientAuth; a
    keyUsage, where present, with digitalSignature) and, with ``server``, a server (serverAuth too)."""
    eku, ku = certificate_usage(path)
    need = [CLIENT_AUTH] + ([SERVER_AUTH] if server else [])
    names = {CLIENT_AUTH: "clientAuth", SERVER_AUTH: "serverAuth"}
    missing = [names[o] for o in need if eku is None or o not in eku]
    if missing:
        raise ConfigError(f"TLS certificate {str(path)!r}: its extendedKeyUsage lacks {', '.join(missing)} "
                          f"({'no extendedKeyUsage' if eku is None else 'has ' + ', '.join(sorted(eku))}); "
                          f"issue it as the README's recipe does")
    if ku is not None and "digitalSignature" not in ku:
        raise ConfigError(f"TLS certificate {str(path)!r}: its keyUsage ({', '.join(sorted(ku)) or 'empty'}) "
                          f"lacks digitalSignature; issue it as the README's recipe does")


def tls_link(root_ca_certificate: str, certificate: str, private_key: str, server: bool = False) -> dict:
    """``transport/link/tls``: mutual TLS with one certificate for listening and connecting; connecting, the
    peer's certificate must name the endpoint's host (``tls/HOST:PORT``: HOST in its subjectAltName, DNS
    name or IP address), so a certificate of the same CA without that name cannot pose as the daemon.
    ``certificate`` must be a client's (:func:`check_certificate_usage`), with ``server`` a server's too."""
    for what, path in (("root CA certificate", root_ca_certificate), ("certificate", certificate),
                       ("private key", private_key)):
        if not Path(path).is_file():
            raise ConfigError(f"TLS {what} {path!r}: no such file")
    check_certificate_usage(certificate, server=server)
    return {
        "root_ca_certificate": str(root_ca_certificate),
        "enable_mtls": True,
        "listen_certificate": str(certificate),
        "listen_private_key": str(private_key),
        "connect_certificate": str(certificate),
        "connect_private_key": str(private_key),
        "verify_name_on_connect": True,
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
    if endpoint == "local" or endpoint.startswith("unixsock-stream/"):
        return True                    # a socket file on this machine (its directory's mode says who)
    host = endpoint.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def daemon_session_extra(config, listen, connect) -> dict:
    """The zenoh config entries (path -> value) the ``security`` section asks for; checks the endpoints.

    ``listen``/``connect``: the endpoints the session will use. Listening beyond loopback without access
    control is refused unless ``security.allow_open`` is true (then logged as a warning).
    """
    section = config.security
    tls, acl = section.tls, section.access_control
    base = Path(config.path).parent
    extra = {}
    if tls.certificate:
        paths = [str((base / getattr(tls, k)).resolve()) for k in ("root_ca_certificate", "certificate", "private_key")]
        extra["transport/link/tls"] = tls_link(*paths, server=bool(listen))   # it serves where it listens
    check_endpoints(list(listen) + list(connect), bool(extra), "security")
    if acl.enabled:
        own = [certificate_common_name(extra["transport/link/tls"]["listen_certificate"])] if extra else []
        extra["access_control"] = access_control(config.arm_id, acl.operators, acl.viewers, acl.routers,
                                                 simulators=own)
    elif any(not _is_loopback(ep) for ep in listen):
        beyond = ", ".join(ep for ep in listen if not _is_loopback(ep))
        if not section.allow_open:
            raise ConfigError(f"zenoh would listen on {beyond} without security.access_control: anyone who "
                              f"reaches it could move the arm; set up security.tls and access_control, or "
                              f"security.allow_open: true to allow it")
        log.warning("listening on %s without security.access_control (security.allow_open): anyone who reaches "
                    "it may move the arm", beyond)
    return extra
