"""backend/rover_live.py: the rover IMU fed sample by sample gives the offline RoverMotion's values; the
stream's states (absent, ok, stale) and the model in use, the fallback's carried-over state, the resume."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nvbm.backend.rover import CV_ACCEL_BIAS_RANDOM_WALK, RoverModelError, RoverMotion
from nvbm.backend.rover_live import LiveRover, LiveRoverMotion, live_rover_model
from nvbm.messages.events import make_imu
from nvbm.messages.rig import RoverImu
from nvbm.sim.scenarios import get_scenario

CFG = RoverImu(R_LR=Rotation.from_euler("z", 30, degrees=True).as_matrix(), t_LR=[0.2, 0.0, 0.3], rate_hz=200.0,
               gyro_noise_density=2e-4, accel_noise_density=1e-3, gyro_random_walk=2e-5, accel_random_walk=2e-4,
               time_offset_s=0.004)


def _samples(n=600, seed=0, t0=0.0):
    rng = np.random.default_rng(seed)
    t = t0 + np.arange(n) * 0.005
    w = np.stack([0.1 * np.sin(t), 0.05 * np.cos(2 * t), 0.5 * np.sin(0.7 * t)], -1) + rng.normal(0, 0.01, (n, 3))
    f = np.array([0.3, 0.1, 9.81]) + rng.normal(0, 0.05, (n, 3))
    return make_imu(t, f, w)


def test_sample_by_sample_gives_the_offline_rover_motion():
    s = _samples()
    off = RoverMotion(s, CFG, gravity=9.81)
    live = LiveRoverMotion(CFG, gravity=9.81, keep_s=10.0)
    seen = []
    for j, r in enumerate(s.tolist()):
        assert live.add(r[0], r[1:4], r[4:7])
        if j in (150, 400):  # what the filter reads live: a half-window old sample has its final value
            tq = float(s["t"][j - 11]) + CFG.time_offset_s
            seen.append((tq, live.at(tq)))
    assert not LiveRoverMotion(CFG, gravity=9.81).ready
    for tq in (0.7, 1.3, 2.2, 2.99):  # every quantity, to rounding (alpha: the same local fit)
        for a, b in zip(off.at(tq), live.at(tq)):
            np.testing.assert_allclose(b, a, atol=1e-9)
    for tq, vals in seen:
        for a, b in zip(off.at(tq), vals):
            np.testing.assert_allclose(b, a, atol=1e-9)
    # the clock-sync offset moves the lookup, not the table
    live.offset_s = CFG.time_offset_s + 0.25
    for a, b in zip(off.at(1.3), live.at(1.3 + 0.25)):
        np.testing.assert_allclose(b, a, atol=1e-9)


def test_repeated_or_non_finite_samples_are_refused():
    live = LiveRoverMotion(CFG, gravity=9.81)
    assert live.add(0.0, (0, 0, 9.8), (0, 0, 0))
    assert not live.add(0.0, (0, 0, 9.8), (0, 0, 0))
    assert not live.add(0.01, (np.nan, 0, 9.8), (0, 0, 0))
    assert not live.add(np.inf, (0, 0, 9.8), (0, 0, 0))
    assert live.n == 1


def _rig():
    return replace(get_scenario("tiny").rig, rover_imu=CFG)


def test_auto_is_static_until_the_imu_model_can_run_then_imu():
    lr = LiveRover(_rig(), None, stale_s=0.3)
    assert (lr.state, lr.model, lr.active) == ("absent", "static", None)
    s = _samples(200)
    changes = []
    for j in range(s.shape[0]):
        changes.append(lr.add(s[j : j + 1], now_s=j * 0.005, wall_s=1000.0 + j * 0.005))
        if float(s["t"][j]) < 0.5 - 1e-9:
            assert lr.model == "static", j
    assert lr.model == "imu" and lr.active is lr.imu and lr.state == "ok"
    assert sum(c is not None for c in changes) == 1  # one change, logged once
    assert "rover IMU model" in next(c for c in changes if c)
    assert lr.tdkf_random_walk() == lr.rw_default
    c = lr.counters()
    assert c["rover_imu.state"] == 1 and c["rover_model"] == 2 and c["rover_imu.samples"] == 200
    assert c["rover_imu.last_rx_wall_s"] == pytest.approx(1000.0 + 199 * 0.005)


def test_stale_falls_back_to_constant_velocity_with_the_state_carried_over_and_resumes():
    lr = LiveRover(_rig(), "imu", stale_s=0.3)
    assert lr.model == "constant-velocity"  # asked for imu: until it can run
    s = _samples(300)
    for j in range(s.shape[0]):
        lr.add(s[j : j + 1], now_s=j * 0.005, wall_s=j * 0.005)
    assert lr.model == "imu"
    t_last = 299 * 0.005
    assert lr.check(t_last + 0.29) is None and lr.state == "ok"  # within stale_s: nothing
    w_last, _a, _f, g_last = lr.imu.at(lr.imu.t_cam_last)
    what = lr.check(t_last + 0.31)
    assert what is not None and "constant-velocity" in what and "carried over" in what
    assert (lr.state, lr.model, lr.active) == ("stale", "constant-velocity", lr.cv)
    np.testing.assert_allclose(lr.cv.w_L, w_last)
    np.testing.assert_allclose(lr.cv.g_L, g_last)
    assert lr.tdkf_random_walk() == CV_ACCEL_BIAS_RANDOM_WALK
    np.testing.assert_array_equal(lr.t_LR, np.zeros(3))
    assert lr.check(t_last + 0.5) is None  # said once
    assert lr.counters()["rover_imu.state"] == 2
    # back: the IMU model at once, gravity's direction from the constant-velocity model
    g_cv = lr.cv.g_L.copy()
    more = _samples(3, seed=1, t0=float(s["t"][-1]) + 1.0)
    what = lr.add(more[:1], now_s=t_last + 1.0, wall_s=t_last + 1.0)
    assert what is not None and "back" in what and "carried over" in what
    assert (lr.state, lr.model) == ("ok", "imu")
    np.testing.assert_allclose(lr.imu.at(float(more["t"][0]) + CFG.time_offset_s)[3], g_cv)
    np.testing.assert_array_equal(lr.t_LR, CFG.t_LR)


def test_static_and_constant_velocity_stay_as_asked():
    s = _samples(200)
    for req in ("static", "constant-velocity"):
        lr = LiveRover(_rig(), req)
        for j in range(s.shape[0]):
            lr.add(s[j : j + 1], now_s=j * 0.005, wall_s=0.0)
        assert lr.model == req and lr.state == "ok"
        lr.check(100.0)
        assert lr.model == req and lr.state == "stale"


def test_a_rig_without_rover_imu():
    rig = get_scenario("tiny").rig
    assert rig.rover_imu is None
    lr = LiveRover(rig, None)
    lr.add(_samples(10), 0.0, 0.0)
    assert lr.model == "static"
    with pytest.raises(RoverModelError, match=r"--rover-model imu: the rig .* has no \[rover_imu\] table"):
        live_rover_model("imu", rig)
    with pytest.raises(RoverModelError, match="expected static, constant-velocity or imu"):
        live_rover_model("moving", rig)
    assert live_rover_model(None, rig) is None and live_rover_model("constant-velocity", rig) == "constant-velocity"
