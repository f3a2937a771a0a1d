"""The live moving rover on loopback (issue 17): the rover-side player's IMU reaches the back end, whose TDKF
runs the rover IMU model with the rover's clock found by the clock sync; the rover player killed mid-run: no
crash, the station sees ``rover_imu: stale`` within 1 s of the last rover sample, the estimates go on (the
constant-velocity model)."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from . import inject_bad
from .conftest import free_port, position_errors, wait_port

OFFSET_S = 0.2  # the rover computer's clock runs 0.2 s ahead of the UAV's (--clock-offset-s on both rover nodes)


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Path:
    """8 s of rover-drive (seed 0): the rover at up to 1.5 m/s and 30-40 deg/s, its IMU at 200 Hz."""
    from nvbm.sim.generate import run_sim

    return Path(run_sim("rover-drive", tmp_path_factory.mktemp("rec") / "drive8", seed=0, duration_s=8.0,
                        fmt="npz", progress=False))


def _start(cluster, rec: Path, hub: str, local: str):
    rig = str(rec / "rig.toml")
    common = ["--no-shm"]
    waits = ["--wait-for", "frontend,backend,station", "--wait-s", "300"]
    # (-v: the back end logs its info lines, the rover model changes among them)
    cluster.start("backend", "-v", "backend", "--rig", rig, "--mode", "router", "--listen", hub, "--estimators", "tdkf",
                  "--clock-offset-s", str(OFFSET_S), *common)
    wait_port(hub)
    cluster.start("station", "station", "--out", str(cluster.out / "station"), "--mode", "client", "--connect", hub,
                  "--view", "none", *common)
    cluster.start("frontend", "frontend", "--rig", rig, "--mode", "client", "--connect", hub, "--local", local, *common)
    cluster.start("rover-play", "play", str(rec), "--role", "rover", "--mode", "client", "--connect", hub,
                  "--clock-offset-s", str(OFFSET_S), *waits, *common)
    cluster.start("play", "play", str(rec), "--local", local, "--mode", "client", "--connect", hub, *waits, *common)


def test_rover_imu_model_live_then_the_rover_imu_stops(cluster, drive):
    hub, local = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    _start(cluster, drive, hub, local)
    cluster.wait_log("rover-play", "play_start", timeout_s=400)
    cluster.wait_log("backend", "the filter uses the rover IMU model", timeout_s=60)
    time.sleep(3.0)
    cluster.stop("rover-play", sig=signal.SIGKILL)  # the rover's IMU stops mid-run
    t_killed = time.time()
    assert cluster.wait("play", 180) == 0, cluster.log("play")[-3000:]
    inject_bad.drain(hub, cluster.last_json("play")["play"]["imu"])  # (a loaded host: the front end lags the player)
    time.sleep(1.0)
    for name in ("frontend", "backend", "station"):
        assert cluster.stop(name) == 0, cluster.log(name)[-3000:]

    be = cluster.last_json("backend")["backend"]
    assert be["errors"] == 0
    fe = cluster.last_json("frontend")["frontend"]
    assert fe["errors"] == 0
    assert fe["relative_gyro_imu"] > 0  # the LTKF had the rover's rate (the estimates' rover_w_L)
    blog = cluster.log("backend")
    assert blog.count("falls back to the constant-velocity rover model") == 1, blog[-3000:]  # said once
    assert "carried over" in blog
    # the clock sync found the rover's clock 0.2 s ahead (clock_UAV - clock_rover = -0.2 s) and the rover IMU's
    # stamps were mapped with it; tolerance 5 ms on a loaded loopback (its round trips are ~1 ms)
    assert be["clock.exchanges"] >= 10
    assert be["clock.offset_ms"] == pytest.approx(-1e3 * OFFSET_S, abs=5.0)
    assert be["rover_imu.clock_offset_ms"] == pytest.approx(-1e3 * OFFSET_S, abs=5.0)
    assert be["rover_imu.samples"] > 200

    rep = json.loads((cluster.out / "station" / "report.json").read_text())
    ri = rep["rover_imu"]
    seq = [(c["state"], c["model"]) for c in ri["changes"]]
    assert ("ok", "imu") in seq and seq[-1] == ("stale", "constant-velocity"), seq
    assert seq.index(("ok", "imu")) < len(seq) - 1
    stale = next(c for c in ri["changes"] if c["state"] == "stale")  # (then the fallback, at once or when the
    fallback = ri["changes"][-1]  # UAV's data passes the last rover sample, if it lagged)
    # the station's receive time of the change against the back end's arrival time of the last rover sample
    # (one host, one wall clock): the target is 1 s (the back end declares it after 0.3 s)
    late = stale["recv_wall_s"] - stale["last_rx_wall_s"]
    assert 0.3 <= late <= 1.0, (late, ri)
    assert stale["last_rx_wall_s"] <= t_killed + 1.0  # (samples in flight at the kill arrive after it on a loaded host)

    # the estimates went on after the change, with the constant-velocity model
    t, e = position_errors(cluster.out / "station", drive, "tdkf")
    assert np.isfinite(e).all()
    after = t > fallback["t_s"] + 0.5
    assert after.sum() > 100, (after.sum(), stale)
    assert float(np.mean(e[after])) < 0.1, float(np.mean(e[after]))
    assert rep["estimates"]["tdkf"]["ratio"] >= 0.9
    # ... and before it with the rover IMU model (offline: 1.9 mm mean per axis on this drive's first 5 s)
    t_imu = next(c["t_s"] for c in ri["changes"] if (c["state"], c["model"]) == ("ok", "imu"))
    during = (t > t_imu + 0.5) & (t < stale["t_s"] - 0.5)
    assert during.sum() > 100
    print("rover IMU live: mean |e| %.1f mm under the IMU model, %.1f mm after the fallback; stale %.2f s after the "
          "last sample" % (1e3 * np.mean(e[during]), 1e3 * np.mean(e[after]), late))
    assert float(np.mean(e[during])) < 0.02, float(np.mean(e[during]))


def test_rover_flags_refused_with_one_line(tmp_path, capsys):
    """Bad --rover-model / --clock-offset-s: one error line and exit 2, before a session opens."""
    from nvbm.cli import main
    from nvbm.messages.events import make_events, make_imu
    from nvbm.messages.recording import write_recording
    from nvbm.sim.scenarios import get_scenario

    rng = np.random.default_rng(0)
    rec = write_recording(tmp_path / "plain", get_scenario("tiny").rig,
                          make_events(np.sort(rng.uniform(0, 0.1, 20)), rng.integers(0, 300, 20),
                                      rng.integers(0, 200, 20), rng.integers(0, 2, 20)),
                          make_imu(np.arange(20) * 0.005, rng.normal(size=(20, 3)), rng.normal(size=(20, 3))), None)
    rig = str(Path(rec) / "rig.toml")
    cases = [
        (["backend", "--rig", rig, "--rover-model", "imu"], "--rover-model imu: the rig"),
        (["backend", "--rig", rig, "--rover-model", "moving"], "--rover-model 'moving': expected static, constant-velocity or imu"),
        (["backend", "--rig", rig, "--clock-offset-s", "nan"], "--clock-offset-s nan: expected a finite number"),
        (["play", str(rec), "--clock-offset-s", "0.1"], "--clock-offset-s: only with --role rover"),
        (["play", str(rec), "--role", "rover", "--clock-offset-s", "inf"], "--clock-offset-s inf: expected a finite"),
        (["up", "tiny", "--out", str(tmp_path / "up"), "--rover-model", "moving"], "--rover-model 'moving'"),
    ]
    for argv, msg in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert "nvbm: error: " in err and msg in err, (argv, err)
        assert err.count("\n") == 1, err
    assert not (tmp_path / "up").exists()
