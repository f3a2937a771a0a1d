"""TDKF (paper §IV-B, eq. (17)): exact discretisation, tracking, bias, gating, coupling."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import expm

from nvbm.backend.tdkf import CHI2_3DOF_999, Tdkf, tdkf_matrices

# continuous model per axis: x = [t, v, a_b], x' = A x + Bc u + G w
A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [0.0, 0.0, 0.0]])
BC = np.array([0.0, 1.0, 0.0])


def test_F_and_B_are_the_exact_discretisation():
    dt = 0.005
    M = np.zeros((4, 4))
    M[:3, :3], M[:3, 3] = A, BC
    E = expm(M * dt)  # [[F, B], [0, 1]] for an input held over the step
    F1, B1, _ = tdkf_matrices(dt, 1e-3, 1e-4)
    assert np.allclose(F1, E[:3, :3], atol=1e-15, rtol=0)
    assert np.allclose(B1, E[:3, 3], atol=1e-15, rtol=0)
    assert F1[0, 2] == pytest.approx(-0.5 * dt**2) and B1[0] == pytest.approx(0.5 * dt**2)  # not dt²


def test_Q_is_the_exact_discretisation():
    """Van Loan: Q = ∫ Φ(s) G Qc G' Φ(s)' ds for white acceleration noise + bias random walk."""
    dt, qa, qb = 0.01, 0.3, 0.05
    GQG = np.diag([0.0, qa**2, qb**2])
    M = np.zeros((6, 6))
    M[:3, :3], M[:3, 3:], M[3:, 3:] = -A, GQG, A.T
    C = expm(M * dt)
    F = C[3:, 3:].T
    Q_ref = F @ C[:3, 3:]
    _, _, Q1 = tdkf_matrices(dt, qa, qb)
    assert np.allclose(Q1, Q_ref, rtol=1e-9, atol=1e-18)


def test_constant_acceleration_is_integrated_exactly():
    """The ½dt² check: 2 s of constant acceleration land where p0 + v0 T + ½ a T² says."""
    p0, v0, a = np.array([1.0, -2.0, 3.0]), np.array([0.5, 0.0, -1.0]), np.array([0.3, -0.7, 1.2])
    f = Tdkf(accel_noise_density=1e-3, accel_bias_random_walk=1e-4, x0=np.concatenate([p0, v0, np.zeros(3)]))
    dt, n = 0.005, 400
    for _ in range(n):
        f.predict(dt, a)
    T = dt * n
    assert np.allclose(f.position, p0 + v0 * T + 0.5 * a * T**2, atol=1e-12)
    assert np.allclose(f.velocity, v0 + a * T, atol=1e-12)
    # the paper's printed matrices (dt² in place of ½dt²) overshoot by ~½ a T dt per step summed
    Fp = np.array([[1.0, dt, -(dt**2)], [0.0, 1.0, -dt], [0.0, 0.0, 1.0]])
    Bp = np.array([dt**2, dt, 0.0])
    x = np.stack([p0, v0, np.zeros(3)])
    for _ in range(n):
        x = Fp @ x + np.outer(Bp, a)
    assert np.abs(x[0] - f.position).max() > 1e-3


def _simulate(seed, T=60.0, rate=200.0, fix_every=2, outlier_at=None):
    rng = np.random.default_rng(seed)
    n = int(T * rate)
    t = np.arange(n + 1) / rate
    amp, om = np.array([2.0, 1.5, 0.8]), np.array([0.31, 0.47, 0.23]) * 2 * np.pi
    p = np.array([0.0, 0.0, 6.0]) + amp * np.sin(om * t[:, None])
    v = amp * om * np.cos(om * t[:, None])
    # the accelerometer sample that drives step k is taken mid-step: a zero-order hold of a(t_k)
    # would lag the truth by dt/2 (1 cm at these speeds) and bias the test, not the filter
    a = -amp * om**2 * np.sin(om * (t[:, None] + 0.5 / rate))
    bias = np.array([0.05, -0.08, 0.1])
    nd, rw = 5e-3, 1e-3
    u = a + bias + rng.normal(0.0, nd * math.sqrt(rate), a.shape)
    L = np.array([[0.012, 0.0, 0.0], [0.008, 0.015, 0.0], [-0.004, 0.006, 0.009]])
    R = L @ L.T  # correlated PnP-like covariance, ~1-2 cm per axis
    f = Tdkf(accel_noise_density=nd, accel_bias_random_walk=rw)
    est, vel, fixes, truth, nis, accepted = [], [], [], [], [], []
    for k in range(n):
        f.predict(1.0 / rate, u[k])  # a held from t_k to t_k+1
        if (k + 1) % fix_every == 0:
            z = p[k + 1] + L @ rng.normal(size=3)
            if outlier_at is not None and k + 1 == outlier_at:
                z = z + np.array([0.3, 0.0, 0.0])
            accepted.append(f.update(z, R))
            nis.append(f.last_nis)
            fixes.append(z)
            truth.append(p[k + 1])
        est.append(f.position)
        vel.append(f.velocity)
    return dict(f=f, t=t[1:], p=p[1:], v=v[1:], est=np.array(est), vel=np.array(vel), fixes=np.array(fixes),
                truth=np.array(truth), nis=np.array(nis), accepted=np.array(accepted), bias=bias, R=R)


def test_tracks_3d_trajectory_better_than_the_fixes():
    s = _simulate(seed=3)
    late = s["t"] > 10.0
    rmse = math.sqrt(np.mean(np.sum((s["est"][late] - s["p"][late]) ** 2, axis=1)))
    fix_rmse = math.sqrt(np.mean(np.sum((s["fixes"] - s["truth"]) ** 2, axis=1)))
    assert fix_rmse == pytest.approx(math.sqrt(np.trace(s["R"])), rel=0.05)
    assert rmse < 0.25 * fix_rmse  # measured 0.155x (3.6 mm vs 23 mm)
    v_rmse = math.sqrt(np.mean(np.sum((s["vel"][late] - s["v"][late]) ** 2, axis=1)))
    assert v_rmse < 0.015  # m/s (measured 7 mm/s): what the LTKF needs
    assert np.abs(s["f"].accel_bias - s["bias"]).max() < 0.01  # bias [0.05, -0.08, 0.1] m/s² learnt
    assert 2.7 < np.mean(s["nis"][len(s["nis"]) // 6 :]) < 3.3  # consistent filter: NIS ~ chi2(3)
    assert s["accepted"].mean() > 0.99


def test_outlier_is_gated():
    s = _simulate(seed=4, T=20.0, outlier_at=3000)
    k = 3000 // 2 - 1  # index of that fix
    assert not s["accepted"][k] and s["nis"][k] > CHI2_3DOF_999
    assert s["accepted"][k - 1] and s["accepted"][k + 1] and s["accepted"].mean() > 0.99
    f = s["f"]
    x, P = f.x, f.P
    z = f.position + np.array([0.3, 0.0, 0.0])
    assert not f.update(z, s["R"])
    assert np.array_equal(f.x, x) and np.array_equal(f.P, P)  # a rejected fix changes nothing
    assert f.update(z, s["R"], gate_chi2=None)  # without the gate it is taken
    assert f.position[0] > x[0] + 0.005  # (a confident filter moves ~1 cm for a 30 cm fix)


def test_restarts_after_many_rejections():
    """A lasting jump (the rover was moved) is refused 20 times, then the filter restarts on it."""
    R = 1e-4 * np.eye(3)
    f = Tdkf(accel_noise_density=1e-2, accel_bias_random_walk=1e-3, x0=np.zeros(9), P0=1e-4 * np.eye(9))
    for _ in range(20):
        f.predict(0.01, np.zeros(3))
        assert not f.update(np.array([2.0, 0.0, 0.0]), R)
    assert f.rejects_in_row == 20 and abs(f.position[0]) < 1e-9
    f.predict(0.01, np.zeros(3))
    assert f.update(np.array([2.0, 0.0, 0.0]), R)
    assert f.rejects_in_row == 0 and np.allclose(f.position, [2.0, 0.0, 0.0])
    assert np.allclose(f.P[:3, :3], R)
    g = Tdkf(accel_noise_density=1e-2, accel_bias_random_walk=1e-3, P0=1e-4 * np.eye(9), max_rejects_in_row=None)
    assert not any(g.update(np.array([2.0, 0.0, 0.0]), R) for _ in range(50))


def test_none_update_is_noop():
    f = Tdkf(accel_noise_density=1e-2, accel_bias_random_walk=1e-3)
    x, P = f.x, f.P
    assert f.update(None, None) is False
    assert np.array_equal(f.x, x) and np.array_equal(f.P, P)


def test_full_measurement_covariance_couples_axes():
    """A residual on x alone moves y when the fix's x and y errors are correlated."""
    P0 = np.diag(np.repeat([1e-2, 1e-2, 1e-3], 3))
    R_corr = np.array([[1e-2, 8e-3, 0.0], [8e-3, 1e-2, 0.0], [0.0, 0.0, 1e-2]])
    for R, moves in ((R_corr, True), (np.diag(np.diag(R_corr)), False)):
        f = Tdkf(accel_noise_density=1e-2, accel_bias_random_walk=1e-3, P0=P0)
        assert f.update(np.array([0.1, 0.0, 0.0]), R)
        assert (abs(f.position[1]) > 1e-3) == moves
        assert f.position[0] > 0.01


