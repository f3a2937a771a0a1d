"""Three "hosts" in network namespaces (deploy/netns): a 5 s link outage and 20 % packet loss.

Runs only as root with `ip netns` and nftables; skips saying why otherwise.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from .conftest import REPO, have_netns, position_errors

SCRIPT = REPO / "deploy" / "netns" / "nvbm-netns.sh"
REASON = have_netns()
pytestmark = pytest.mark.skipif(REASON is not None, reason=f"network-namespace tests: {REASON}")


@pytest.fixture
def netns():
    prefix = f"nv{os.getpid() % 10000}-"
    env = dict(os.environ, NVBM_NS_PREFIX=prefix)

    def sh(*args: str) -> str:
        r = subprocess.run(["bash", str(SCRIPT), *args], env=env, capture_output=True, text=True, timeout=30)
        if r.returncode != 0:
            raise RuntimeError(f"nvbm-netns.sh {' '.join(args)}: {r.stderr}")
        return r.stdout

    sh("up")
    try:
        yield prefix, sh
    finally:
        sh("down")
        assert not any(line.startswith(prefix) for line in subprocess.run(
            ["ip", "netns", "list"], capture_output=True, text=True).stdout.splitlines())


def _start(cluster, prefix: str, rec: Path) -> None:
    rig = str(rec / "rig.toml")
    deploy = REPO / "deploy"
    cluster.start("backend", "backend", "--zenoh", str(deploy / "rover.json5"), "--rig", rig, "--estimators", "tdkf",
                  netns=f"{prefix}rover")
    time.sleep(1.0)
    cluster.start("station", "station", "--zenoh", str(deploy / "ground.json5"), "--connect", "tcp/10.77.2.1:7447",
                  "--out", str(cluster.out / "station"), "--view", "none", netns=f"{prefix}ground")
    cluster.start("frontend", "frontend", "--zenoh", str(deploy / "uav.json5"), "--connect", "tcp/10.77.1.1:7447",
                  "--rig", rig, netns=f"{prefix}uav")
    cluster.start("play", "play", str(rec), "--zenoh", str(deploy / "uav.json5"), "--connect", "tcp/10.77.1.1:7447",
                  "--wait-for", "frontend,backend,station", netns=f"{prefix}uav")


def _stop(cluster, drain_s: float = 1.0) -> dict:
    assert cluster.wait("play", 120) == 0, cluster.log("play")[-2000:]
    time.sleep(drain_s)  # what is still in flight reaches the station
    for name in ("frontend", "backend", "station"):
        assert cluster.stop(name) == 0, cluster.log(name)[-3000:]
    return json.loads((cluster.out / "station" / "report.json").read_text())


def test_five_second_link_outage(cluster, netns, square_long):
    prefix, sh = netns
    _start(cluster, prefix, square_long)
    cluster.wait_log("play", "play_start")
    # down 1 s into the 10 s replay: the link's return (a reconnect within the 1 s retry period, then the
    # TDKF's fresh fix) leaves ~2 s of estimates to check (2 s in left ~1 s: a clean-clone run saw 44 > 50 fail)
    time.sleep(1.0)
    sh("link-down")
    time.sleep(5.0)
    sh("link-up")
    rep = _stop(cluster)
    # the station saw the UAV go and come back (liveliness, 2 s lease)
    fe_events = [e for e in rep["links"] if e["role"] == "frontend"]
    assert [e["alive"] for e in fe_events][:3] == [True, False, True], fe_events
    gap = max(rep["outages"]["tdkf"], key=lambda g: g["duration_s"])
    assert 4.0 <= gap["duration_s"] <= 8.0, gap
    t, e = position_errors(cluster.out / "station", square_long, "tdkf")
    after = e[t >= gap["to_t_s"] + 1.0]
    assert after.size > 50
    assert np.max(after) < 0.03, np.max(after)
    # raw events stayed on the UAV: the station (another host) never got them
    assert "events" not in rep["streams"]


@pytest.mark.skipif(shutil.which("nft") is None, reason="needs nftables (`nft`) for the packet-loss rule")
def test_twenty_percent_packet_loss(cluster, netns, square_long):
    # 10 s, not 3: under this loss the link's TCP stalls for a fraction of a second at a time (and at
    # connection set-up), and the front end's DROP publishers let what a stall holds back go
    square3 = square_long
    prefix, sh = netns
    sh("loss", "20")
    _start(cluster, prefix, square3)
    # TCP's retransmissions hold messages back for up to a second or so: let them drain before the nodes stop
    rep = _stop(cluster, drain_s=5.0)
    # most of the UAV's IMU stream crossed the link (10 s at 200 Hz; DROP publishers may let a stall go)
    assert rep["streams"].get("imu", {}).get("rx", 0) >= 1000, rep["streams"]
    assert "tdkf" in rep["estimates"], (rep, cluster.log("backend")[-1500:], cluster.log("frontend")[-1500:])
    est = rep["estimates"]["tdkf"]
    assert est["ratio"] >= 0.95, est  # of what the back end published, reached the ground station
    # no process died (checked in _stop); the filter kept tracking through the loss. The truth stream
    # may lose batches too, so the errors are taken against the recording's ground truth
    _t, e = position_errors(cluster.out / "station", square3, "tdkf")
    assert e.size > 100
    assert np.median(e) < 0.02, np.median(e)
