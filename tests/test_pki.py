"""nvbm pki (a deployment's CA and per-vehicle certificates), the role tables of keys.py, the access
control generated from them, and the node-side checks (name = certificate, CA, expiry, key mode)."""

from __future__ import annotations

import datetime as dt
import json
import os
import stat

import pytest

from nvbm import pki
from nvbm.cli import main
from nvbm.messages.keys import LINK_PUTS, LINK_SUBS, VEHICLE_ROLES, Keys, link_key
from nvbm.secure import access_control, deployment_subjects, secure_config


def _mode(p) -> int:
    return stat.S_IMODE(os.stat(p).st_mode)


@pytest.fixture()
def dep(tmp_path):
    d = tmp_path / "pki"
    pki.init(d)
    pki.issue(d, "rover", "rover", hosts=["127.0.0.1", "rover.local"])
    pki.issue(d, "uav", "uav")
    pki.issue(d, "ground", "ground")
    return d


def test_layout_permissions_and_names(dep):
    from cryptography import x509

    assert _mode(dep) == 0o700 and _mode(dep / "uav") == 0o700
    for key in [dep / "ca.key", *dep.glob("*/*.key")]:
        assert _mode(key) == 0o600, key
    cert = x509.load_pem_x509_certificate((dep / "rover" / "rover.crt").read_bytes())
    assert cert.subject.rfc4514_string() == "CN=rover/rover"
    info = pki.info(dep / "rover" / "rover.crt")
    assert set(info.hosts) == {"127.0.0.1", "rover.local"} and not info.is_ca and not info.expired
    assert [c.common_name for c in pki.certificates(dep)] == ["uav/uav", "rover/rover", "ground/ground"]


def test_cli_never_prints_a_key(dep, tmp_path, capsys):
    assert main(["pki", "issue", str(dep), "--role", "uav", "--name", "uav2", "--host", "10.0.0.2"]) == 0
    assert main(["pki", "list", str(dep)]) == 0
    out = capsys.readouterr().out
    assert "uav/uav2" in out and "10.0.0.2" in out and "EXPIRED" not in out
    keys = [p.read_text() for p in dep.rglob("*.key")]
    assert "PRIVATE KEY" not in out and not any(k.splitlines()[1] in out for k in keys)


