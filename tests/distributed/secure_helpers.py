"""Helpers of the secure-link tests: a deployment PKI with the impostors the tests need, sessions that
present a chosen certificate (or none), and the secure node cluster."""

from __future__ import annotations

import datetime as dt
import json
import time
from pathlib import Path

from nvbm import pki

#: short: Zenoh's ``open`` fails only when its connect timeout runs out
REFUSE_TIMEOUT_MS = 1500


def deployment(tmp: Path) -> Path:
    """A PKI: the rover (SAN 127.0.0.1), uav, ground (the nodes), and uav2, ground/rogue (legitimate
    certificates used to misbehave), ground/watch (a test's legitimate subscriber); an expired
    uav/late; and in ``tmp/other`` another CA with its own uav/uav."""
    d = tmp / "pki"
    pki.init(d)
    pki.issue(d, "rover", "rover", hosts=["127.0.0.1", "localhost"])
    for role, name in (("uav", "uav"), ("uav", "uav2"), ("ground", "ground"), ("ground", "rogue"),
                       ("ground", "watch")):
        pki.issue(d, role, name)
    now = dt.datetime.now(dt.timezone.utc)
    pki.issue(d, "uav", "late", not_before=now - dt.timedelta(days=2), not_after=now - dt.timedelta(hours=1))
    other = tmp / "other"
    pki.init(other)
    pki.issue(other, "uav", "uav")
    return d


def client_config(hub: str, *, ca: Path | None, cert: Path | None = None, timeout_ms: int = REFUSE_TIMEOUT_MS):
    """A client of ``hub`` presenting ``cert`` (and its ``.key``) and trusting ``ca`` -- built directly, not
    through nvbm's own checks (which refuse an expired or foreign certificate before Zenoh sees it)."""
    from nvbm.messages.transport import SessionOptions, make_config

    cfg = make_config(None, SessionOptions(mode="client", connect=(hub,), shared_memory=False))
    cfg.insert_json5("connect/timeout_ms", str(timeout_ms))
    cfg.insert_json5("connect/exit_on_failure", "true")
    tls = {"verify_name_on_connect": True}
    if ca is not None:
        tls["root_ca_certificate"] = str(ca)
    if cert is not None:
        tls |= {"enable_mtls": True, "connect_certificate": str(cert),
                "connect_private_key": str(cert.with_suffix(".key"))}
    cfg.insert_json5("transport/link/tls", json.dumps(tls))
    return cfg


def wait_alive(session, roles: tuple[str, ...], timeout_s: float = 240.0) -> dict:
    """Wait for a liveliness token of each role (``nvbm/alive/ROLE/*``) seen through ``session``."""
    import zenoh

    from nvbm.messages.keys import Keys

    keys, seen = Keys(), {}

    def on_token(sample) -> None:
        rn = keys.parse_alive(str(sample.key_expr))
        if rn is not None:
            seen[rn] = sample.kind == zenoh.SampleKind.PUT

    sub = session.liveliness().declare_subscriber(keys.all_alive, on_token, history=True)
    t_end = time.monotonic() + timeout_s
    while not all(any(a and r == role for (r, _n), a in seen.items()) for role in roles):
        if time.monotonic() > t_end:
            sub.undeclare()
            raise AssertionError(f"tokens of {roles} not all seen after {timeout_s:.0f} s: {seen}")
        time.sleep(0.05)
    sub.undeclare()
    return seen


def start_secure_nodes(cluster, rec: Path, d: Path, hub: str, local: str, rate: float = 1.0) -> None:
    """Back end (the router, TDKF), station, front end and player, all with ``--pki d``."""
    from .conftest import wait_port

    rig = str(rec / "rig.toml")
    common = ["--no-shm", "--pki", str(d)]
    cluster.start("backend", "backend", "--rig", rig, "--mode", "router", "--listen", hub, "--estimators", "tdkf",
                  *common)
    wait_port(hub)
    cluster.start("station", "station", "--out", str(cluster.out / "station"), "--mode", "client", "--connect", hub,
                  "--view", "none", *common)
    cluster.start("frontend", "frontend", "--rig", rig, "--mode", "client", "--connect", hub, "--local", local, *common)
    cluster.start("play", "play", str(rec), "--rate", str(rate), "--local", local, "--mode", "client", "--connect", hub,
                  "--wait-for", "frontend,backend,station", "--wait-s", "240", *common)
