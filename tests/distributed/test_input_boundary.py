"""The nodes' input boundary across processes (#14 items 2, 3): poisoned IMU times, an oversized IMU batch,
a recording replayed into running nodes. Loopback, the cluster fixtures of conftest.py.

A clean run of square3 delivers >= 95 % of its 600 IMU samples as TDKF estimates at the station
(test_faults_local, test_nvbm_up); the floors here are 90 %.
"""

from __future__ import annotations

import json
from pathlib import Path

from .conftest import free_port, position_errors
from .inject_bad import drain, sent, start
from .test_faults_local import _start_all

FLOOR = 0.9


def _start_nodes(cluster, rec: Path, hub: str, local: str) -> None:
    """_start_all without the player: the nodes, so that bad input can come before the first good sample."""
    cluster.start_nodes(rec, hub, local)


def _play(cluster, name: str, rec: Path, hub: str, local: str) -> None:
    cluster.start(name, "play", str(rec), "--local", local, "--mode", "client", "--connect", hub,
                  "--wait-for", "frontend,backend,station", "--no-shm")


def _stop_nodes(cluster) -> tuple[dict, dict, dict]:
    for name in ("frontend", "backend", "station"):
        assert cluster.stop(name) == 0, cluster.log(name)[-3000:]
    be = cluster.last_json("backend")["backend"]
    fe = cluster.last_json("frontend")["frontend"]
    rep = json.loads((cluster.out / "station" / "report.json").read_text())
    return be, fe, rep


def test_poisoned_and_oversized_imu_input_does_not_stop_the_filter(cluster, square3):
    """IMU samples at t = 1e300, 1e6 and NaN, a 140,000-sample batch and a 2-times-1-accel batch, on the hub
    (back end, station) and on the UAV's bus (front end) before the replay -- the first IMU any node
    sees -- and again on the hub during it (1e6, -1e3 behind, NaN, 140k): the TDKF delivers as a clean
    run does, each bad sample is counted, the logs stay short and hold no traceback. (Before: 0
    estimates after one such sample; the 140k batch took ~45 min to drain.)"""
    hub, local = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    _start_nodes(cluster, square3, hub, local)
    before = ("--imu-times", "1e300,1e6,nan", "--big-imu", "140000", "--mismatch")
    inj = [start(hub, *before), start(local, *before, peer=True, wait_for="frontend")]
    assert [sent(p) for p in inj] == [5, 5]
    during = start(hub, "--imu-times", "1e6,-1e3,nan", "--big-imu", "140000", "--after-imu", "200")  # 1 s in
    _play(cluster, "play", square3, hub, local)
    assert sent(during) == 4
    assert cluster.wait("play", 60) == 0
    n_imu = cluster.last_json("play")["play"]["imu"]
    drain(hub, n_imu)
    be, fe, rep = _stop_nodes(cluster)
    assert be["published"]["tdkf"] >= FLOOR * n_imu, (be, n_imu)
    tdkf = rep["estimates"]["tdkf"]
    assert tdkf["received"] >= FLOOR * n_imu and tdkf["ratio"] >= 0.95, tdkf
    assert rep["tdkf_metrics"]["position_error_norm_mean_m"] < 0.02
    # counted: 1e300, 1e6 before the clock (unsettled), 1e6 ahead and -1e3 behind during the replay;
    # NaN, 140k and the mismatch rejected by the codec
    assert be["time_dropped.imu"] == 4 and be["clock.unsettled"] == 2, be
    assert be["clock.ahead"] == 1 and be["clock.behind"] == 1 and be["clock.restarts"] == 0, be
    assert be["rx_errors"] == 5, be
    assert fe["time_dropped.imu"] == 2 and fe["rx_errors"] == 3 and fe["imu"] == n_imu, fe
    assert rep["rx_errors"]["imu"] == 5, rep["rx_errors"]  # the station decodes the IMU key too
    for name in ("backend", "frontend", "station"):
        text = cluster.log(name)
        assert "Traceback" not in text, text[-3000:]
        assert text.count("\n") < 40, text[-3000:]  # rate-limited: a few lines, not thousands
    assert "dropped a bad payload on imu" in cluster.log("backend")
    assert "dropped an IMU sample" in cluster.log("backend")


def test_a_recording_replayed_twice_restarts_the_estimators_once(cluster, square3):
    """The same recording played twice into running nodes: the front end and the back end each log one
    restart of their source and start afresh, the estimates go on through the second pass, the station's
    series is the second pass. (Before: 0 new estimates, 799 tracks_late -- every track of the second pass
    -- nothing logged.)"""
    hub, local = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    _start_all(cluster, square3, hub, local)
    assert cluster.wait("play", 60) == 0
    _play(cluster, "play2", square3, hub, local)
    assert cluster.wait("play2", 60) == 0
    n_imu = cluster.last_json("play")["play"]["imu"] + cluster.last_json("play2")["play"]["imu"]
    drain(hub, n_imu)
    be, fe, rep = _stop_nodes(cluster)
    assert be["published"]["tdkf"] >= FLOOR * n_imu, (be, n_imu)
    assert be["clock.restarts"] == 1 and fe["clock.restarts"] == 1, (be, fe)
    assert cluster.log("backend").count("started again") == 1 and cluster.log("frontend").count("started again") == 1
    # the first pass's last samples may come after the restart (Zenoh orders one key only: a restart seen
    # on the tracks first, the IMU's tail behind it): a few dropped, never the second pass
    assert be["tracks_late"] < 0.1 * n_imu and be["time_dropped.imu"] <= 10 and be["clock.behind"] == 0, be
    assert fe["imu"] == n_imu, fe
    tdkf = rep["estimates"]["tdkf"]
    assert tdkf["restarts"] == 1 and tdkf["received"] >= FLOOR * n_imu / 2, tdkf
    t, e = position_errors(cluster.out / "station", square3, "tdkf")
    assert t.size >= FLOOR * n_imu / 2 and (e < 0.03).mean() > 0.95, (t.size, e.max())
