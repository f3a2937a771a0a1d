"""Calibration variables in the batch smoother (backend/smoother/calibration.py, issue 16 item 3).

Synthetic flights (tests/backend/test_smoother.py's generator: exact IMU, 0.3 px white centroid
noise, 5.3-7.7 m from the 7 LEDs) made with the true rig; the smoother is given the rig with
seeded calibration errors of issue 16's sizes and the [uncertainty] table declaring them. A clock
error is the IMU fed on the wrong camera clock (as the runner does with a rig whose
``time_offset_s`` is off). The recovery flight swings its attitude four times as far as the
generator's default (rates up to ~0.5 rad/s), so that the mount and the clock are excited; its
fixture is in tests/conftest.py's SLOW_FIXTURES (seconds per batch solve).
"""

from __future__ import annotations

import math
from dataclasses import replace

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import D, E, K, L, X
from scipy.spatial.transform import Rotation

from nvbm.backend.smoother import BatchSmoother, SmootherConfig, SmootherError
from nvbm.backend.smoother.calibration import (
    CalibrationVariables, calibration_online, clock_factor, pixel_velocities,
)
from nvbm.messages.calibration import Calibration
from nvbm.messages.camera import undistort_pixels
from nvbm.messages.rig import CameraImu, Landmark, Uncertainty

import test_smoother  # noqa: E402 (tests/backend is on sys.path: rootdir-relative import)

DECLARED = Uncertainty(focal_rel=0.003, principal_px=0.5, R_CB_deg=0.15, t_CB_m=0.003, time_offset_s=0.001)
LED_SIGMA = 0.003
DURATION_S = 5.0


def _with_sigma(rig, sigma=LED_SIGMA):
    return replace(rig, landmarks=tuple(replace(lm, position_sigma_m=sigma) for lm in rig.landmarks))


def miscalibrate(rig, seed):
    """(rig with issue 16's errors and the table declared, clock error s)."""
    rng = np.random.default_rng(100 + seed)
    s = lambda: rng.choice([-1.0, 1.0])  # noqa: E731
    cam = rig.camera
    f = 1.0 + 0.003 * s()
    cam = replace(cam, fx=cam.fx * f, fy=cam.fy * f, cx=cam.cx + 0.5 * s(), cy=cam.cy + 0.5 * s())
    ax = rng.normal(size=3)
    R = Rotation.from_rotvec(math.radians(0.15) * ax / np.linalg.norm(ax)).as_matrix()
    lv = rng.normal(size=3)
    dt = 0.001 * s()
    ci = CameraImu(R @ rig.camera_imu.R_CB, np.asarray(rig.camera_imu.t_CB) + 0.003 * lv / np.linalg.norm(lv),
                   rig.camera_imu.time_offset_s + dt)
    lms = tuple(Landmark(lm.id, lm.frequency_hz, np.asarray(lm.position) + rng.normal(0.0, 0.002, 3), LED_SIGMA)
                for lm in rig.landmarks)
    return replace(rig, camera=cam, camera_imu=ci, landmarks=lms, uncertainty=DECLARED), dt


def run(flight, rig, clock_error_s=0.0, **cfg):
    """Batch over the flight with ``rig``; the IMU on the rig's (wrong by ``clock_error_s``) clock."""
    sm = BatchSmoother(rig, SmootherConfig(**cfg))
    for t, a, w in zip(flight.imu_t + clock_error_s, flight.acc, flight.gyro):
        sm.add_imu(t, a, w)
    for k, t in enumerate(flight.nv_t):
        ids, uv = flight.nvbm(k)
        sm.add_nvbm(t, ids, uv)
    est = sm.solve()
    by_t = {round(e.t_s, 6): e for e in est}
    return [by_t.get(round(t, 6)) for t in flight.nv_t], sm


errors = test_smoother.errors


