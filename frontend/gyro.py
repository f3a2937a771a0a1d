"""The gyro rotation model: ``Theta(t)``, the integral of the gyro rate in C (rad).

The front end needs the camera's rotation between instants a few milliseconds apart: the LTKF
carries each track from its last correction to every IMU sample with it
(:mod:`nvbm.frontend.ltkf`), and each window's transitions are carried to the window's end
(:mod:`nvbm.frontend.pipeline`). It has only 200 Hz gyro samples of a rate dominated by 20-60 Hz
motor vibration, 3-10 samples a period, so the rate between the samples has to be reconstructed,
not held. :class:`GyroIntegral` is built once per IMU sample from the recent history and evaluated
at any times; it has three layers.

1. Natural cubic spline through the rate samples, integrated in closed form (:func:`_spline_build`,
   :func:`_spline_eval`): the smoothest interpolant (least integrated squared second derivative,
   zero curvature at both ends). A piecewise-linear rate under-estimates a vibration's excursions
   (the trapezoid's gain on a 60 Hz sine over 5 ms is ~0.7). Outside the knots the rate is held
   (zero order).
2. Predicted continuation (``lookahead`` > 0; :func:`_ar_predict`). The newest interval, where a
   track is output after each correction, has no sample after it: its shape is set by the spline's
   free end, where a causal interpolant errs most. With ``lookahead`` further knots, the rates at
   the next sample times predicted by a linear predictor fitted to the last ``ar_fit`` samples (per
   axis, AR(``ar_order``) with a constant, least squares), the newest interval is interpolated
   instead, and past the newest sample the rate follows the prediction. The predictor is the
   textbook one for a rate made of a few sinusoids on a drift (an AR(2) carries a sinusoid exactly,
   a trend adds order). It is not used when it does not predict the history itself (one-step
   residual RMS not below half that of holding the last sample: a calm or noise-dominated rate),
   when the sampling is irregular, or with too few samples: the plain natural spline then.
3. Local spectral model (``model_span`` > 0; :func:`_mode_fit`, :func:`_mode_eval`). A cubic
   between samples cannot follow a wobble near the gyro's Nyquist frequency. So, per axis, the
   rate over its last ``ar_fit + 1`` samples is also fitted as
   ``a + b tau + sum_j (c_j cos om_j tau + d_j sin om_j tau)`` by least squares, the frequencies
   ``om_j`` being those of the oscillating poles of an AR(``ar_order``) predictor fitted to the same
   samples (the poles by :func:`_monic_roots`, Durand-Kerner): a few sinusoids on a drift, sampled
   above twice their frequency, are band limited, and the model represents them between the
   samples too. Where it reproduces the samples (residual RMS below ``model_tol`` of their spread;
   and regular sampling), ``Theta`` over the newest ``model_span`` intervals and one interval
   beyond the newest sample is its integral, joined to the spline's at the start of that span; past
   that the model's rate is held, as the spline holds its end rate (a fitted drift is not
   extrapolated over an IMU gap). Elsewhere, and on an axis it does not fit (a calm or
   noise-dominated rate), the spline.

The front end's defaults (``FrontEndConfig.gyro_*``) were chosen on the mean LTKF track and
centroid errors against the simulator's pixel truth that ``nvbm run`` reports
(``frontend_metrics``) on the simulated scenarios, with and without vibration; the layers' cost
shows in ``bench/frontend.py``. Construction and evaluation are compiled (numba).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


class GyroIntegral:
    """Integral ``Theta(t)`` of the gyro rate in C over the recent history (rad), ``Theta(t_0) = 0``.

    ``t_hist`` (n,) increasing sample times (s), ``w_hist`` (n, 3) rates (rad/s); ``lookahead``,
    ``ar_order``, ``ar_fit``, ``model_span``, ``model_tol``: the layers of the module docstring
    (``lookahead = model_span = 0``: the plain natural spline). Built once per IMU sample:
    construction and evaluation are compiled (:func:`_gyro_build`, :func:`_spline_eval`,
    :func:`_mode_eval`). ``predicted``: the number of predicted knots; ``modelled`` (3,): the axes
    the spectral model carries. The inputs are not modified.
    """

    def __init__(self, t_hist: np.ndarray, w_hist: np.ndarray, lookahead: int = 0, ar_order: int = 4,
                 ar_fit: int = 12, model_span: int = 0, model_tol: float = 0.1):
        self.t = np.ascontiguousarray(t_hist, dtype=np.float64)
        self.w = np.ascontiguousarray(w_hist, dtype=np.float64)
        # the knots (the samples, then any predicted ones), the spline, and the rate's local spectral
        # model over the newest ``model_span`` intervals, per axis: one compiled call
        (self._t, self._w, self.M, self.cum, self.predicted, self.modelled, om, coef, t_join, t_end,
         base) = _gyro_build(self.t, self.w, lookahead, ar_order, ar_fit, model_span, float(model_tol))
        self._mode = (om, coef, float(self.t[-1]), t_join, t_end, base) if self.modelled.any() else None

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """(M, 3) ``Theta`` at (M,) times ``t`` (s)."""
        t = np.ascontiguousarray(t, dtype=np.float64)
        out = _spline_eval(self._t, self._w, self.M, self.cum, t)
        if self._mode is not None:
            _mode_eval(self.modelled, *self._mode, t, out)
        return out


@njit(cache=True)
def _gyro_build(t, w, lookahead: int, order: int, n_fit: int, span: int, tol: float):  # pragma: no cover
    """:class:`GyroIntegral`'s construction, compiled (see there)."""
    n = t.size
    te, we = t, w
    predicted = 0
    m = order // 2
    ok = np.zeros(3, dtype=np.bool_)
    om = np.zeros((3, m))
    coef = np.zeros((3, 2 + 2 * m))
    if span > 0 and n > span:
        ok, om, coef = _mode_fit(t, w, order, n_fit, tol)
    if lookahead > 0 and not ok.all():  # (where every axis is modelled, the prediction changes nothing)
        w_next = _ar_predict(t, w, order, n_fit, lookahead)
        k = w_next.shape[0]
        if k:
            h = (t[n - 1] - t[n - 1 - n_fit]) / n_fit
            te = np.empty(n + k)
            we = np.empty((n + k, 3))
            te[:n] = t
            we[:n] = w
            for j in range(k):
                te[n + j] = t[n - 1] + h * (j + 1)
                we[n + j] = w_next[j]
            predicted = k
    M, cum = _spline_build(te, we)
    t_join = t_end = t[n - 1]
    base = np.zeros(3)
    if ok.any():
        t_join = t[n - 1 - span]
        t_end = t[n - 1] + (t[n - 1] - t[n - 1 - n_fit]) / n_fit  # one sample interval on
        base = _spline_eval(te, we, M, cum, np.array([t_join]))[0]
    return te, we, M, cum, predicted, ok, om, coef, t_join, t_end, base


