"""The gyro rotation model (frontend/gyro.py): the natural spline's integral, the rate's predicted
continuation (``lookahead``, _ar_predict) and its local spectral model (_mode_fit, _monic_roots),
what the LTKF's tracks and the centroids' carry use between gyro samples."""

from __future__ import annotations

import numpy as np

from nvbm.frontend.gyro import GyroIntegral, _ar_predict, _monic_roots
from nvbm.frontend.pipeline import FrontEndConfig

H = 0.005  # 200 Hz


def _configured(t, w, cfg=FrontEndConfig()):
    """Theta as the front end builds it (prediction and spectral model as configured)."""
    return GyroIntegral(t, w, cfg.gyro_lookahead, cfg.gyro_ar_order, cfg.gyro_ar_fit,
                               cfg.gyro_model_span, cfg.gyro_model_tol)


def _wobble(t, f=(37.0, 52.0, 23.0), amp=0.6, drift=(0.2, -0.1, 0.05)):
    """(N, 3) rate: one sinusoid per axis (amplitude ``amp`` rad/s) on a slow drift; and its integral."""
    f = np.asarray(f)
    ph = np.array([0.3, 1.1, 2.0])
    w = amp * np.sin(2 * np.pi * f * t[:, None] + ph) + np.asarray(drift) * t[:, None]
    th = -amp / (2 * np.pi * f) * np.cos(2 * np.pi * f * t[:, None] + ph) + 0.5 * np.asarray(drift) * t[:, None] ** 2
    return w, th


def test_natural_spline_integrates_linear_rates_exactly_and_beats_the_trapezoid():
    t = np.arange(0, 0.1, 0.005)
    w = np.stack([0.3 + 2.0 * t, -t, np.full_like(t, 0.5)], -1)  # linear rates: integrated exactly
    F = GyroIntegral(t, w)
    x = np.array([0.0, 0.0123, 0.05, t[-1], t[-1] + 0.002])
    expect = np.stack([0.3 * x + x**2, -0.5 * x**2, 0.5 * x], -1)
    expect[-1] = expect[-2] + 0.002 * w[-1]  # held after the last sample
    np.testing.assert_allclose(F(x) - F(np.zeros(1)), expect, atol=1e-12)
    # a 50 Hz rate sampled at 200 Hz: over the newest 3.2 ms (no sample after it) the natural
    # spline's integral error is well under the piecewise-linear one's
    om = 2 * np.pi * 50
    ws = np.cos(om * t)[:, None] * np.ones(3)
    G = GyroIntegral(t, ws)
    a, b = t[-1] - 0.0032, t[-1]
    exact = (np.sin(om * b) - np.sin(om * a)) / om
    lin_w = np.interp([a, b], t, ws[:, 0])
    lin = 0.5 * (lin_w[0] + lin_w[1]) * (b - a)
    spl = (G(np.array([b])) - G(np.array([a])))[0, 0]
    assert abs(spl - exact) < 0.6 * abs(lin - exact), (exact, lin, spl)


def test_ar_predicts_a_sampled_wobble():
    rng = np.random.default_rng(0)
    t = 0.0123 + H * np.arange(30)
    w, _ = _wobble(t)
    w_noisy = w + rng.normal(0.0, 1.7e-3, w.shape)  # the simulated gyro's white noise per sample
    t_next = t[-1] + H * np.arange(1, 3)
    w_next, _ = _wobble(t_next)
    pred = _ar_predict(t, w_noisy, 4, 12, 2)
    assert pred.shape == (2, 3)
    assert np.abs(pred - w_next).max() < 0.03  # rad/s, against a 0.6 rad/s wobble (holding errs ~0.5)


def test_ar_prediction_is_withheld_when_not_trusted():
    rng = np.random.default_rng(1)
    t = H * np.arange(30)
    assert _ar_predict(t, rng.normal(0.0, 0.1, (30, 3)), 4, 12, 2).shape == (0, 3)  # white noise
    t_gap = t.copy()
    t_gap[-3:] += 0.004  # a late sample: irregular sampling
    w, _ = _wobble(t_gap)
    assert _ar_predict(t_gap, w, 4, 12, 2).shape == (0, 3)
    assert _ar_predict(t[:10], _wobble(t[:10])[0], 4, 12, 2).shape == (0, 3)  # too few samples
    assert _ar_predict(t, _wobble(t)[0], 4, 12, 0).shape == (0, 3)


def test_lookahead_carries_the_newest_interval_better():
    """The rotation from a point inside the newest sample interval to the newest sample (where a
    track is output after a correction) is what the natural spline's free end gets wrong."""
    cfg = FrontEndConfig()
    errs = {0: [], cfg.gyro_lookahead: []}
    for k in range(40):
        t = 0.001 * k + H * np.arange(30)
        w, th = _wobble(t)
        t_a = t[-1] - 0.0018  # a window end 1.8 ms before the newest sample
        _, th_a = _wobble(np.array([t_a]))
        truth = th[-1] - th_a[0]
        for la in errs:
            sp = GyroIntegral(t, w, la, cfg.gyro_ar_order, cfg.gyro_ar_fit)
            assert sp.predicted == la  # trusted on a clean wobble
            th_sp = sp(np.array([t_a, t[-1]]))
            errs[la].append(np.abs(th_sp[1] - th_sp[0] - truth).max())
    e0, e1 = np.mean(errs[0]), np.mean(errs[cfg.gyro_lookahead])
    assert e1 < 0.3 * e0, (e0, e1)
    # and the samples themselves are still interpolated: Theta between two old samples unchanged
    sp0 = GyroIntegral(t, w)
    sp1 = GyroIntegral(t, w, cfg.gyro_lookahead, cfg.gyro_ar_order, cfg.gyro_ar_fit)
    q = np.array([t[3], t[4]])
    np.testing.assert_allclose(np.diff(sp1(q), axis=0), np.diff(sp0(q), axis=0), atol=1e-8)


