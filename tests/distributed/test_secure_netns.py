"""Secure links between three "hosts" in network namespaces (deploy/netns, issue 18): the nodes run
from the packaged configs with --pki; from the ground's namespace a client with no certificate or an
expired one cannot connect, and a ground certificate's fake estimates and a second UAV's IMU under
the first's keys reach neither the front end, the back end nor the station.

Runs only as root with `ip netns`; skips saying why otherwise (root is what is missing then).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from .conftest import REPO, have_netns
from .secure_helpers import deployment
from .test_netns_faults import netns  # noqa: F401  (the fixture)

REASON = have_netns()
pytestmark = pytest.mark.skipif(REASON is not None, reason=f"secure network-namespace tests: {REASON}")
ATTACK = Path(__file__).with_name("secure_attack.py")
DEPLOY = REPO / "deploy"


def _attack(prefix: str, *args: str, timeout_s: float = 300) -> str:
    r = subprocess.run(["ip", "netns", "exec", f"{prefix}ground", sys.executable, str(ATTACK), *args],
                       capture_output=True, text=True, timeout=timeout_s)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout.split()[-1]


def test_secure_links_between_namespaces(cluster, netns, square3, tmp_path):  # noqa: F811
    prefix, _sh = netns
    d = deployment(tmp_path)
    from nvbm import pki

    pki.issue(d, "rover", "rover", hosts=["10.77.1.1", "10.77.2.1"])  # the rover's link addresses
    rig, sec = str(square3 / "rig.toml"), ["--pki", str(d)]
    cluster.start("backend", "backend", "--zenoh", str(DEPLOY / "rover.json5"), "--rig", rig, "--estimators", "tdkf",
                  *sec, netns=f"{prefix}rover")
    cluster.start("station", "station", "--zenoh", str(DEPLOY / "ground.json5"), "--connect", "tcp/10.77.2.1:7447",
                  "--out", str(cluster.out / "station"), "--view", "none", *sec, netns=f"{prefix}ground")
    cluster.start("frontend", "frontend", "--zenoh", str(DEPLOY / "uav.json5"), "--connect", "tcp/10.77.1.1:7447",
                  "--rig", rig, *sec, netns=f"{prefix}uav")
    cluster.start("play", "play", str(square3), "--zenoh", str(DEPLOY / "uav.json5"), "--connect",
                  "tcp/10.77.1.1:7447", "--wait-for", "frontend,backend,station", "--wait-s", "240", *sec,
                  netns=f"{prefix}uav")
    hub, ca = "tls/10.77.2.1:7447", str(d / "ca.crt")
    forgers = [subprocess.Popen(["ip", "netns", "exec", f"{prefix}ground", sys.executable, str(ATTACK), hub, "--ca", ca,
                                 "--cert", str(d / cert), "forge", key, kind, "40"], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
               for cert, key, kind in (("ground/rogue.crt", "nvbm/rover/estimate/tdkf", "estimate"),
                                       ("uav/uav2.crt", "nvbm/uav/imu", "imu"))]
    for p in forgers:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0 and out.split()[-1] == "40", err[-2000:]
    assert _attack(prefix, hub, "--ca", ca, "refuse") == "refused"
    assert _attack(prefix, hub, "--ca", ca, "--cert", str(d / "uav" / "late.crt"), "refuse") == "refused"
    assert _attack(prefix, hub, "--ca", ca, "--cert", str(tmp_path / "other" / "uav" / "uav.crt"), "refuse") == "refused"
    assert _attack(prefix, "tcp/10.77.2.1:7447", "refuse") == "refused"
    assert _attack(prefix, hub, "--ca", ca, "--cert", str(d / "ground" / "watch.crt"), "refuse") == "connected"
    assert cluster.wait("play", 240) == 0, cluster.log("play")[-2000:]
    n_imu = cluster.last_json("play")["play"]["imu"]
    time.sleep(2.0)  # what is still in flight on the veth links
    for name in ("frontend", "backend", "station"):
        assert cluster.stop(name) == 0, cluster.log(name)[-3000:]
    fe, be = cluster.last_json("frontend")["frontend"], cluster.last_json("backend")["backend"]
    assert fe["rx_errors"] == 0 and fe["feedback_rx"] <= be["published"]["tdkf"]
    assert be["imu"] <= n_imu and be["rx_errors"] == 0
    rep = json.loads((cluster.out / "station" / "report.json").read_text())
    assert all(v == 0 for v in rep["rx_errors"].values()), rep["rx_errors"]
    assert rep["estimates"]["tdkf"]["ratio"] >= 0.95
    tum = np.loadtxt(cluster.out / "station" / "tdkf.tum", comments="#")
    assert tum.shape[0] > 100 and np.abs(tum[:, 1:4]).max() < 50  # no (99, 99, 99) fake
