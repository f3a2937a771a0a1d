"""Madgwick IMU filter with PnP yaw (paper §IV-B): integration, convergence, yaw, bias."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nvbm.backend.geometry import R_from_rpy, rotation_angle, rpy_from_R, wrap_angle
from nvbm.backend.madgwick import Madgwick

G = 9.81


def euler_trajectory(t: np.ndarray):
    """ZYX roll/pitch/yaw (N, 3) rad and body rates (N, 3) rad/s: swaying tilt, yaw ramping through ±180°."""
    A = np.radians([15.0, 12.0, 60.0])
    f = np.array([0.23, 0.31, 0.07])
    ph = np.array([0.3, 1.1, 2.0])
    ang = A * np.sin(2 * np.pi * f * t[:, None] + ph)
    dang = A * 2 * np.pi * f * np.cos(2 * np.pi * f * t[:, None] + ph)
    ang[:, 2] += 0.5 * t
    dang[:, 2] += 0.5
    r, p = ang[:, 0], ang[:, 1]
    dr, dp, dy = dang.T
    w_B = np.stack(
        [dr - dy * np.sin(p), dp * np.cos(r) + dy * np.sin(r) * np.cos(p), -dp * np.sin(r) + dy * np.cos(r) * np.cos(p)],
        axis=1,
    )
    return ang, w_B


def test_gyro_integration_is_exact():
    """beta = 0: the gyro part equals scipy's exact composition of piecewise-constant rates."""
    rng = np.random.default_rng(0)
    q0 = Rotation.from_euler("ZYX", [0.3, -0.2, 0.1])
    m = Madgwick(beta=0.0, gyro_bias_gain=0.0, q0_xyzw=q0.as_quat())
    R = q0
    dt = 0.005
    for _ in range(2000):
        w = rng.normal(0.0, 1.5, 3)
        m.predict(dt, w, None)
        R = R * Rotation.from_rotvec(w * dt)  # body-frame rate: right multiplication
    assert rotation_angle(m.R_LB, R.as_matrix()) < 1e-9
    assert np.allclose(Rotation.from_quat(m.q_xyzw).as_matrix(), m.R_LB, atol=1e-12)


def test_converges_with_gyro_bias_and_follows_pnp_yaw():
    rate = 200.0
    t = np.arange(int(40 * rate)) / rate
    ang, w_B = euler_trajectory(t)
    R = R_from_rpy_many(ang)
    rng = np.random.default_rng(1)
    bias = np.array([0.01, -0.015, 0.02])  # rad/s, ~1 deg/s
    gyro = w_B + bias + rng.normal(0.0, 1.2e-4 * math.sqrt(rate) * 5, w_B.shape)
    accel = np.einsum("nji,j->ni", R, [0.0, 0.0, G]) + rng.normal(0.0, 0.08, w_B.shape)  # 0.5 deg tilt noise
    yaw_pnp = wrap_angle(ang[:, 2] + rng.normal(0.0, math.radians(0.3), t.size))  # PnP at 100 Hz
    m = Madgwick()  # aligns to the first accel sample; the first PnP yaw sets the heading
    err = np.empty((t.size, 3))
    for k in range(t.size):
        m.predict(1.0 / rate, gyro[k], accel[k])
        if k % 2 == 0:
            m.update_yaw(float(yaw_pnp[k]))
        err[k] = np.degrees(np.abs(wrap_angle(rpy_from_R(m.R_LB) - ang[k])))
    last = err[t > 30.0]
    assert last[:, :2].max() < 0.5  # roll/pitch within 0.5 deg of the truth
    assert last[:, 2].max() < 0.5  # yaw follows PnP (0.3 deg noise) through the ±180° wrap
    assert err[t > 5.0].max() < 1.0  # and converged within 5 s from a 55 deg heading error
    assert np.abs(m.gyro_bias_B - bias).max() < 2e-3  # bias learnt (to 0.1 deg/s)