def test_reset_and_input_checks():
    f = Tdkf(accel_noise_density=1e-2, accel_bias_random_walk=1e-3)
    f.reset([1.0, 2.0, 3.0], velocity=[0.1, 0.0, 0.0], accel_bias=[0.0, 0.0, 0.2])
    assert np.array_equal(f.x, [1, 2, 3, 0.1, 0, 0, 0, 0, 0.2])
    assert np.array_equal(f.P, Tdkf.default_P0())
    with pytest.raises(ValueError, match="dt_s"):
        f.predict(-0.01, np.zeros(3))
    with pytest.raises(ValueError, match="a_L"):
        f.predict(0.005, np.zeros(2))
    with pytest.raises(ValueError, match="R_meas"):
        f.update(np.zeros(3), None)
    with pytest.raises(ValueError, match="t_meas"):
        f.update(np.array([np.nan, 0, 0]), np.eye(3))
    with pytest.raises(ValueError, match="positive definite"):
        f.update(np.zeros(3), -1e3 * np.eye(3))
    with pytest.raises(ValueError, match="P must"):
        Tdkf(accel_noise_density=1e-2, accel_bias_random_walk=1e-3, P0=np.ones((9, 8)))
    with pytest.raises(ValueError, match="accel_noise_density"):
        Tdkf(accel_noise_density=0.0, accel_bias_random_walk=1e-3)