def make_flight(duration_s, seed, swing=1.0):
    """test_smoother's flight with the attitude amplitudes times ``swing``, LEDs at 3 mm sigma."""
    saved = test_smoother._ANG
    c, *chans = saved
    test_smoother._ANG = (c, *[np.array([[A * swing, w, ph] for A, w, ph in terms]) for terms in chans])
    try:
        f = test_smoother.make_flight(duration_s=duration_s, seed=seed)
    finally:
        test_smoother._ANG = saved
    return replace(f, rig=_with_sigma(f.rig))


@pytest.fixture(scope="module")
def flight():
    return make_flight(2.0, seed=3)


@pytest.fixture(scope="module")
def calibration_flight():
    f = make_flight(DURATION_S, seed=3, swing=4.0)
    return f, run(f, f.rig)


# ---------------------------------------------------------------------------------------------
def _num_jacobian(factor, values, keys, dims, h=1e-6):
    cols = []
    for key, dim in zip(keys, dims):
        for j in range(dim):
            r = []
            for sgn in (1.0, -1.0):
                dv = gtsam.VectorValues()
                for kk, dd in zip(keys, dims):
                    e = np.zeros(dd)
                    if kk == key:
                        e[j] = sgn * h
                    dv.insert(kk, e)
                r.append(factor.unwhitenedError(values.retract(dv)))
            cols.append((r[0] - r[1]) / (2.0 * h))
    return np.array(cols).T


@pytest.mark.parametrize("distorted", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_clock_factor_jacobian_matches_numerical_differentiation(distorted, seed):
    rng = np.random.default_rng(seed)
    R_CB = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    T_BC = gtsam.Pose3(gtsam.Rot3(R_CB.T @ Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix()),
                       rng.normal(0, 0.05, 3))
    pose = gtsam.Pose3(gtsam.Rot3(Rotation.from_rotvec(rng.normal(0, 0.2, 3)).as_matrix()),
                       np.array([-6.0, 0.0, 1.5]) + rng.normal(0, 0.5, 3))
    point = rng.normal(0, 1.0, 3) + np.array([0, 0, 1.5])
    if distorted:
        Kc, cls = gtsam.Cal3DS2(772.5, 771.0, 0.0, 320.5, 239.0, -0.12, 0.04, 2e-4, -1e-4), gtsam.PinholeCameraCal3DS2
    else:
        Kc, cls = gtsam.Cal3_S2(772.5, 771.0, 0.0, 320.5, 239.0), gtsam.PinholeCameraCal3_S2
    values = gtsam.Values()
    values.insert(X(0), pose)
    values.insert(L(0), point)
    values.insert(E(0), T_BC)
    values.insert(K(0), Kc)
    values.insert(D(0), np.array([rng.normal(0, 0.002)]))
    z, zdot = np.array([300.0, 250.0]), rng.normal(0, 200.0, 2)
    factor = clock_factor(z, zdot, gtsam.noiseModel.Unit.Create(2), X(0), L(0), E(0), K(0), D(0), cls)
    keys, dims = [X(0), L(0), E(0), K(0), D(0)], [6, 3, 6, Kc.dim(), 1]
    A = factor.linearize(values).jacobian()[0]
    N = _num_jacobian(factor, values, keys, dims)
    assert A.shape == N.shape == (2, sum(dims))
    assert np.abs(A - N).max() < 1e-6 * max(1.0, np.abs(N).max())
    # the clock column is -zdot, and the residual is the stock projection minus the shift
    assert np.allclose(A[:, -1], -zdot)
    cam = cls(pose.compose(T_BC), Kc)
    delta = values.atVector(D(0))[0]
    assert np.allclose(factor.unwhitenedError(values), cam.project(point) - z - delta * zdot, atol=1e-12)


def test_clock_factor_with_constant_extrinsic_and_intrinsics():
    """Keys only for the variables: pose, point, delta (T_BC and K given as constants)."""
    T_BC = gtsam.Pose3(gtsam.Rot3.Ypr(0.1, 0.0, 0.0), np.array([0.1, 0.0, 0.0]))
    Kc = gtsam.Cal3_S2(700.0, 700.0, 0.0, 320.0, 240.0)
    pose = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, -5.0]))
    values = gtsam.Values()
    values.insert(X(0), pose)
    values.insert(L(0), np.array([0.2, 0.1, 0.0]))
    values.insert(D(0), np.array([0.001]))
    f = clock_factor(np.zeros(2), np.array([50.0, 10.0]), gtsam.noiseModel.Unit.Create(2), X(0), L(0), T_BC, Kc, D(0))
    assert list(f.keys()) == [X(0), L(0), D(0)]
    A = f.linearize(values).jacobian()[0]
    assert np.abs(A - _num_jacobian(f, values, [X(0), L(0), D(0)], [6, 3, 1])).max() < 1e-5


