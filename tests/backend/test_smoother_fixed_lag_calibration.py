"""The smoother's gravity direction and online calibration (issue 16, the fixed-lag form; the
gravity direction in both forms).

Flights from ``test_smoother.make_flight`` (exact IMU from analytic derivatives plus noise and
bias, 0.3 px centroids at 100 Hz), with the specific force re-derived for a rover on a slope:
``f_B = R_LB^T (a_L - g_L)`` with ``g_L`` tilted 8 deg about L's x and 5 deg about its y (9.4 deg).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nvbm.backend.smoother import BatchSmoother, FixedLagSmoother, SmootherConfig
from nvbm.backend.smoother.calibration import calibration_online
from nvbm.backend.smoother.factors import GRAVITY_KEY, Factors
from nvbm.messages.calibration import Calibration
from nvbm.messages.rig import Uncertainty

from test_smoother import errors, make_flight, truth

G = 9.81
DOWN = np.array([0.0, 0.0, -1.0])


def slope_direction(tx_deg=8.0, ty_deg=5.0) -> np.ndarray:
    """Gravity's direction in L for a rover turned ``tx_deg`` about x, then ``ty_deg`` about y."""
    return Rotation.from_euler("xy", [tx_deg, ty_deg], degrees=True).inv().apply(DOWN)


def on_slope(flight, d: np.ndarray):
    """The same flight over a rover whose L has gravity along ``d``: only the specific force changes."""
    R, *_ = truth(flight.imu_t)
    acc = flight.acc + np.einsum("nji,j->ni", R, G * (DOWN - d))  # f_B = R^T (a - g_L)
    return dataclasses.replace(flight, acc=acc)