@njit(cache=True)
def _spline_build(t: np.ndarray, w: np.ndarray):  # pragma: no cover (compiled)
    """Natural cubic spline of (n,) ``t``, (n, 3) ``w``: second derivatives ``M`` (n, 3), zero at
    the ends, and ``cum`` (n, 3) the integral from ``t[0]`` to each sample.

    ``h_{i-1} M_{i-1} + 2 (h_{i-1} + h_i) M_i + h_i M_{i+1} = 6 (d_i - d_{i-1})``, i = 1..n-2 (``d``
    the slopes of the chords), solved by the Thomas algorithm (diagonally dominant: no pivoting).
    """
    n = t.size
    M = np.zeros((n, 3))
    cum = np.zeros((n, 3))
    if n < 2:
        return M, cum
    if n > 2:
        m = n - 2
        cp = np.empty(m)  # forward sweep: the normalised super-diagonal and right-hand sides
        dp = np.empty((m, 3))
        for i in range(m):
            h0 = t[i + 1] - t[i]
            h1 = t[i + 2] - t[i + 1]
            b = 2.0 * (h0 + h1)
            rhs0 = 6.0 * ((w[i + 2, 0] - w[i + 1, 0]) / h1 - (w[i + 1, 0] - w[i, 0]) / h0)
            rhs1 = 6.0 * ((w[i + 2, 1] - w[i + 1, 1]) / h1 - (w[i + 1, 1] - w[i, 1]) / h0)
            rhs2 = 6.0 * ((w[i + 2, 2] - w[i + 1, 2]) / h1 - (w[i + 1, 2] - w[i, 2]) / h0)
            if i > 0:
                b -= h0 * cp[i - 1]
                rhs0 -= h0 * dp[i - 1, 0]
                rhs1 -= h0 * dp[i - 1, 1]
                rhs2 -= h0 * dp[i - 1, 2]
            cp[i] = h1 / b
            dp[i, 0] = rhs0 / b
            dp[i, 1] = rhs1 / b
            dp[i, 2] = rhs2 / b
        for c in range(3):
            M[m, c] = dp[m - 1, c]
        for i in range(m - 2, -1, -1):
            for c in range(3):
                M[i + 1, c] = dp[i, c] - cp[i] * M[i + 2, c]
    for i in range(n - 1):
        h = t[i + 1] - t[i]
        for c in range(3):
            seg = 0.5 * h * (w[i, c] + w[i + 1, c]) - h * h * h / 24.0 * (M[i, c] + M[i + 1, c])
            cum[i + 1, c] = cum[i, c] + seg
    return M, cum