def test_pixel_velocities_from_neighbouring_windows():
    t = [0.0, 0.01, 0.02, 0.1]
    z = lambda tt: np.array([[100.0 + 300.0 * tt, 50.0 - 80.0 * tt]])  # noqa: E731
    rows = [(np.array([1]), z(tt)) for tt in t]
    rows[1] = (np.array([2, 1]), np.vstack([[0.0, 0.0], z(0.01)]))
    v = pixel_velocities(t, rows)
    assert np.allclose(v[0], [[300.0, -80.0]])  # one-sided (forward)
    assert np.allclose(v[1][1], [300.0, -80.0])  # central
    assert np.all(np.isnan(v[1][0]))  # landmark 2 seen once
    assert np.allclose(v[2], [[300.0, -80.0]])  # one-sided (backward): the next window is 80 ms away
    assert np.all(np.isnan(v[3]))


def test_which_variables_a_rig_declares(flight):
    rig = flight.rig
    assert not calibration_online(rig, "auto") and calibration_online(rig, "online")
    assert not calibration_online(replace(rig, uncertainty=DECLARED), "fixed")
    only_mount = CalibrationVariables(replace(rig, uncertainty=Uncertainty(R_CB_deg=0.1)))
    assert only_mount.extrinsic and not only_mount.intrinsics and not only_mount.clock
    assert only_mount.keys == [E(0)]
    full = CalibrationVariables(replace(rig, uncertainty=DECLARED))
    assert full.keys == [K(0), E(0), D(0)] and not full.distorted
    distorted = replace(rig, camera=replace(rig.camera, distortion=(-0.12, 0.04, 2e-4, -1e-4, 0.0)),
                        uncertainty=DECLARED)
    cv = CalibrationVariables(distorted)
    assert cv.distorted
    uv = np.array([[100.0, 80.0], [500.0, 400.0]])
    assert np.allclose(cv.measurement(undistort_pixels(distorted.camera, uv)), uv, atol=1e-9)  # raw back
    with pytest.raises(ValueError, match="calibration"):
        SmootherConfig(calibration="sometimes")


def test_fixed_calibration_is_todays_batch_bit_for_bit(flight):
    ests, sm = run(flight, flight.rig)
    declared = replace(flight.rig, uncertainty=DECLARED)
    ests2, sm2 = run(flight, declared, calibration="fixed")
    a = np.array([np.r_[e.p_LB, e.R_LB.ravel(), e.v_L] for e in ests if e is not None])
    b = np.array([np.r_[e.p_LB, e.R_LB.ravel(), e.v_L] for e in ests2 if e is not None])
    assert np.array_equal(a, b)
    assert sm.stats["error_final"] == sm2.stats["error_final"]
    cal = sm2.calibration()
    ref = Calibration.from_rig(declared)
    assert cal.to_dict() == ref.to_dict()


def test_calibration_before_solve_is_an_error(flight):
    sm = BatchSmoother(replace(flight.rig, uncertainty=DECLARED))
    with pytest.raises(SmootherError, match="solve"):
        sm.calibration()


def _calibration_errors(cal, truth):
    focal = abs(cal.camera.fx / truth.camera.fx - 1.0)
    mount = math.degrees(Rotation.from_matrix(cal.R_CB @ truth.camera_imu.R_CB.T).magnitude())
    clock = abs(cal.time_offset_s - truth.camera_imu.time_offset_s)
    return focal, mount, clock