def angle_deg(a, b) -> float:
    return math.degrees(math.acos(float(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


def with_gravity(rig, d):
    return dataclasses.replace(rig, imu=dataclasses.replace(rig.imu, gravity_direction_L=tuple(float(x) for x in d)))


def batch_errors(flight, ests, t_from=1.0):
    k = np.searchsorted(flight.nv_t, [e.t_s for e in ests])
    return np.array([np.linalg.norm(e.p_LB - flight.p[i]) for e, i in zip(ests, k) if flight.nv_t[i] >= t_from])


@pytest.fixture(scope="module")
def level():
    return make_flight(6.0, seed=1)


@pytest.fixture(scope="module")
def slope(level):
    return on_slope(level, slope_direction())


@pytest.fixture(scope="module")
def level_fixed_lag(level):
    sm = FixedLagSmoother(level.rig)
    return sm, level.feed(sm)


@pytest.fixture(scope="module")
def tilt_rig(level):
    """The level rig (it does not know of the slope) declaring that gravity may be 10 deg off."""
    return dataclasses.replace(level.rig, uncertainty=Uncertainty(gravity_tilt_deg=10.0))


@pytest.fixture(scope="module")
def slope_fixed_lag(slope, tilt_rig):
    sm = FixedLagSmoother(tilt_rig)
    return sm, slope.feed(sm)


# -- the rig's gravity vector ------------------------------------------------------------------


def test_level_rig_keeps_the_upright_params(level):
    f = Factors(level.rig, SmootherConfig())
    assert np.array_equal(f.imu_params.n_gravity, [0.0, 0.0, -G])
    assert not f.estimate_gravity and f.gravity_keys() == []


@pytest.mark.parametrize("imu_factor", ["combined", "imu+between"])
def test_preintegration_uses_the_rigs_gravity_vector(level, imu_factor):
    d = slope_direction()
    rig = with_gravity(level.rig, d)
    f = Factors(rig, SmootherConfig(imu_factor=imu_factor))
    np.testing.assert_allclose(f.imu_params.n_gravity, G * d, rtol=0, atol=1e-12)
    a, w = f.hover_sample(np.eye(3))  # a body at rest in L measures -g
    np.testing.assert_allclose(a, -G * d, atol=1e-12)
    assert not w.any()


def test_known_slope_is_as_accurate_as_level(level, slope, level_fixed_lag):
    """A rig that declares the slope's gravity direction: the fixed-lag smoother on the slope is as
    accurate as on a level rover (here the same flight: within 10 %); the level rig on the slope is
    several times worse (what the declared direction fixes)."""
    d = slope_direction()
    pos_level = errors(level, level_fixed_lag[1])[0].mean()
    sm = FixedLagSmoother(with_gravity(level.rig, d))
    pos_known = errors(slope, slope.feed(sm))[0].mean()
    assert pos_known <= 1.1 * pos_level
    sm = FixedLagSmoother(level.rig)
    pos_unaware = errors(slope, slope.feed(sm))[0].mean()
    assert pos_unaware > 3.0 * pos_level


# -- the estimated gravity direction -----------------------------------------------------------


def test_tilt_is_estimated_by_the_fixed_lag_smoother(level, slope, level_fixed_lag, slope_fixed_lag):
    """Level rig with ``gravity_tilt_deg = 10`` on a 9.4 deg slope: the direction is found within
    0.2 deg on this 6 s flight (its posterior sigma, ~0.4 deg, is honest: accelerometer bias and
    tilt separate only as the body turns), and the position error is within 1.5x of the level
    rover's. The calibration reports it, with a version that grows."""
    sm, ests = slope_fixed_lag
    d = slope_direction()
    cal = sm.calibration()
    assert isinstance(cal, Calibration)
    assert angle_deg(cal.gravity_direction_L, d) < 0.2
    assert 0.05 < cal.sigma.gravity_tilt_deg < 2.0
    assert cal.version > 100 and "gravity_tilt_deg" in cal.observed
    assert sm.stats["resets"] == 0 and sm.stats["reseeds"] == 0
    pos_level = errors(level, level_fixed_lag[1])[0].mean()
    pos_slope = errors(slope, ests)[0].mean()
    assert pos_slope <= 1.5 * pos_level


def test_tilt_is_estimated_by_the_batch_smoother(level, slope, tilt_rig):
    b = BatchSmoother(level.rig)
    level.feed(b)
    pos_level = batch_errors(level, b.solve()).mean()
    b = BatchSmoother(tilt_rig)
    slope.feed(b)
    pos_slope = batch_errors(slope, b.solve()).mean()
    assert angle_deg(b.gravity_direction_L, slope_direction()) < 0.2
    assert pos_slope <= 1.5 * pos_level


def test_batch_two_stage_keeps_the_estimated_tilt(level, slope, tilt_rig):
    """Tilt declared beside other calibration (the batch's two-stage solve): the pose stage keeps
    the calibration stage's gravity direction, so the slope still costs at most 1.5x."""
    b = BatchSmoother(level.rig)
    level.feed(b)
    pos_level = batch_errors(level, b.solve()).mean()
    rig = dataclasses.replace(tilt_rig, uncertainty=dataclasses.replace(tilt_rig.uncertainty, principal_px=0.5))
    b = BatchSmoother(rig)
    slope.feed(b)
    pos_slope = batch_errors(slope, b.solve()).mean()
    cal = b.calibration()
    assert angle_deg(b.gravity_direction_L, slope_direction()) < 0.2
    assert angle_deg(cal.gravity_direction_L, slope_direction()) < 0.2
    assert pos_slope <= 1.5 * pos_level


def test_fixed_calibration_ignores_the_declared_tilt(level, tilt_rig, level_fixed_lag):
    """``calibration="fixed"`` with ``[uncertainty]`` declared: today's estimates bit for bit."""
    cfg = SmootherConfig(calibration="fixed")
    assert not calibration_online(tilt_rig, cfg.calibration) and calibration_online(tilt_rig, "auto")
    sm = FixedLagSmoother(tilt_rig, cfg)
    ests = level.feed(sm, n=150)
    for a, b in zip(ests, level_fixed_lag[1][:150]):
        assert (a is None) == (b is None)
        if a is not None:
            assert np.array_equal(a.p_LB, b.p_LB) and np.array_equal(a.R_LB, b.R_LB)
            assert np.array_equal(a.v_L, b.v_L) and np.array_equal(a.cov_pose, b.cov_pose)
    cal = sm.calibration()
    assert cal.version == 0 and np.array_equal(cal.gravity_direction_L, DOWN)


def test_gravity_survives_a_reseed(slope, tilt_rig):
    """A GTSAM failure re-seeds a fresh smoother: the gravity variable comes back under a prior
    from its last estimate and marginal, and the estimate carries on."""
    sm = FixedLagSmoother(tilt_rig)
    n = 300
    slope.feed(sm, n=n)
    before = sm.calibration().gravity_direction_L
    sm._reseed_next = True  # what a failed deferred marginalisation leaves
    ests = slope.feed(sm, n=n + 100)  # (feeds from the start again: the old windows are skipped)
    assert sm.stats["reseeds"] == 1 and sm.stats["resets"] == 0
    assert sm._smoother.getISAM2().valueExists(GRAVITY_KEY)
    assert angle_deg(sm.calibration().gravity_direction_L, before) < 0.2
    assert ests[-1] is not None


# -- online calibration ------------------------------------------------------------------------

#: The issue's real calibration (a pinhole lens: no distortion), LEDs surveyed to 2 mm, declared 3 mm.
REAL = Uncertainty(focal_rel=0.003, principal_px=0.5, R_CB_deg=0.15, t_CB_m=0.003, time_offset_s=0.001)


def declared(rig, sigma_m=0.003):
    lms = tuple(dataclasses.replace(lm, position_sigma_m=sigma_m) for lm in rig.landmarks)
    return dataclasses.replace(rig, landmarks=lms)


def feed_shifted(flight, sm, dt_imu):
    """``flight.feed`` with the IMU put on the camera clock by a rig whose offset is ``dt_imu`` off."""
    out, i = [], 0
    for k, t in enumerate(flight.nv_t):
        while i < flight.imu_t.size and flight.imu_t[i] + dt_imu <= t:
            sm.add_imu(flight.imu_t[i] + dt_imu, flight.acc[i], flight.gyro[i], predict=False)
            i += 1
        out.append(sm.add_nvbm(t, *flight.nvbm(k)))
    return out


def test_fixed_calibration_with_the_table_is_todays_smoother(level):
    """A rig declaring every calibration uncertainty, run with ``calibration="fixed"``: the same
    estimates, bit for bit, as the same rig without the table (the default, "auto")."""
    n = 120
    rig = declared(level.rig)
    a = level.feed(FixedLagSmoother(rig), n=n)
    sm = FixedLagSmoother(dataclasses.replace(rig, uncertainty=REAL), SmootherConfig(calibration="fixed"))
    b = level.feed(sm, n=n)
    assert sum(e is not None for e in a) > 100
    for x, y in zip(a, b):
        assert (x is None) == (y is None)
        if x is not None:
            assert np.array_equal(x.p_LB, y.p_LB) and np.array_equal(x.R_LB, y.R_LB)
            assert np.array_equal(x.bias_acc, y.bias_acc) and np.array_equal(x.cov_pose, y.cov_pose)
    assert sm.calibration().version == 0


def test_fixed_lag_holds_the_intrinsics_by_default(level):
    """By default the fixed-lag form makes no variable of the intrinsics (fixed_lag.ESTIMATE_INTRINSICS):
    its calibration reports the rig's camera with the declared sigmas, not observed; the mount
    and the map are variables."""
    from gtsam.symbol_shorthand import E, K

    sm = FixedLagSmoother(dataclasses.replace(declared(level.rig), uncertainty=REAL))
    assert E(0) in sm._cal.keys and K(0) not in sm._cal.keys
    level.feed(sm, n=150)
    cal = sm.calibration()
    assert cal.version > 0 and cal.camera == level.rig.camera
    assert cal.sigma.focal_rel == REAL.focal_rel and "focal_rel" not in cal.observed


@pytest.fixture(scope="module")
def miscalibrated_runs():
    """Three seeds of calibration errors drawn from REAL (and 2 mm per LED axis) on 6 s flights,
    the intrinsics (focal length included) and one persistent map estimated too
    (``ESTIMATE_INTRINSICS``, ``calibration.ESTIMATE_FOCAL``, ``PERSISTENT_MAP``, all off by default): (errors fixed, errors online, true
    focal error drawn, online focal error, calibration) per seed."""
    from nvbm.backend.smoother import calibration, fixed_lag
    from nvbm.sim.calibration_errors import miscalibrate

    mp = pytest.MonkeyPatch()
    mp.setattr(calibration, "ESTIMATE_FOCAL", True)  # the focal length is held by default too
    mp.setattr(fixed_lag, "ESTIMATE_INTRINSICS", True)
    mp.setattr(fixed_lag, "PERSISTENT_MAP", True)
    out = []
    for seed in (1, 2, 3):
        fl = make_flight(6.0, seed=seed)
        rig, _ = miscalibrate(fl.rig, seed, uncertainty=REAL, landmark_sigma_m=0.002)
        rig = declared(rig)
        dt = rig.camera_imu.time_offset_s - fl.rig.camera_imu.time_offset_s
        fixed = errors(fl, feed_shifted(fl, FixedLagSmoother(rig, SmootherConfig(calibration="fixed")), dt))[0].mean()
        sm = FixedLagSmoother(rig)
        online = errors(fl, feed_shifted(fl, sm, dt))[0].mean()
        cal = sm.calibration()
        out.append((fixed, online, rig.camera.fx / fl.rig.camera.fx - 1.0, cal.camera.fx / fl.rig.camera.fx - 1.0, cal))
    mp.undo()
    return out


def test_online_calibration_improves_miscalibrated_flights(miscalibrated_runs):
    """With the intrinsics estimated, on these flights (white 0.3 px centroids) every seed's
    online error is below the fixed one's, by 8 % or more on average, and its focal length is
    closer to the truth. (On 6 s flights the focal length moves a fraction of the way: at ~6 m
    it is weakly observable, through the map's perspective. On the simulated pipeline's
    correlated centroids it is not reliable: see fixed_lag.py, why it is off by default.)"""
    gains = []
    for fixed, online, focal_drawn, focal_online, cal in miscalibrated_runs:
        assert online < fixed
        assert abs(focal_online) < abs(focal_drawn)
        assert cal.version > 100 and "focal_rel" in cal.observed
        gains.append(1.0 - online / fixed)
    assert np.mean(gains) > 0.08