@njit(cache=True)
def _spline_eval(th: np.ndarray, w: np.ndarray, M: np.ndarray, cum: np.ndarray, t: np.ndarray):  # pragma: no cover
    """(K, 3) the integral of the natural spline (:func:`_spline_build`) at (K,) times ``t``;
    outside ``[th[0], th[-1]]`` the end rate is held."""
    n = th.size
    out = np.empty((t.size, 3))
    for k in range(t.size):
        tk = t[k]
        if n < 2:
            for c in range(3):
                out[k, c] = (tk - th[0]) * w[0, c]
            continue
        tc = min(max(tk, th[0]), th[n - 1])
        i = min(max(np.searchsorted(th, tc, side="right") - 1, 0), n - 2)
        h = th[i + 1] - th[i]
        s = tc - th[i]
        for c in range(3):
            slope = (w[i + 1, c] - w[i, c]) / h - h * (2.0 * M[i, c] + M[i + 1, c]) / 6.0
            out[k, c] = cum[i, c] + s * (w[i, c] + s * (0.5 * slope + s * (M[i, c] / 6.0 + s * (M[i + 1, c] - M[i, c]) / (24.0 * h))))
            if tk < th[0]:
                out[k, c] += (tk - tc) * w[0, c]
            elif tk > th[n - 1]:
                out[k, c] += (tk - tc) * w[n - 1, c]
    return out


