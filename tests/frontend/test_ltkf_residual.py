"""The LTKF's residual pixel velocity (frontend/ltkf.py): a biased rate, a missing translation and the
mode switches, on synthetic tracks with a known camera motion; and a short driving-rover recording."""

import numpy as np
import pytest

from nvbm.frontend.ltkf import Ltkf, LtkfConfig, pixel_motion
from nvbm.messages.camera import project_camera_points
from nvbm.messages.rig import Camera

CAM = Camera(640, 480, 772.5, 772.5, 320.0, 240.0)
P_L = np.array([0.4, -0.3, 6.0])
V_L = np.array([0.6, -0.3, 0.2])  # m/s: ~80 px/s at 6 m

#: the paper's 2-state filter: no residual velocity (its variance starts and stays 0)
TWO_STATE = dict(q_residual_px2_per_s3=0.0, q_residual_gyro_only_px2_per_s3=0.0, p0_residual_px2_per_s2=0.0,
                 p0_residual_gyro_only_px2_per_s2=0.0)


def _truth(t):
    """(pixel (2,), w_C (3,), v_C (3,), Z) of the landmark at ``t``: the camera translating at V_L
    and yawing (about its y axis) sinusoidally."""
    yaw = 0.4 * np.sin(2 * t)
    c, s = np.cos(yaw), np.sin(yaw)
    R_LC = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    X_C = R_LC.T @ (P_L - V_L * t)
    w = np.array([0.0, 0.8 * np.cos(2 * t), 0.0])
    return project_camera_points(CAM, X_C[None], distort=False)[0], w, R_LC.T @ V_L, X_C[2]


def _run(ltkf, *, full=True, w_bias=np.zeros(3), seed=0, sigma_px=0.12, T=3.0, t_skip=1.0):
    """Gyro at 200 Hz, centroids at 100 Hz (sigma_px noise); mean track and centroid errors after t_skip."""
    rng = np.random.default_rng(seed)
    e_raw, e_kf = [], []
    for k in range(int(T * 200) + 1):
        t = k / 200.0
        uv, w, v_C, Z = _truth(t)
        ltkf.predict_to(t)
        if full:
            ltkf.set_control(w + w_bias, v_C, {7: Z})
        else:
            ltkf.set_control(w + w_bias)
        if k % 2 == 0:
            z = uv + rng.normal(0, sigma_px, 2)
            ltkf.update(7, z, t)
            if t > t_skip:
                e_raw.append(np.linalg.norm(z - uv))
        if t > t_skip:
            e_kf.append(np.linalg.norm(ltkf.tracks[7].x - uv))
    return float(np.mean(e_raw)), float(np.mean(e_kf))


@pytest.mark.parametrize("seed", [0, 1])
def test_a_biased_relative_rate_is_taken_up_by_the_residual(seed):
    # 0.3 deg/s about x_C (the rover gyro's unestimated bias seen in C): ~4 px/s of drift in v;
    # centroids of 0.12 px sigma per axis (the simulated recordings' ~0.12-0.14 px mean error)
    bias = np.array([np.deg2rad(0.3), 0.0, 0.0])
    raw, kf = _run(Ltkf(CAM), w_bias=bias, seed=seed)
    _, kf2 = _run(Ltkf(CAM, LtkfConfig(**TWO_STATE)), w_bias=bias, seed=seed)
    # measured (seeds 0, 1): centroids 0.15, residual 0.075, 2-state 0.11-0.12 px (its steady lag
    # drift (1 - K) / (K f_c)); stated tolerances: within 0.6x the centroids, 0.8x the 2-state filter
    assert kf < 0.6 * raw, (raw, kf, kf2)
    assert kf < 0.8 * kf2, (raw, kf, kf2)
    # without a bias the residual costs nothing measurable against the 2-state filter (0.075 vs 0.08)
    _, kf0 = _run(Ltkf(CAM), seed=seed)
    _, kf20 = _run(Ltkf(CAM, LtkfConfig(**TWO_STATE)), seed=seed)
    assert kf0 < 1.1 * kf20, (kf0, kf20)


def test_gyro_only_the_residual_carries_the_translation():
    raw, kf = _run(Ltkf(CAM), full=False, sigma_px=0.3)
    _, kf2 = _run(Ltkf(CAM, LtkfConfig(q_gyro_only_px2_per_s=500.0, **TWO_STATE)), full=False, sigma_px=0.3)
    # the translation (~80 px/s) is learnt as the residual: the track is no worse than the
    # centroids (measured 0.37 vs 0.38 px), where the 2-state filter with it as noise lags them
    # (0.48 px); stated tolerances: below the centroids, and 0.85x the 2-state filter
    assert kf < raw, (raw, kf, kf2)
    assert kf < 0.85 * kf2 and kf2 > raw, (raw, kf, kf2)


def test_switches_keep_the_predicted_pixel_velocity():
    f = Ltkf(CAM, LtkfConfig(r_px2=0.01))
    for k in range(301):  # 1.5 s gyro-only, exact centroids: the residual learns the translation
        t = k / 200.0
        uv, w, v_C, Z = _truth(t)
        f.predict_to(t)
        f.set_control(w)
        if k % 2 == 0:
            f.update(7, uv, t)
    tr = f.tracks[7]
    t0 = 300 / 200.0
    uv0, w, v_C, Z = _truth(t0)
    trans = np.array(pixel_motion(CAM, uv0, Z, v_C, np.zeros(3)))
    assert np.linalg.norm(trans) > 50.0
    np.testing.assert_allclose(tr.r, trans, atol=3.0)  # px/s
    # gaining the translation: it leaves the residual, the track goes on along the truth
    f.set_control(w, v_C, {7: Z})
    f.predict_to(t0 + 0.005)
    assert f.mode == "full"
    assert np.linalg.norm(tr.r) < 3.0, tr.r
    assert np.linalg.norm(tr.x - _truth(t0 + 0.005)[0]) < 0.05
    for k in range(302, 501):  # 1 s full, exact control
        t = k / 200.0
        uv, w, v_C, Z = _truth(t)
        f.predict_to(t)
        f.set_control(w, v_C, {7: Z})
        if k % 2 == 0:
            f.update(7, uv, t)
    # losing it: the last translational pixel velocity moves into the residual
    t1 = 500 / 200.0
    uv1, w, v_C, Z = _truth(t1)
    trans1 = np.array(pixel_motion(CAM, uv1, Z, v_C, np.zeros(3)))
    r_before = tr.r.copy()
    f.set_control(w)
    f.predict_to(t1 + 0.005)
    assert f.mode == "gyro-only"
    np.testing.assert_allclose(tr.r - r_before, trans1, atol=1.0)
    assert np.linalg.norm(tr.x - _truth(t1 + 0.005)[0]) < 0.05


def test_residual_settings_checked():
    with pytest.raises(ValueError, match="q_residual_px2_per_s3"):
        LtkfConfig(q_residual_px2_per_s3=-1.0)
    with pytest.raises(ValueError, match="p0_residual_gyro_only_px2_per_s2"):
        LtkfConfig(p0_residual_gyro_only_px2_per_s2=float("nan"))