def test_without_yaw_updates_heading_drifts_with_bias():
    """The PnP yaw is what holds the heading: without it the z bias drifts it (test can fail)."""
    m = Madgwick(q0_xyzw=[0, 0, 0, 1])
    for _ in range(2000):  # 10 s at rest, 0.02 rad/s bias about the vertical
        m.predict(0.005, [0.0, 0.0, 0.02], [0.0, 0.0, G])
    assert abs(m.yaw_rad - 0.2) < 0.01
    assert abs(rpy_from_R(m.R_LB)[:2]).max() < 1e-6
    for _ in range(3000):
        m.predict(0.005, [0.0, 0.0, 0.02], [0.0, 0.0, G])
        m.update_yaw(0.0)
    assert abs(m.yaw_rad) < math.radians(0.2)
    assert abs(m.gyro_bias_B[2] - 0.02) < 2e-3


def test_update_yaw_wraps_and_keeps_tilt():
    R0 = R_from_rpy(0.1, -0.2, math.radians(179.0))
    m = Madgwick(yaw_gain=0.5, yaw_bias_gain=0.0, q0_xyzw=Rotation.from_matrix(R0).as_quat())
    m.update_yaw(math.radians(-179.0))  # first update sets the heading
    assert m.yaw_rad == pytest.approx(math.radians(-179.0), abs=1e-9)
    m.reset(Rotation.from_matrix(R0).as_quat())
    m.update_yaw(math.radians(179.0))
    m.update_yaw(math.radians(-179.0))  # 2 deg away across the wrap: half of it is removed
    assert float(wrap_angle(m.yaw_rad - math.pi)) == pytest.approx(0.0, abs=1e-9)
    assert np.allclose(rpy_from_R(m.R_LB)[:2], [0.1, -0.2], atol=1e-9)
    m.update_yaw(None)  # no-op
    assert float(wrap_angle(m.yaw_rad - math.pi)) == pytest.approx(0.0, abs=1e-9)


def test_align_at_rest_seeds_bias_and_tilt():
    rng = np.random.default_rng(2)
    R = R_from_rpy(0.05, -0.08, 1.0)
    bias = np.array([0.003, -0.004, 0.006])
    gyro = bias + rng.normal(0.0, 1e-3, (400, 3))
    accel = R.T @ np.array([0.0, 0.0, G]) + rng.normal(0.0, 0.02, (400, 3))
    m = Madgwick()
    m.align_at_rest(gyro, accel, yaw_rad=1.0)
    assert np.abs(m.gyro_bias_B - bias).max() < 2e-4
    assert rotation_angle(m.R_LB, R) < math.radians(0.1)


def test_accel_L_removes_gravity():
    R = R_from_rpy(0.3, -0.4, 2.0)
    m = Madgwick(q0_xyzw=Rotation.from_matrix(R).as_quat())
    a_L = np.array([0.5, -1.0, 2.0])
    f_B = R.T @ (a_L - np.array([0.0, 0.0, -3.71]))  # specific force = a - g, on Mars
    assert np.allclose(m.accel_L(f_B, 3.71), a_L, atol=1e-12)
    assert np.allclose(m.accel_L(R.T @ [0.0, 0.0, G], G), 0.0, atol=1e-12)


def test_input_checks():
    m = Madgwick()
    m.predict(0.005, [0.1, 0.0, 0.0], None)  # not aligned yet, nothing to align to: no-op
    assert not m.aligned
    m.predict(0.005, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])  # zero accel cannot align either
    assert not m.aligned
    with pytest.raises(ValueError, match="dt_s"):
        m.predict(0.0, [0.0, 0.0, 0.0], [0.0, 0.0, G])
    with pytest.raises(ValueError, match="gyro"):
        m.predict(0.005, [np.nan, 0.0, 0.0], [0.0, 0.0, G])
    with pytest.raises(ValueError, match="beta"):
        Madgwick(beta=-1.0)
    with pytest.raises(ValueError, match="q_xyzw"):
        m.reset([0.0, 0.0, 0.0, 0.0])
    m.predict(0.005, [0.0, 0.0, 0.0], [0.0, 0.0, G])
    assert m.aligned
    with pytest.raises(ValueError, match="weight"):
        m.update_yaw(0.1, weight=2.0)


def R_from_rpy_many(ang: np.ndarray) -> np.ndarray:
    return Rotation.from_euler("ZYX", ang[:, ::-1]).as_matrix()
