"""Faults on loopback: malformed / unknown-version payloads, a back-end restart mid-run."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import numpy as np

from . import inject_bad
from .conftest import free_port, position_errors, wait_port



def _start_all(cluster, rec: Path, hub: str, local: str, rate: float = 1.0, backend_name: str = "backend"):
    rig = str(rec / "rig.toml")
    common = ["--no-shm"]
    cluster.start(backend_name, "backend", "--rig", rig, "--mode", "router", "--listen", hub, "--estimators", "tdkf",
                  *common)
    wait_port(hub)
    cluster.start("station", "station", "--out", str(cluster.out / "station"), "--mode", "client", "--connect", hub,
                  "--view", "none", *common)
    cluster.start("frontend", "frontend", "--rig", rig, "--mode", "client", "--connect", hub, "--local", local, *common)
    cluster.start("play", "play", str(rec), "--rate", str(rate), "--local", local, "--mode", "client", "--connect", hub,
                  "--wait-for", "frontend,backend,station", *common)


def test_malformed_payloads_are_counted_and_never_crash_a_node(cluster, square3):
    hub, local = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    _start_all(cluster, square3, hub, local)
    # (the injector waits for the nodes' tokens: a front end still in its warm-up counted 12 of 80 once)
    assert inject_bad.sent(inject_bad.start(hub, "--rounds", "20")) == 20 * 4 * 4
    assert cluster.wait("play", 60) == 0
    inject_bad.drain(hub, cluster.last_json("play")["play"]["imu"])  # a loaded host's front end lags the player
    for name in ("frontend", "backend", "station"):
        assert cluster.stop(name) == 0, cluster.log(name)[-3000:]
    be = cluster.last_json("backend")["backend"]
    fe = cluster.last_json("frontend")["frontend"]
    assert be["rx_errors"] >= 20 * 4 * 2  # imu + tracks garbage (the back end subscribes to both)
    assert fe["rx_errors"] >= 20 * 4  # garbage on estimate/tdkf
    rep = json.loads((cluster.out / "station" / "report.json").read_text())
    for stream in ("imu", "tracks", "nvbm", "tdkf"):
        assert rep["rx_errors"][stream] >= 20 * 4, (stream, rep["rx_errors"])
    assert "dropped a bad payload" in cluster.log("backend")
    # the good data still went through
    assert rep["estimates"]["tdkf"]["ratio"] >= 0.95
    assert rep["tdkf_metrics"]["position_error_norm_mean_m"] < 0.02


def test_backend_restart_mid_run(cluster, square_long):
    """Kill the back end (the hub) 3 s into the run, restart it 1 s later: the front end keeps tracking on
    the gyro, the clients reconnect, the filter re-initialises and is back within 1 s."""
    hub, local = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    _start_all(cluster, square_long, hub, local)
    cluster.wait_log("play", "play_start")
    time.sleep(3.0)
    cluster.stop("backend", sig=signal.SIGKILL)
    time.sleep(1.0)
    cluster.start("backend2", "backend", "--rig", str(square_long / "rig.toml"), "--mode", "router", "--listen", hub,
                  "--estimators", "tdkf", "--no-shm")
    assert cluster.wait("play", 90) == 0
    inject_bad.drain(hub, cluster.last_json("play")["play"]["imu"])  # (a loaded host: the front end lags the player)
    time.sleep(1.0)
    for name in ("frontend", "backend2", "station"):
        assert cluster.stop(name) == 0, cluster.log(name)[-3000:]
    fe = cluster.last_json("frontend")["frontend"]
    play = cluster.last_json("play")["play"]
    assert fe["imu"] == play["imu"]  # the front end never stopped (its local bus is independent)
    assert fe["gyro_only_imu"] >= 100  # >= 0.5 s on the gyro alone while the back end was away
    rep = json.loads((cluster.out / "station" / "report.json").read_text())
    assert rep["estimates"]["tdkf"]["publisher_runs"] == 2
    t, e = position_errors(cluster.out / "station", square_long, "tdkf")
    gaps = np.diff(t)
    k = int(np.argmax(gaps))
    assert gaps[k] > 0.5, "no gap in the estimates: the back end did not go away"
    t_reinit = t[k + 1]
    after = e[t >= t_reinit + 1.0]
    assert after.size > 100
    assert np.max(after) < 0.03, np.max(after)  # re-converged within 1 s (offline: ~4 mm max)