@njit(cache=True)
def _ar_predict(t: np.ndarray, w: np.ndarray, order: int, n_fit: int, n_ahead: int):  # pragma: no cover (compiled)
    """(k, 3) the rates at the next ``n_ahead`` sample times predicted by a per-axis linear
    predictor (AR(``order``) with a constant) fitted by least squares to the last ``n_fit`` steps,
    or (0, 3) when it is not to be trusted (fewer samples, irregular sampling, or a one-step
    residual not below half that of holding the last sample, summed over the axes)."""
    n = t.size
    need = n_fit + order
    empty = np.zeros((0, 3))
    if n_ahead <= 0 or n < need + 1:
        return empty
    h = (t[n - 1] - t[n - 1 - n_fit]) / n_fit
    if not _regular(t, n - need, h):
        return empty
    out = np.empty((n_ahead, 3))
    r_ar = 0.0
    r_hold = 0.0
    p = order + 1
    for c in range(3):
        A = np.empty((n_fit, p))
        y = np.empty(n_fit)
        for r in range(n_fit):
            k = n - n_fit + r  # the sample predicted by the row
            for i in range(order):
                A[r, i] = w[k - 1 - i, c]
            A[r, order] = 1.0
            y[r] = w[k, c]
            r_hold += (w[k, c] - w[k - 1, c]) ** 2
        coef = _ridge_solve(A, y, 1e-9)
        res = y - A @ coef
        r_ar += np.sum(res * res)
        hist = np.empty(order + n_ahead)
        hist[:order] = w[n - order:, c]
        for j in range(n_ahead):
            v = coef[order]
            for i in range(order):
                v += coef[i] * hist[order + j - 1 - i]
            hist[order + j] = v
            out[j, c] = v
    if not r_ar < 0.25 * r_hold:  # residual RMS below half the hold's
        return empty
    return out


@njit(cache=True)
def _mode_fit(t: np.ndarray, w: np.ndarray, order: int, n_fit: int, tol: float):  # pragma: no cover (compiled)
    """Per axis, the rate over its last ``n_fit + 1`` samples as ``a + b tau + sum_j (c_j cos om_j tau
    + d_j sin om_j tau)``, ``tau = t - t[-1]``, by least squares, with the frequencies ``om_j`` those
    of the oscillating poles (complex, ``0.7 < |z| < 1.3``) of an AR(``order``) predictor fitted to
    the same samples. Returns ``ok`` (3,) (the model reproduces the samples: residual RMS below
    ``tol`` times their spread; and the sampling is regular), ``om`` (3, order // 2) rad/s (0 where
    unused), ``coef`` (3, 2 + 2 (order // 2))."""
    n = t.size
    m = order // 2
    ok = np.zeros(3, dtype=np.bool_)
    om = np.zeros((3, m))
    coef = np.zeros((3, 2 + 2 * m))
    if n < n_fit + order + 2:
        return ok, om, coef
    h = (t[n - 1] - t[n - 1 - n_fit]) / n_fit
    if not _regular(t, n - n_fit - order - 1, h):
        return ok, om, coef
    ns = n_fit + 1  # the samples modelled
    tau = t[n - ns:] - t[n - 1]
    for c in range(3):
        x = w[:, c]
        # AR(order), no constant: x[k] = sum_i a_i x[k-1-i], rows k = n - n_fit .. n - 1
        A = np.empty((n_fit, order))
        y = np.empty(n_fit)
        for r in range(n_fit):
            k = n - n_fit + r
            for i in range(order):
                A[r, i] = x[k - 1 - i]
            y[r] = x[k]
        a = _ridge_solve(A, y, 1e-9)
        roots = _monic_roots(-a)
        k_om = 0
        for z in roots:
            if z.imag > 1e-6 and 0.7 < abs(z) < 1.3 and k_om < m:
                om[c, k_om] = math.atan2(z.imag, z.real) / h
                k_om += 1
        p = 2 + 2 * k_om
        if p > ns - 3:
            continue
        Bm = np.empty((ns, p))
        for r in range(ns):
            Bm[r, 0] = 1.0
            Bm[r, 1] = tau[r]
            for j in range(k_om):
                Bm[r, 2 + 2 * j] = math.cos(om[c, j] * tau[r])
                Bm[r, 3 + 2 * j] = math.sin(om[c, j] * tau[r])
        xs = np.ascontiguousarray(x[n - ns:])
        sol = _ridge_solve(Bm, xs, 1e-10)  # (a slow pole's cosine is nearly the constant)
        res = xs - Bm @ sol
        spread = np.std(xs)
        if np.sqrt(np.mean(res * res)) < tol * max(spread, 1e-12):
            ok[c] = True
            for j in range(p):
                coef[c, j] = sol[j]
    return ok, om, coef