def test_spectral_model_carries_a_wobble_near_the_gyro_nyquist_frequency():
    """Over the newest intervals Theta is the integral of the rate's local spectral model
    (_mode_fit): a 70-90 Hz wobble sampled at 200 Hz, which no cubic between samples follows, is
    carried to a few percent."""
    f = (71.0, 83.0, 90.0)
    e_model, e_spline = [], []
    for k in range(30):
        t = 0.0007 * k + H * np.arange(30)
        w, th = _wobble(t, f=f)
        t_a = t[-1] - 0.0082  # a correction 8.2 ms before the newest sample (inside the model's span)
        _, th_a = _wobble(np.array([t_a]), f=f)
        truth = th[-1] - th_a[0]
        sp = _configured(t, w)
        assert sp.modelled.all()
        q = sp(np.array([t_a, t[-1]]))
        e_model.append(np.abs(q[1] - q[0] - truth).max())
        q0 = GyroIntegral(t, w)(np.array([t_a, t[-1]]))
        e_spline.append(np.abs(q0[1] - q0[0] - truth).max())
    rot = 0.6 / (2 * np.pi * 71.0)  # rad: the wobble's own amplitude in angle
    assert np.mean(e_model) < 0.02 * rot, (np.mean(e_model), rot)
    assert np.mean(e_model) < 0.1 * np.mean(e_spline)


def test_spectral_model_is_not_used_where_it_does_not_fit():
    rng = np.random.default_rng(2)
    t = H * np.arange(30)
    cfg = FrontEndConfig()
    noise = rng.normal(0.0, 0.1, (30, 3))
    sp = GyroIntegral(t, noise, 0, cfg.gyro_ar_order, cfg.gyro_ar_fit, cfg.gyro_model_span, cfg.gyro_model_tol)
    assert not sp.modelled.any()
    q = np.linspace(t[0], t[-1] + 0.004, 17)
    np.testing.assert_array_equal(sp(q), GyroIntegral(t, noise)(q))  # the plain spline, exactly


def test_many_queries_give_the_same_theta_as_few():
    """A window's hundreds of transition times are evaluated on a fine grid (cubic Hermite between
    exact nodes): the same Theta, to 1e-9 of the wobble's amplitude, as point by point."""
    f = (43.0, 88.0, 61.0)
    t = H * np.arange(30)
    w, _ = _wobble(t, f=f)
    sp = _configured(t, w)
    assert sp.modelled.all()
    q = np.random.default_rng(3).uniform(t[-8], t[-1] + 0.003, 600)
    many = sp(q)
    few = np.vstack([sp(q[i:i + 1]) for i in range(0, 600, 37)])
    np.testing.assert_allclose(many[::37], few, rtol=0, atol=1e-9 * 0.6 / (2 * np.pi * 43.0))


def test_monic_roots_match_numpy():
    rng = np.random.default_rng(4)
    for _ in range(500):
        c = rng.normal(0.0, 1.0, 4)
        r = _monic_roots(c)
        ref = np.roots(np.r_[1.0, c])
        assert max(np.min(np.abs(ref[i] - r)) for i in range(4)) < 1e-10
    # the AR(2) of a sampled sinusoid: z = exp(+-i om h)
    om_h = 2 * np.pi * 50.0 * H
    r = _monic_roots(np.array([-2 * np.cos(om_h), 1.0]))
    np.testing.assert_allclose(np.sort(np.angle(r)), [-om_h, om_h], atol=1e-7)


def test_still_and_constant_rates_integrate_exactly():
    t = 0.2 + H * np.arange(30)
    q = np.linspace(t[0], t[-1] + 0.004, 40)
    for rate in (np.zeros(3), np.array([0.3, -0.1, 0.02])):
        w = np.tile(rate, (30, 1))
        sp = _configured(t, w)
        th = sp(q)
        assert np.all(np.isfinite(th))
        np.testing.assert_allclose(th - th[0], (q - q[0])[:, None] * rate, atol=1e-12)


def test_past_the_newest_sample_the_rate_is_held():
    """Over an IMU gap the model is not extrapolated: one sample interval after the newest sample its
    rate is held, as the spline holds its end rate."""
    t = H * np.arange(30)
    w, _ = _wobble(t, drift=(4.0, -3.0, 2.0))
    sp = _configured(t, w)
    assert sp.modelled.all()
    q = t[-1] + np.array([0.04, 0.05, 0.06])
    th = sp(q)
    np.testing.assert_allclose(th[2] - th[1], th[1] - th[0], atol=1e-12)
    assert np.all(np.abs(th[1] - th[0]) / 0.01 < 1.0)  # rad/s: a rate of the wobble's size, not a runaway drift
