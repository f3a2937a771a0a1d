"""LTKF (paper eq. 14-17): interaction matrix, tracking against a known camera motion, life cycle."""

import numpy as np
import pytest

from nvbm.frontend.ltkf import Ltkf, LtkfConfig, interaction_matrix
from nvbm.messages.camera import project_camera_points
from nvbm.messages.rig import Camera

CAM = Camera(640, 480, 772.5, 772.5, 320.0, 240.0)


def rotz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_interaction_matrix_matches_finite_differences():
    rng = np.random.default_rng(1)
    X = rng.uniform([-1.5, -1, 4], [1.5, 1, 8], (20, 3))  # points in C
    twist = np.array([0.3, -0.2, 0.5, 0.05, -0.08, 0.12])  # camera v (m/s), w (rad/s) in C
    dt = 1e-6
    # a static point seen from a camera moving with the twist: X_C' = -v - w x X_C
    Xn = X + dt * (-twist[:3] - np.cross(twist[3:], X))
    uv0 = project_camera_points(CAM, X)
    uv1 = project_camera_points(CAM, Xn)
    L = interaction_matrix(CAM, uv0, X[:, 2])
    np.testing.assert_allclose(L @ twist, (uv1 - uv0) / dt, rtol=1e-4, atol=1e-3)
    # the rotational part does not depend on depth
    L0 = interaction_matrix(CAM, uv0, None)
    np.testing.assert_allclose(L0[:, :, 3:], L[:, :, 3:])
    assert np.all(L0[:, :, :3] == 0)


def simulate_track(ltkf: Ltkf, *, full: bool, seed=0, sigma_px=0.5, T=2.0):
    """A camera translating and yawing in front of a static point; centroids at 100 Hz, IMU 200 Hz."""
    rng = np.random.default_rng(seed)
    P_L = np.array([0.4, -0.3, 6.0])
    v = np.array([0.6, -0.3, 0.2])
    w_amp = 0.4
    errs_raw, errs_kf = [], []
    for k in range(int(T * 200) + 1):
        t = k / 200.0
        yaw = w_amp * np.sin(2 * t)
        w = np.array([0.0, 2 * w_amp * np.cos(2 * t), 0.0])  # rotation about camera y
        # camera pose: R_LC = rot about y by yaw; position c(t) = v t
        c, s = np.cos(yaw), np.sin(yaw)
        R_LC = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        p_cam = v * t
        X_C = R_LC.T @ (P_L - p_cam)
        truth = project_camera_points(CAM, X_C[None], distort=False)[0]
        v_C = R_LC.T @ v
        ltkf.predict_to(t)
        if full:
            ltkf.set_control(w, v_C, {7: X_C[2]})
        else:
            ltkf.set_control(w)
        if k % 2 == 0:
            z = truth + rng.normal(0, sigma_px, 2)
            ltkf.update(7, z, t)
            if k > 40:
                errs_raw.append(np.linalg.norm(z - truth))
        if k > 40 and 7 in ltkf.tracks:
            errs_kf.append(np.linalg.norm(ltkf.tracks[7].x - truth))
    return np.mean(errs_raw), np.mean(errs_kf)


def test_ltkf_with_full_control_beats_raw_centroids():
    f = Ltkf(CAM, LtkfConfig(r_px2=0.25))
    raw, kf = simulate_track(f, full=True)
    assert f.mode == "full"
    # stated tolerance: the filter halves the centroid noise at least (0.5 px sigma)
    assert kf < 0.5 * raw, (raw, kf)


def test_ltkf_gyro_only_still_tracks_and_says_so():
    f = Ltkf(CAM, LtkfConfig(r_px2=0.25))
    raw, kf = simulate_track(f, full=False)
    assert f.mode == "gyro-only"
    # without v and Z the translational pixel motion (~80 px/s here) is process noise: the track
    # follows the centroids with a small lag, no better than them, but never drifts off
    assert kf < 2.0 * raw and kf < 1.5