@njit(cache=True)
def _monic_roots(c: np.ndarray) -> np.ndarray:  # pragma: no cover (compiled)
    """The (complex) roots of ``z^p + c[0] z^(p-1) + ... + c[p-1]`` by the Durand-Kerner
    (Weierstrass) iteration: for the few roots of a low-order predictor, run at every IMU sample, it
    is much cheaper than ``np.roots``' companion eigenvalues, to the same 1e-12 (tests). Iterations
    stop when no root moves by more than 1e-13 relative to the roots' scale (at most 500)."""
    p = c.size
    r = np.empty(p, dtype=np.complex128)
    scale = 1.0
    for i in range(p):
        scale = max(scale, abs(c[i]) ** (1.0 / (i + 1)))
    seed = complex(0.4, 0.9)
    z = complex(scale, 0.0)
    for i in range(p):
        z = z * seed  # not a root of unity: distinct starting points
        r[i] = z
    for _ in range(500):
        moved = 0.0
        for i in range(p):
            num = complex(1.0, 0.0)
            zi = r[i]
            v = complex(1.0, 0.0)
            for k in range(p):  # Horner: the monic polynomial at zi
                v = v * zi + c[k]
            for j in range(p):
                if j != i:
                    num = num * (zi - r[j])
            if num == 0:
                num = complex(1e-300, 0.0)
            d = v / num
            r[i] = zi - d
            moved = max(moved, abs(d))
        if moved <= 1e-13 * scale:
            break
    return r


@njit(cache=True)
def _mode_integral(om, coef, c: int, tau: float) -> float:  # pragma: no cover (compiled)
    v = coef[c, 0] * tau + 0.5 * coef[c, 1] * tau * tau
    for j in range(om.shape[1]):
        o = om[c, j]
        if o != 0.0:
            v += (coef[c, 2 + 2 * j] * math.sin(o * tau) - coef[c, 3 + 2 * j] * math.cos(o * tau)) / o
    return v


@njit(cache=True)
def _mode_rate(om, coef, c: int, tau: float) -> float:  # pragma: no cover (compiled)
    r = coef[c, 0] + coef[c, 1] * tau
    for j in range(om.shape[1]):
        o = om[c, j]
        if o != 0.0:
            r += coef[c, 2 + 2 * j] * math.cos(o * tau) + coef[c, 3 + 2 * j] * math.sin(o * tau)
    return r


@njit(cache=True)
def _mode_eval(ok, om, coef, t_n: float, t_join: float, t_end: float, base, t, out) -> None:  # pragma: no cover
    """In place: ``out[k, c]`` for ``t[k] >= t_join`` on the modelled axes becomes
    ``Theta(t_join)`` (the spline's, ``base``) plus the model's integral from ``t_join``; past
    ``t_end`` (one sample interval after the newest sample) the model's rate there is held, as the
    spline holds its end rate: a fitted drift is not extrapolated over an IMU gap."""
    n_in = 0
    t_hi = t_join
    for k in range(t.size):
        if t[k] >= t_join:
            n_in += 1
            t_hi = max(t_hi, min(t[k], t_end))
    if n_in == 0:
        return
    # Many queries (a window's transitions): the integral on a 0.1 ms grid, cubic Hermite between
    # its nodes (values and rates exact): relative error ~(om dt)^4 / 384, 1e-8 at 95 Hz.
    dt_grid = 1e-4
    n_grid = int((t_hi - t_join) / dt_grid) + 2
    use_grid = n_in > 2 * n_grid
    for c in range(3):
        if not ok[c]:
            continue
        i0 = _mode_integral(om, coef, c, t_join - t_n)
        i_end = _mode_integral(om, coef, c, t_end - t_n) - i0
        r_end = _mode_rate(om, coef, c, t_end - t_n)
        if use_grid:
            gv = np.empty(n_grid)
            gr = np.empty(n_grid)
            for g in range(n_grid):
                tau = t_join + g * dt_grid - t_n
                gv[g] = _mode_integral(om, coef, c, tau)
                gr[g] = _mode_rate(om, coef, c, tau)
        for k in range(t.size):
            tk = t[k]
            if tk < t_join:
                continue
            if tk > t_end:
                out[k, c] = base[c] + i_end + (tk - t_end) * r_end
            elif not use_grid:
                out[k, c] = base[c] + _mode_integral(om, coef, c, tk - t_n) - i0
            else:
                x = (tk - t_join) / dt_grid
                g = min(int(x), n_grid - 2)
                u = x - g
                u2 = u * u
                u3 = u2 * u
                v = ((2 * u3 - 3 * u2 + 1) * gv[g] + (u3 - 2 * u2 + u) * dt_grid * gr[g]
                     + (-2 * u3 + 3 * u2) * gv[g + 1] + (u3 - u2) * dt_grid * gr[g + 1])
                out[k, c] = base[c] + v - i0