def test_exact_rig_with_declared_uncertainty_is_no_worse(calibration_flight):
    """An exact rig with the table declared: the calibration stays near the truth (the declared
    focal length and lever arm at their priors), and the position error is within issue 16's 5 %
    of the fixed rig's (1.0 % here): the pose stage stands on the survey, not on the map the
    calibration stage learned from the centroids' errors (POSE_STAGE_LEARNED_MAP)."""
    flight, (exact, _) = calibration_flight
    ests, sm = run(flight, replace(flight.rig, uncertainty=DECLARED))
    cal = sm.calibration()
    focal, mount, clock = _calibration_errors(cal, flight.rig)
    assert focal < 1e-8 and cal.sigma.focal_rel == DECLARED.focal_rel and "focal_rel" not in cal.observed
    assert mount < 0.5 * 0.15 and clock < 0.5 * DECLARED.time_offset_s
    e0, e1 = errors(flight, exact)[0].mean(), errors(flight, ests)[0].mean()
    assert e1 < 1.05 * e0, (e0, e1)


@pytest.fixture
def white_noise(monkeypatch):
    """The batch form's calibration solve told the truth about these flights' centroid errors:
    white (correlated over one keyframe), every keyframe used (MAP_STRIDE_S, MAP_CORRELATION_S);
    with white errors the learned map is worth placing the poses on (POSE_STAGE_LEARNED_MAP)."""
    from nvbm.backend.smoother import batch

    monkeypatch.setattr(batch, "MAP_STRIDE_S", 0.01)
    monkeypatch.setattr(batch, "MAP_CORRELATION_S", 0.01)
    monkeypatch.setattr(batch, "POSE_STAGE_LEARNED_MAP", True)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_recovers_a_miscalibrated_rig(calibration_flight, seed, white_noise):
    """Mount and clock move toward the truth (the focal length and the lever arm stay at their
    priors: held), and the position error does not grow."""
    flight, _ = calibration_flight
    rig, dt = miscalibrate(flight.rig, seed)
    fixed, _ = run(flight, rig, clock_error_s=dt, calibration="fixed")
    online, sm = run(flight, rig, clock_error_s=dt)
    e_fixed, e_online = errors(flight, fixed)[0].mean(), errors(flight, online)[0].mean()
    assert e_online < e_fixed, (e_fixed, e_online)
    cal = sm.calibration()
    focal, mount, clock = _calibration_errors(cal, flight.rig)
    assert abs(focal - 0.003) < 1e-8  # held at the rig's (wrong) value
    assert mount < 0.8 * 0.15, mount
    assert clock < 0.8 * DECLARED.time_offset_s, clock
    assert set(cal.observed) <= {"principal_px", "R_CB_deg", "time_offset_s", "landmarks"}
    assert cal.sigma.time_offset_s < DECLARED.time_offset_s
    assert np.array_equal(cal.sigma.t_CB_m, DECLARED.t_CB_m) and "t_CB_m" not in cal.observed  # held
    Calibration.from_dict(cal.to_dict())  # a valid message


def test_focal_length_variable_when_enabled(calibration_flight, monkeypatch, white_noise):
    """With ESTIMATE_FOCAL the focal length is a variable (Cal3_S2 in ProjectionFactorPPPC): on
    white centroid noise it moves toward the truth, and its posterior sigma is below the prior."""
    import nvbm.backend.smoother.calibration as C

    monkeypatch.setattr(C, "ESTIMATE_FOCAL", True)
    flight, _ = calibration_flight
    truth = flight.rig
    rig = replace(truth, camera=replace(truth.camera, fx=truth.camera.fx * 1.003, fy=truth.camera.fy * 1.003),
                  uncertainty=Uncertainty(focal_rel=0.003))
    fixed, _ = run(flight, rig, calibration="fixed")
    online, sm = run(flight, rig)
    cal = sm.calibration()
    assert abs(cal.camera.fx / truth.camera.fx - 1.0) < 0.9 * 0.003
    assert cal.sigma.focal_rel < 0.003
    assert errors(flight, online)[0].mean() < errors(flight, fixed)[0].mean()