@pytest.mark.parametrize("argv, msg", [
    (["issue", "{d}", "--role", "boat", "--name", "x"], "--role 'boat': expected one of uav, rover, ground"),
    (["issue", "{d}", "--role", "uav", "--name", "a/b"], "--name 'a/b': expected letters"),
    (["issue", "{d}", "--role", "uav", "--name", "x", "--days", "0"], "--days 0: expected an integer 1..3650"),
    (["issue", "{d}", "--role", "uav", "--name", "x", "--host", "bad host"], "--host 'bad host'"),
    (["issue", "{e}", "--role", "uav", "--name", "x"], "no CA here"),
    (["init", "{d}"], "already holds a CA"),
    (["list", "{e}"], "no CA certificate"),
])
def test_bad_input_is_one_error_line(dep, tmp_path, capsys, argv, msg):
    argv = [a.format(d=dep, e=tmp_path / "empty") for a in argv]
    assert main(["pki", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("nvbm: error: ") and msg in err and err.count("\n") == 1, err


def test_node_credentials_refusals(dep, tmp_path):
    c = pki.node_credentials(dep, "frontend", "uav")
    assert c.common_name == "uav/uav" and c.key == dep / "uav" / "uav.key"
    # the rover-side player (nvbm play --role rover) runs under the rover's certificate
    assert pki.node_credentials(dep, "rover_play", "rover").common_name == "rover/rover"
    with pytest.raises(pki.PkiError, match="no certificate for frontend 'uav7'.*certificates here: uav/uav"):
        pki.node_credentials(dep, "frontend", "uav7")
    # a certificate renamed to another node's file: its common name is not that node's name
    (dep / "uav" / "uav.crt").rename(dep / "uav" / "impostor.crt")
    (dep / "uav" / "uav.key").rename(dep / "uav" / "impostor.key")
    with pytest.raises(pki.PkiError, match=r"common name 'uav/uav' differs from this node's name uav/impostor"):
        pki.node_credentials(dep, "play", "impostor")
    # another CA's certificate
    other = tmp_path / "other"
    pki.init(other)
    pki.issue(other, "ground", "ground")
    for ext in ("crt", "key"):
        (other / "ground" / f"ground.{ext}").replace(dep / "ground" / f"ground.{ext}")
    with pytest.raises(pki.PkiError, match="not signed by"):
        pki.node_credentials(dep, "station", "ground")
    # expired
    now = dt.datetime.now(dt.timezone.utc)
    pki.issue(dep, "rover", "old", not_before=now - dt.timedelta(days=3), not_after=now - dt.timedelta(days=1))
    with pytest.raises(pki.PkiError, match="not now"):
        pki.node_credentials(dep, "backend", "old")
    assert "EXPIRED" in pki.list_text(dep)
    assert ("rover", "old") not in deployment_subjects(dep)
    # a key that is not the certificate's
    pki.issue(dep, "uav", "uav3")
    (dep / "uav" / "uav3.key").write_bytes((dep / "ground" / "ground.key").read_bytes())
    with pytest.raises(pki.PkiError, match="does not belong to uav3.crt"):
        pki.node_credentials(dep, "frontend", "uav3")
    # a key readable by others
    os.chmod(dep / "rover" / "rover.key", 0o644)
    with pytest.raises(pki.PkiError, match="expected 0600"):
        pki.node_credentials(dep, "backend", "rover")


def test_every_vehicle_role_runs_known_node_roles():
    nodes = [n for ns in VEHICLE_ROLES.values() for n in ns]
    assert sorted(nodes) == sorted(LINK_PUTS) == sorted(LINK_SUBS)
    k = Keys()
    for tab in (LINK_PUTS, LINK_SUBS):
        for streams in tab.values():
            for s in streams:
                assert link_key(k, s).startswith("nvbm/")
    assert "events" not in {s for ss in LINK_PUTS.values() for s in ss}  # never on a vehicle link


def _allowed(acl: dict, cn: str, message: str, flow: str) -> set[str]:
    sid = next(s["id"] for s in acl["subjects"] if s["cert_common_names"] == [cn])
    rids = {r for p in acl["policies"] if sid in p["subjects"] for r in p["rules"]}
    return {k for r in acl["rules"] if r["id"] in rids and message in r["messages"] and flow in r["flows"]
            for k in r["key_exprs"]}


def test_access_control_is_the_role_tables():
    k = Keys("nvbm", "uav", "rover")
    acl = access_control(k, [("uav", "uav"), ("uav", "uav2"), ("rover", "rover"), ("ground", "ground")])
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert _allowed(acl, "uav/uav", "put", "ingress") == {
        "nvbm/uav/imu", "nvbm/uav/nvbm", "nvbm/uav/tracks", "nvbm/truth/uav", "nvbm/status/play/uav",
        "nvbm/status/frontend/uav", "nvbm/uav/clock/pong"}
    assert _allowed(acl, "uav/uav2", "put", "ingress") == {
        "nvbm/uav2/imu", "nvbm/uav2/nvbm", "nvbm/uav2/tracks", "nvbm/truth/uav2", "nvbm/status/play/uav2",
        "nvbm/status/frontend/uav2", "nvbm/uav2/clock/pong"}
    assert _allowed(acl, "uav/uav", "declare_subscriber", "ingress") == {"nvbm/rover/estimate/tdkf",
                                                                         "nvbm/rover/calibration",
                                                                         "nvbm/rover/clock/ping"}
    assert _allowed(acl, "uav/uav", "liveliness_token", "ingress") == {"nvbm/alive/play/uav",
                                                                       "nvbm/alive/frontend/uav"}
    assert _allowed(acl, "rover/rover", "put", "ingress") == {
        "nvbm/rover/estimate/tdkf", "nvbm/rover/estimate/smoother", "nvbm/rover/calibration",
        "nvbm/status/backend/rover", "nvbm/rover/rover_imu", "nvbm/status/rover_play/rover", "nvbm/rover/clock/ping"}
    assert _allowed(acl, "rover/rover", "declare_subscriber", "ingress") == {
        "nvbm/uav/imu", "nvbm/uav/tracks", "nvbm/uav/nvbm", "nvbm/rover/calibration", "nvbm/rover/rover_imu",
        "nvbm/uav/clock/pong"}
    assert "nvbm/rover/rover_imu" not in _allowed(acl, "uav/uav", "put", "ingress")  # never the UAV
    assert _allowed(acl, "ground/ground", "put", "ingress") == {"nvbm/status/station/ground"}
    assert "nvbm/status/**" in _allowed(acl, "ground/ground", "put", "egress")
    for cn in ("uav/uav", "rover/rover", "ground/ground"):
        assert _allowed(acl, cn, "declare_liveliness_subscriber", "ingress") == {"nvbm/alive/**"}
        assert not _allowed(acl, cn, "put", "ingress") & {"nvbm/uav/events"}


def test_secure_config_tls_endpoints_and_acl_on_the_router(dep):
    from nvbm.messages.transport import SessionOptions, make_config

    k = Keys()
    r = secure_config(make_config(None, SessionOptions(mode="router", listen=("tcp/127.0.0.1:7447",))), dep,
                      "backend", "rover", k)
    assert json.loads(r.get_json("listen/endpoints")) == ["tls/127.0.0.1:7447"]
    tls = json.loads(r.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] == str(dep / "ca.crt")
    assert tls["listen_certificate"] == str(dep / "rover" / "rover.crt")
    acl = json.loads(r.get_json("access_control"))
    assert acl["enabled"] and {s["cert_common_names"][0] for s in acl["subjects"]} == {
        "uav/uav", "rover/rover", "ground/ground"}
    c = secure_config(make_config(None, SessionOptions(mode="client", connect=("tcp/127.0.0.1:7447",))), dep,
                      "station", "ground", k)
    assert json.loads(c.get_json("connect/endpoints")) == ["tls/127.0.0.1:7447"]
    assert json.loads(c.get_json("access_control"))["enabled"] is False
    with pytest.raises(pki.PkiError, match="expected tcp/ or tls/"):
        secure_config(make_config(None, SessionOptions(mode="client", connect=("udp/127.0.0.1:7447",))), dep,
                      "station", "ground", k)


def test_node_refuses_a_name_that_is_not_its_certificate(dep, capsys):
    """One `nvbm: error:` line, before any session opens."""
    rc = main(["station", "--out", str(dep.parent / "st"), "--pki", str(dep), "--name", "ground2",
               "--mode", "client", "--connect", "tcp/127.0.0.1:9"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("nvbm: error: --pki") and "station 'ground2'" in err and err.count("\n") == 1


def test_nodeio_refuses_what_its_role_table_does_not_list():
    import zenoh

    from nvbm.messages.transport import NodeIO, SessionOptions, TransportError, make_config, open_session

    with open_session(make_config(None, SessionOptions(mode="peer"))) as s:
        io = NodeIO(s, Keys(), "station", "ground")
        with pytest.raises(TransportError, match="put 'tdkf'.*allowed: none"):
            io.publisher("tdkf", Keys().estimate("tdkf"))
        fe = NodeIO(s, Keys(), "frontend", "uav")
        with pytest.raises(TransportError, match="subscribe 'imu'"):
            fe.subscribe("imu", Keys().imu)
        NodeIO(s, Keys(), "frontend", "uav", bus="local").subscribe("imu", Keys().imu)  # the local bus: listed
        io.close()
        fe.close()
    assert zenoh  # imported: the session module is zenoh's


def test_netns_script_makes_the_namespaces_pki(tmp_path):
    """`nvbm-netns.sh pki DIR` (no root needed): the rover's certificate names its two link addresses and
    127.0.0.1 (the smoother's connection), one certificate per node name the demo runs."""
    import subprocess
    import sys
    from pathlib import Path

    from nvbm.nodes import DEPLOY

    env = dict(os.environ, NVBM_PYTHON=sys.executable)
    r = subprocess.run(["bash", str(DEPLOY / "netns" / "nvbm-netns.sh"), "pki", str(tmp_path / "p")], env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "PRIVATE KEY" not in r.stdout + r.stderr
    certs = {c.common_name: c for c in pki.certificates(Path(tmp_path / "p"))}
    assert set(certs) == {"uav/uav", "rover/rover", "rover/rover-smoother", "ground/ground"}
    assert set(certs["rover/rover"].hosts) == {"10.77.1.1", "10.77.2.1", "127.0.0.1"}
