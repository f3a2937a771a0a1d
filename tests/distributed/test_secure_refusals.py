"""Secure links on loopback (issue 18): who cannot connect, what the rover's access control drops, and
that the legitimate nodes carry on unaffected. Every refusal is checked against what the legitimate
nodes and a legitimate observer saw, never only against the attacker's own error."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest

from nvbm.messages.keys import Keys
from nvbm.messages.transport import TransportError, open_session
from nvbm.messages.wire import Estimate, ImuBatch, WireError, decode, encode

from .conftest import free_port, wait_port
from .secure_helpers import client_config, deployment, start_secure_nodes, wait_alive

FAKE_SEQ = 7_000_000  # the seq of every forged message: a legitimate node never reaches it in a test


def _fake_estimate(k: int) -> bytes:
    return encode(Estimate(FAKE_SEQ + k, time.time_ns(), "tdkf", 0.5, (99.0, 99.0, 99.0), (0.0, 0.0, 0.0, 1.0),
                           (0.0, 0.0, 0.0), [1e-6, 0, 0, 0, 1e-6, 0, 0, 0, 1e-6], 0, 7, 0.1, time.time_ns(),
                           feedback=True))


def _fake_imu(k: int) -> bytes:
    return encode(ImuBatch(FAKE_SEQ + k, time.time_ns(), [0.5 + 0.005 * k], [(50.0, 50.0, 50.0)], [(9.0, 9.0, 9.0)]))


def test_no_certificate_another_ca_expired_or_plain_tcp_cannot_connect(cluster, square3, tmp_path):
    d = deployment(tmp_path)
    port = free_port()
    hub = f"tcp/127.0.0.1:{port}"
    cluster.start("backend", "backend", "--rig", str(square3 / "rig.toml"), "--mode", "router", "--listen", hub,
                  "--estimators", "tdkf", "--no-shm", "--pki", str(d))
    wait_port(hub)
    tls = f"tls/127.0.0.1:{port}"
    ca = d / "ca.crt"
    refused = {
        "no certificate": client_config(tls, ca=ca),
        "another CA": client_config(tls, ca=ca, cert=tmp_path / "other" / "uav" / "uav.crt"),
        "expired": client_config(tls, ca=ca, cert=d / "uav" / "late.crt"),
        "plain TCP": client_config(hub, ca=None),
    }
    # the positive control first: the rover is up and a valid certificate gets through
    with open_session(client_config(tls, ca=ca, cert=d / "uav" / "uav.crt", timeout_ms=60_000)) as s:
        assert ("backend", "rover") in wait_alive(s, ("backend",))
    for what, cfg in refused.items():
        with pytest.raises(TransportError, match="Unable to connect|Timeout"):
            with open_session(cfg):
                pytest.fail(f"{what}: connected")
    # the rover never noticed: still running, and a valid client still connects after the refusals
    assert cluster.procs["backend"].poll() is None
    with open_session(client_config(tls, ca=ca, cert=d / "ground" / "ground.crt", timeout_ms=60_000)) as s:
        assert ("backend", "rover") in wait_alive(s, ("backend",))
    assert cluster.stop("backend") == 0, cluster.log("backend")[-2000:]
    assert "PRIVATE KEY" not in cluster.log("backend")


def test_forged_messages_are_dropped_and_the_run_goes_on(cluster, square3, tmp_path):
    """A ground certificate puts fake estimates, uav2 puts IMU under uav's keys, uav's own certificate
    puts IMU bytes on the estimate key: none reaches the front end, the back end, the station or a
    legitimate observer, and the run is as good as a plain one."""
    d = deployment(tmp_path)
    port = free_port()
    hub, local = f"tcp/127.0.0.1:{port}", f"tcp/127.0.0.1:{free_port()}"
    start_secure_nodes(cluster, square3, d, hub, local)  # every process before any session here (no fork after)
    tls, ca, keys = f"tls/127.0.0.1:{port}", d / "ca.crt", Keys()
    seen = {"est": 0, "est_fake": 0, "est_bad": 0, "imu": 0, "imu_fake": 0}

    def on_est(sample) -> None:
        try:
            m = decode(sample.payload.to_bytes(), Estimate)
        except WireError:
            seen["est_bad"] += 1
            return
        seen["est_fake" if m.seq >= FAKE_SEQ else "est"] += 1

    def on_imu(sample) -> None:
        m = decode(sample.payload.to_bytes(), ImuBatch)
        seen["imu_fake" if m.seq >= FAKE_SEQ else "imu"] += len(m.t)  # samples, as the player counts them

    def open_as(cert):
        return open_session(client_config(tls, ca=ca, cert=cert, timeout_ms=60_000))

    with open_as(d / "ground" / "watch.crt") as watch, open_as(d / "ground" / "rogue.crt") as rogue, \
            open_as(d / "uav" / "uav2.crt") as uav2, open_as(d / "uav" / "uav.crt") as uav:
        subs = [watch.declare_subscriber(keys.estimate("tdkf"), on_est), watch.declare_subscriber(keys.imu, on_imu)]
        wait_alive(watch, ("frontend", "backend", "station"))
        cluster.wait_log("play", "play_start", timeout_s=240)
        forged = [(rogue.declare_publisher(keys.estimate("tdkf")), _fake_estimate),
                  (uav2.declare_publisher(keys.imu), _fake_imu),
                  (uav.declare_publisher(keys.estimate("tdkf")), _fake_imu)]
        for k in range(40):  # spread over the replay, while the legitimate data flows
            for pub, make in forged:
                pub.put(make(k))
            time.sleep(0.02)
        assert cluster.wait("play", 240) == 0, cluster.log("play")[-2000:]
        n_imu = cluster.last_json("play")["play"]["imu"]
        t_end = time.monotonic() + 120  # a loaded host's front end lags the player: wait for its IMU count
        while seen["imu"] < n_imu and time.monotonic() < t_end:
            time.sleep(0.05)
        time.sleep(1.0)  # the last estimates
        for pub, _make in forged:
            pub.undeclare()
        for s in subs:
            s.undeclare()
    for name in ("frontend", "backend", "station"):
        assert cluster.stop(name) == 0, cluster.log(name)[-3000:]
    # the observer: every legitimate IMU batch and estimate, nothing forged, nothing undecodable
    assert seen["est_fake"] == 0 and seen["imu_fake"] == 0 and seen["est_bad"] == 0, seen
    assert seen["imu"] >= n_imu and seen["est"] > 100, seen
    fe = cluster.last_json("frontend")["frontend"]
    be = cluster.last_json("backend")
    assert fe["rx_errors"] == 0  # IMU bytes on the estimate key would be a decode error here
    assert fe["feedback_rx"] <= be["backend"]["published"]["tdkf"]  # no estimate the back end did not publish
    assert be["backend"]["imu"] <= n_imu and be["backend"]["rx_errors"] == 0  # uav2's IMU never arrived
    rep = json.loads((cluster.out / "station" / "report.json").read_text())
    assert all(v == 0 for v in rep["rx_errors"].values()), rep["rx_errors"]
    assert rep["estimates"]["tdkf"]["ratio"] >= 0.95
    tum = np.loadtxt(cluster.out / "station" / "tdkf.tum", comments="#")
    assert tum.shape[0] > 100 and np.abs(tum[:, 1:4]).max() < 50  # no (99, 99, 99) fake
    assert rep["tdkf_metrics"]["position_error_norm_mean_m"] < 0.02
    for name in cluster.procs:
        assert "PRIVATE KEY" not in cluster.log(name)



def test_rotate_while_the_rover_runs_then_revoke(cluster, square3, tmp_path):
    """Rotation: the UAV's re-issued certificate (new key, same name) connects to the running rover --
    its access control names the vehicle, not the key -- and its IMU and token reach a station.
    Revocation: the UAV's .crt taken out of the rover's folder and the rover restarted: the UAV still
    completes the TLS handshake (Zenoh has no CRL check) but matches no subject, so its token and its
    puts reach nobody, while a valid vehicle's messages sent after them do."""
    from nvbm import pki

    d = deployment(tmp_path)
    port = free_port()
    hub = f"tcp/127.0.0.1:{port}"
    rover = ["--rig", str(square3 / "rig.toml"), "--mode", "router", "--listen", hub, "--estimators", "tdkf",
             "--no-shm", "--pki", str(d)]
    cluster.start("backend", "backend", *rover)
    wait_port(hub)
    tls, ca, keys = f"tls/127.0.0.1:{port}", d / "ca.crt", Keys()
    old = (d / "uav" / "uav.key").read_bytes()
    pki.issue(d, "uav", "uav")  # rotation: a new key and certificate under the same name
    assert (d / "uav" / "uav.key").read_bytes() != old
    uav_pair = tmp_path / "uav-pair"  # what the UAV holds
    uav_pair.mkdir()
    for ext in ("crt", "key"):
        (uav_pair / f"uav.{ext}").write_bytes((d / "uav" / f"uav.{ext}").read_bytes())
    os.chmod(uav_pair / "uav.key", 0o600)
    imu: list[int] = []
    tokens: list[str] = []
    status: list[str] = []

    def open_as(cert):
        return open_session(client_config(tls, ca=ca, cert=cert, timeout_ms=60_000))

    def send_imu(session, until) -> None:
        tok = session.liveliness().declare_token(keys.alive("frontend", "uav"))
        pub = session.declare_publisher(keys.imu)
        k = 0
        while not until(k):
            pub.put(_fake_imu(k))
            k += 1
            time.sleep(0.02)
        pub.undeclare()
        tok.undeclare()

    def watching(watch) -> list:
        return [watch.declare_subscriber(keys.imu, lambda smp: imu.append(decode(smp.payload.to_bytes(), ImuBatch).seq)),
                watch.declare_subscriber(keys.all_status, lambda smp: status.append(str(smp.key_expr))),
                watch.liveliness().declare_subscriber(keys.all_alive, lambda smp: tokens.append(str(smp.key_expr)),
                                                     history=True)]

    with open_as(d / "ground" / "watch.crt") as watch:
        subs = watching(watch)
        wait_alive(watch, ("backend",))
        t_end = time.monotonic() + 60
        with open_as(uav_pair / "uav.crt") as uav:  # the rotated certificate; the rover never restarted
            send_imu(uav, lambda k: len(imu) >= 20 or time.monotonic() > t_end)
        assert len(imu) >= 20 and "nvbm/alive/frontend/uav" in tokens, (imu, tokens)
        for s in subs:
            s.undeclare()
    # revoke: the rover's folder no longer lists the UAV; the rover restarts on the same port
    assert cluster.stop("backend") == 0
    (d / "uav" / "uav.crt").unlink()
    (d / "uav" / "uav.key").unlink()
    imu.clear()
    tokens.clear()
    cluster.start("backend2", "backend", *rover)
    wait_port(hub)
    # a fresh watcher (a client's reconnection to a restarted router is not what is tested here)
    with open_as(d / "ground" / "watch.crt") as watch:
        subs = watching(watch)
        wait_alive(watch, ("backend",))
        with open_as(uav_pair / "uav.crt") as uav:  # the handshake still succeeds: no CRL in Zenoh
            send_imu(uav, lambda k: k >= 20)
        with open_as(d / "ground" / "rogue.crt") as later:  # a valid vehicle, after the revoked one
            pub = later.declare_publisher(keys.status("station", "rogue"))
            t_end = time.monotonic() + 60
            while "nvbm/status/station/rogue" not in status and time.monotonic() < t_end:
                pub.put(b"x")
                time.sleep(0.05)
            pub.undeclare()
        for s in subs:
            s.undeclare()
    assert "nvbm/status/station/rogue" in status
    assert imu == [] and "nvbm/alive/frontend/uav" not in tokens, (imu, tokens)
    assert cluster.procs["backend2"].poll() is None
    assert cluster.stop("backend2") == 0