@njit(cache=True)
def _regular(t: np.ndarray, first: int, h: float) -> bool:  # pragma: no cover (compiled)
    """Every step ``t[i] - t[i - 1]``, ``i >= max(first, 1)``, within 25 % of ``h``."""
    for i in range(max(first, 1), t.size):
        d = t[i] - t[i - 1]
        if d < 0.75 * h or d > 1.25 * h:
            return False
    return True


@njit(cache=True)
def _ridge_solve(A: np.ndarray, y: np.ndarray, rel: float) -> np.ndarray:  # pragma: no cover (compiled)
    """Least squares ``A x ~ y`` by the normal equations, the diagonal raised by ``rel`` times its
    mean (conditioning only: the small systems here are well posed but may be near-collinear)."""
    At = np.ascontiguousarray(A.T)
    G = At @ A
    p = G.shape[0]
    tr = 0.0
    for i in range(p):
        tr += G[i, i]
    for i in range(p):
        G[i, i] += rel * tr / p + 1e-300
    return np.linalg.solve(G, At @ y)


def extrapolate_rate(t: np.ndarray, w: np.ndarray, t_query: float, span_s: float = 0.04) -> np.ndarray:
    """A rate (3,) at ``t_query`` from its recent samples ``t`` (N,) s and ``w`` (N, 3): the least-squares
    line through the samples within ``span_s`` of the newest, evaluated at ``t_query``; the newest
    sample itself with fewer than 3 samples there (or all at one time).

    What for: the live front end learns the rover's rate ``w_L`` only from the back end's estimates,
    each one up to ``LtkfConfig.stale_s`` old when a sample is processed (one sample, 5 ms, in lock
    step; tens of ms behind real time). The rover's rate moves slowly (turns, weaving and bumps
    below ~1 Hz) but not negligibly: its rate of change ``w'`` reaches ~1 rad/s^2, so holding the
    newest value errs by ``w' * age`` (0.02 rad/s, 15 px/s at f = 772 px, after 20 ms). A line
    removes that first-order term, leaving the curvature (``w'' age^2 / 2``, < 1e-3 rad/s) and the
    fit's noise: the rover gyro's ~2.4e-3 rad/s per 200 Hz sample gives a slope of ~0.08 rad/s^2
    std over 40 ms (8 samples), ~2e-3 rad/s at 20 ms ahead.
    """
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    w = np.asarray(w, dtype=np.float64).reshape(-1, 3)
    if t.size == 0:
        raise ValueError("extrapolate_rate: no samples")
    t_new = float(t[-1])
    sel = t >= t_new - span_s
    ts, ws = t[sel] - t_new, w[sel]
    if ts.size < 3 or float(np.ptp(ts)) <= 0.0:
        return w[-1].copy()
    X = np.column_stack([np.ones_like(ts), ts])
    coef, *_ = np.linalg.lstsq(X, ws, rcond=None)
    return coef[0] + coef[1] * (float(t_query) - t_new)