def test_creation_removal_and_noop_update():
    f = Ltkf(CAM, LtkfConfig(max_unseen_s=0.1))
    assert f.update(3, None, 0.0) is None
    f.update(3, np.array([100.0, 100.0]), 0.0)
    assert 3 in f.tracks and f.tracks[3].n_updates == 1
    f.set_control(np.zeros(3))
    f.predict_to(0.05)
    assert f.prune() == []
    f.predict_to(0.2)
    assert f.prune() == [3] and not f.tracks
    # leaving the view: a fast pan pushes the prediction off the sensor
    f.update(4, np.array([630.0, 240.0]), 0.3)
    f.set_control(np.array([0.0, -1.0, 0.0]))  # rotation about -y moves points to +u
    f.predict_to(0.32)
    assert f.prune() == [4]


def test_depths_required_with_velocity():
    with pytest.raises(ValueError, match="depths"):
        Ltkf(CAM).set_control(np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="r_px2"):
        LtkfConfig(r_px2=0.0)


def _vibrating_pan(ltkf: Ltkf, theta_fn, *, seed=0, sigma_px=0.3, T=1.0, f_vib=40.0):
    """A camera panning about its y axis with a 0.1 deg vibration at ``f_vib``; a point at 5 m.

    Gyro at 200 Hz offset 3.2 ms from the 100 Hz centroids (as in the simulated rig). ``theta_fn``
    maps the gyro history (t, w) to a ``Theta`` callable, or is None (held rate, step by step).
    Returns the mean track error (px) at the IMU samples after 0.2 s.
    """
    rng = np.random.default_rng(seed)
    amp = np.deg2rad(0.1)
    om = 2 * np.pi * f_vib

    def angle(t):
        return 0.2 * t + amp * np.sin(om * t)

    def rate(t):
        return 0.2 + amp * om * np.cos(om * t)

    def truth(t):
        a = angle(t)
        X_C = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]]) @ np.array([0.3, 0.2, 5.0])
        return project_camera_points(CAM, X_C[None], distort=False)[0]

    t_imu = 0.0032 + np.arange(int(T * 200)) / 200.0
    hist_t, hist_w, errs = [], [], []
    next_win = 0.01
    for t in t_imu:
        w = np.array([0.0, rate(t), 0.0])  # X_C = R_y(angle)^T X_L: the camera turns at +rate about y
        hist_t.append(t)
        hist_w.append(w)
        th = theta_fn(np.array(hist_t[-30:]), np.array(hist_w[-30:])) if theta_fn is not None else None
        ltkf.set_control(w, theta=th)
        while next_win <= t:
            ltkf.update(1, truth(next_win) + rng.normal(0, sigma_px, 2), next_win)
            next_win += 0.01
        ltkf.predict_to(t)
        if t > 0.2 and 1 in ltkf.tracks:
            errs.append(np.linalg.norm(ltkf.tracks[1].x - truth(t)))
    return float(np.mean(errs))


def test_repredicting_with_the_spline_integral_beats_the_held_rate_under_vibration():
    from nvbm.frontend.gyro import GyroIntegral

    cfg = LtkfConfig(q_px2_per_s=2.0, q_gyro_only_px2_per_s=2.0, r_px2=0.09)
    held = _vibrating_pan(Ltkf(CAM, cfg), None)
    spline = _vibrating_pan(Ltkf(CAM, cfg), GyroIntegral)
    # the held rate integrates a 40 Hz, 0.1 deg (1.35 px) wobble from one sample per 5 ms
    assert spline < 0.7 * held, (held, spline)
    # noise-free centroids: what is left is the causal integral's error alone (< 0.15 px)
    exact = _vibrating_pan(Ltkf(CAM, cfg), GyroIntegral, sigma_px=1e-6)
    assert exact < 0.15, exact
