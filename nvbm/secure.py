"""Secure links (``--pki DIR``): TLS endpoints, mutual TLS, the deployment's CA as the root of trust,
and on the rover's router an ``access_control`` section with default deny.

:func:`secure_config` turns a node's Zenoh config (``deploy/*.json5`` plus the command-line
overrides) into its secure form: every ``tcp/`` endpoint becomes ``tls/``, the node presents its
own certificate (:func:`nvbm.pki.node_credentials`, whose common name must be the node's name) both
when it listens and when it connects, and demands one signed by the CA from its peer
(``enable_mtls``). A router (the rover's back end) also gets :func:`access_control`.

:func:`access_control` is generated from :data:`nvbm.messages.keys.LINK_PUTS` /
:data:`~nvbm.messages.keys.LINK_SUBS` -- the tables the nodes' publishers and subscribers are
checked against -- for every certificate in the rover's PKI folder: a subject per certificate
(its common name) and the rules of its vehicle role. Zenoh checks them on the router's faces:
*ingress* for what a client sends (its puts, its subscriber and token declarations), *egress* for
what the router forwards to it. A certificate whose ``.crt`` is not in the rover's folder matches no
subject and, with default deny, can neither put nor subscribe anything: that is how a vehicle is
revoked (Zenoh 1.x checks no CRL; README, "Securing the links").
"""

from __future__ import annotations

import json
from pathlib import Path

from nvbm.messages.keys import LINK_PUTS, LINK_SUBS, VEHICLE_ROLES, Keys, link_key

from .pki import PkiError, certificates, node_credentials


def _vrole_keys(keys: Keys, vrole: str, name: str) -> tuple[list[str], list[str], list[str]]:
    """``(puts, subscribes, own tokens)`` key expressions of a vehicle ``vrole/name``.

    A UAV's data keys carry its own name (``name`` replaces the pair's UAV), so a UAV certificate can
    only ever put under its own keys; a rover's and a ground station's streams are the pair's."""
    k = Keys(keys.prefix, name, keys.rover) if vrole == "uav" else keys
    puts, subs, tokens = [], [], []
    for role in VEHICLE_ROLES[vrole]:
        puts += [link_key(k, s) for s in LINK_PUTS[role]] + [keys.status(role, name)]
        subs += [link_key(keys, s) for s in LINK_SUBS[role]]
        tokens.append(keys.alive(role, name))
    uniq = lambda xs: list(dict.fromkeys(xs))  # noqa: E731
    return uniq(puts), uniq(subs), uniq(tokens)


def access_control(keys: Keys, subjects: list[tuple[str, str]]) -> dict:
    """The router's ``access_control`` section for ``subjects`` (``(vehicle role, name)`` pairs):
    default deny; per subject, ingress ``put`` on its :func:`_vrole_keys` puts (and egress
    ``declare_subscriber`` there, so that its publishers learn who listens), ingress
    ``declare_subscriber`` and egress ``put`` on what it subscribes, its own liveliness tokens
    (ingress) and everyone's (``alive/**``: subscriber and query ingress, tokens egress)."""
    rules, subs, policies = [], [], []
    alive = keys.all_alive
    for vrole, name in subjects:
        sid = f"{vrole}.{name}"
        puts, subscribed, tokens = _vrole_keys(keys, vrole, name)
        mine = []

        def rule(what: str, messages: list[str], flows: list[str], key_exprs: list[str]) -> None:
            if key_exprs:
                rid = f"{sid}.{what}"
                rules.append({"id": rid, "messages": messages, "flows": flows, "permission": "allow",
                              "key_exprs": key_exprs})
                mine.append(rid)

        rule("put", ["put"], ["ingress"], puts)
        rule("put-interest", ["declare_subscriber"], ["egress"], puts)
        rule("sub", ["declare_subscriber"], ["ingress"], subscribed)
        rule("sub-data", ["put"], ["egress"], subscribed)
        rule("token", ["liveliness_token"], ["ingress"], tokens)
        rule("alive", ["declare_liveliness_subscriber", "liveliness_query"], ["ingress"], [alive])
        rule("alive-data", ["liveliness_token"], ["egress"], [alive])
        subs.append({"id": sid, "cert_common_names": [f"{vrole}/{name}"]})
        policies.append({"id": f"{sid}.policy", "rules": mine, "subjects": [sid]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subs, "policies": policies}


def deployment_subjects(pki: Path) -> list[tuple[str, str]]:
    """``(vehicle role, name)`` of every valid certificate in the rover's PKI folder (expired ones are
    left out: Zenoh refuses them at the handshake anyway)."""
    return [tuple(c.common_name.split("/", 1)) for c in certificates(pki)
            if "/" in c.common_name and not c.expired]


def _to_tls(endpoints: list[str], where: str) -> list[str]:
    out = []
    for e in endpoints:
        proto, _, rest = e.partition("/")
        if proto == "tcp":
            out.append(f"tls/{rest}")
        elif proto == "tls":
            out.append(e)
        else:
            raise PkiError(f"--pki: {where} endpoint {e!r}: expected tcp/ or tls/ (a secure link is TLS over TCP)")
    return out


def secure_config(cfg, pki: Path, node_role: str, name: str, keys: Keys, *, acl: bool | None = None):
    """Make the ``zenoh.Config`` ``cfg`` of node ``node_role``/``name`` secure with the PKI folder
    ``pki`` (in place; returned). ``acl``: add the access control (default: when ``cfg`` is a router)."""
    creds = node_credentials(pki, node_role, name)
    mode = json.loads(cfg.get_json("mode"))
    for part in ("listen", "connect"):
        eps = json.loads(cfg.get_json(f"{part}/endpoints"))
        if isinstance(eps, dict):  # per-mode endpoints: {router: [...], peer: [...], client: [...]}
            eps = {m: _to_tls(v, part) for m, v in eps.items()}
        else:
            eps = _to_tls(eps, part)
        cfg.insert_json5(f"{part}/endpoints", json.dumps(eps))
    tls = {"root_ca_certificate": str(creds.ca), "enable_mtls": True,
           "listen_private_key": str(creds.key), "listen_certificate": str(creds.cert),
           "connect_private_key": str(creds.key), "connect_certificate": str(creds.cert),
           "verify_name_on_connect": True, "close_link_on_expiration": True}
    cfg.insert_json5("transport/link/tls", json.dumps(tls))
    if acl if acl is not None else mode == "router":
        cfg.insert_json5("access_control", json.dumps(access_control(keys, deployment_subjects(pki))))
    return cfg

