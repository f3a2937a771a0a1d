"""Landmark identification: 1-D GMM over transition frequencies, J by BIC (paper §III-B, Alg. 1).

Each 10 ms window's transition frequencies ``F`` are modelled as a 1-D Gaussian mixture (paper
eq. 3) fitted by EM (eqs. 5-8) for J = 1..J_max; the J minimising the BIC is the number of
frequency clusters in view. Clusters are then matched to the rig's frequency table.

BIC. The paper's eqs. 9-10 are garbled: the "error covariance" ``1/N sum (f_n - mu_j)`` lacks
a square (and a responsibility weighting), and the parameter count ``alpha = 4`` does not grow
with J, so it cannot penalise extra components. The standard criterion is used instead,

    BIC(J) = -2 ln L(J) + k(J) ln N,   k(J) = 3J - 1   (J means, J variances, J-1 free weights),

with ``ln L`` the mixture log-likelihood of the N frequencies: what scikit-learn's
``GaussianMixture(covariance_type="full").bic`` computes.

Fast path (:func:`fit_gmm_bic`). scikit-learn's sweep costs 0.2-1 s per window here (k-means
init, per-J Python overhead) against a 10 ms window budget. Instead:

- the frequencies are binned in *period* space, bins ``bin_frac`` of the clusters' period
  spread: transition jitter is a jitter of periods, so every landmark's cluster spans the same
  number of period bins whatever its frequency; each bin keeps its points' count, mean frequency
  and within-bin scatter, so the M step's moments are those of the raw points;
- the initial means are deterministic: the warm-start means (``init``, e.g. the previous
  window's) that still have data, the peaks of the smoothed period histogram (tallest first,
  non-maximum suppressed), then farthest-first points (isolated outliers get a component, as in
  k-means++ seeding); model J starts from the first J, each bin at its nearest mean, components
  at their runs' moments (as scikit-learn starts from k-means labels);
- EM runs on the bins for all J = 1..J_max at once in one compiled (numba) kernel, the E step's
  log densities a quadratic form in centred frequencies; each J stops on scikit-learn's rule
  (change of log-likelihood per point < ``tol``) and leaves the active set;
- the BIC of the best model and of the runner-up (if within ``exact_margin``) is evaluated
  exactly on the raw frequencies and J_opt chosen between them; labels come from the winner.

Measured against the reference :func:`fit_gmm_bic_sklearn` (tests/frontend/test_clustering.py,
seeded windows of 1-7 landmarks from the paper's table and 220-800 Hz): on clean windows J_opt and
the means (0.5 Hz) agree on 15-16 of 16 windows; the others have overlapping 640/720/800 Hz
clusters where scikit-learn stops early at its tol and the fast fit has the same or a better
BIC. With mains and isolated outliers the BIC optimum has degenerate one-point components and
both fits are local optima that often differ in J; the fast one was not worse (BIC + 2) on
9-10 of 10 windows, and every landmark had its component.

The reference is not reproducible on real windows. On 80 windows the identifier fed the mixture
in a simulated 12 s paper-square (N 180-420, 4-7 landmarks; the 500-600 Hz clusters wide and
heavy-tailed, as ``f = k / span`` is not Gaussian), scikit-learn agrees with itself (seed 0 vs
seed 1) on J_opt in 60 of 80 windows, 62 of 80 with ``n_init=8``; the fast fit agrees with the
``n_init=8`` reference in 45. An exhaustive split/merge search puts the BIC optimum at J = 9-10 on
36 of 40 of those windows, through components on one to six stray transitions (allowed by
``reg_covar`` 1e-6) or a core-and-tail pair on one landmark: which of these near-equal optima (BIC
within 0.2-30) a fit reports depends on its seeding. A fast fit that optimised harder (split and
merge moves for every J, measured: BIC at or below the reference's at every J on 97 % of
(window, J) pairs, 1.7x slower) agreed with the reference on fewer windows (38 of 80), as it found
the better optima k-means seeding misses; so "the same J_opt as scikit-learn" on such windows is
a statement about seeding, not about the fit, and is not met. On clean windows (each cluster
Gaussian) the J_opt agree (15-16 of 16); the identifications never depend on it (0 wrong,
100 % identified on the simulator). ``bench/clustering.py`` prints the
latencies (about 1 ms per window at N = 1000 against 0.2-0.7 s). The histogram peaks, the
binning, the seeding and the hard initialisation, the exact BIC and the bin labels, and the
identifier's per-window steps (labels of the short chains, pixel vote, outlier
cut, pooled statistics, members' blob and median period) are compiled too (numba): on the
1200 windows of a 12 s paper-square recording (N ~ 240, 7 landmarks) the identifier takes
0.74 ms median, 1.1 ms p99 per window against 1.44 / 2.1 ms for the numpy version, with the same
labels, members and fits (frequencies within 1e-10 Hz: only summation orders differ).

Identification (:class:`LandmarkIdentifier`, see its docstring for the steps). Transitions under
``fd_hz`` are ignored, and so are those out of the band where a landmark could match; the GMM is
fitted on the transitions measured over >= 3 periods; a pixel-majority vote and the largest blob
clean each cluster; a cluster is matched to the nearest rig frequency within a tolerance from its
spread, bounded by half the gap to the neighbouring rig frequency; unmatched clusters (mains
flicker, hot pixels, clutter) are dropped, one landmark is reported at most once. The window
estimate is 1 / median period of the members with >= 3 periods (periods, not frequencies: the
mean of ``f = 1/dt`` is biased up by ``var(dt) / T^2``), and ``freq_hz`` a per-landmark Kalman
filter over windows (LED frequencies are stable). Tests keep it within 1.2 Hz of the truth at
200-800 Hz with 30-40 us jitter, moving spots and LEDs 0.3 % off nominal; on the simulator's
paper-hover, paper-square and mars-far recordings (3 s each) within 1.3 Hz, 100 % of the visible
landmarks identified, none wrongly (the paper reports 3.21 Hz).
"""

from __future__ import annotations

from dataclasses import dataclass

import math

import numpy as np
from numba import njit

from .centroids import _largest_blob

_LOG_2PI = float(np.log(2.0 * np.pi))
_SETTLE_BIC = 30.0  # BIC lead beyond which a still-improving model is settled (see fit_gmm_bic)
_EXP_ZERO = -750.0  # np.exp(x) == 0.0 exactly for x below this (float64 underflow at -745.13)
_TRACK_RESTART = 3  # consecutive gated-out windows after which a frequency track restarts


@dataclass(frozen=True)
class GmmFit:
    """A 1-D Gaussian mixture chosen by BIC.

    ``n_components``: J_opt; ``means``, ``stds`` (Hz), ``weights``: (J_opt,), sorted by mean;
    ``bic``: (j_max,) BIC of J = 1..j_max (``inf`` where J > N); ``labels``: (N,) component index
    (into ``means``) of each input frequency, -1 for none (empty fit).
    """

    n_components: int
    means: np.ndarray
    stds: np.ndarray
    weights: np.ndarray
    bic: np.ndarray
    labels: np.ndarray

    def predict(self, f_hz) -> np.ndarray:
        """(M,) most probable component of each frequency ``f_hz`` (M,), Hz; -1 for an empty fit."""
        f = np.asarray(f_hz, dtype=np.float64).ravel()
        if self.n_components == 0:
            return np.full(f.size, -1, dtype=np.intp)
        return np.argmax(_log_weighted_pdf(f, self.means, self.stds**2, self.weights), axis=0)

    @staticmethod
    def empty(n: int, j_max: int) -> "GmmFit":
        z = np.empty(0)
        return GmmFit(0, z, z.copy(), z.copy(), np.full(j_max, np.inf), np.full(n, -1, dtype=np.intp))


def _check_j_max(j_max: int) -> None:
    if not (isinstance(j_max, (int, np.integer)) and 1 <= j_max <= 50):
        raise ValueError(f"j_max must be an int in 1..50, got {j_max!r}")


def _check_f(f_hz, j_max: int) -> np.ndarray:
    f = np.asarray(f_hz, dtype=np.float64).ravel()
    _check_j_max(j_max)
    if f.size and not (np.all(np.isfinite(f)) and f.min() > 0.0):
        raise ValueError("f_hz must be finite and > 0 Hz")
    return f


def _n_params(J):
    return 3 * J - 1


# --------------------------------------------------------------------------- reference


def fit_gmm_bic_sklearn(f_hz, j_max: int = 10, seed: int = 0, n_init: int = 1) -> GmmFit:
    """Reference: scikit-learn ``GaussianMixture(J, covariance_type="full")`` for J = 1..j_max, min BIC.

    ``f_hz``: (N,) frequencies (Hz); ``seed``: ``random_state``; ``n_init``: k-means restarts per J
    (the best likelihood is kept). Slow (tens to hundreds of ms per restart); for tests and
    benchmarks. On real windows its J_opt is not reproducible (see the module docstring).
    """
    from sklearn.mixture import GaussianMixture  # heavy import, only where the reference is wanted

    f = _check_f(f_hz, j_max)
    n = f.size
    if n == 0:
        return GmmFit.empty(0, j_max)
    X = f[:, None]
    bic = np.full(j_max, np.inf)
    models = {}
    for J in range(1, min(j_max, n) + 1):
        g = GaussianMixture(n_components=J, covariance_type="full", random_state=seed, n_init=n_init).fit(X)
        bic[J - 1] = g.bic(X)
        models[J] = g
    J = int(np.argmin(bic)) + 1
    g = models[J]
    order = np.argsort(g.means_.ravel())
    rank = np.empty(J, dtype=np.intp)
    rank[order] = np.arange(J)
    return GmmFit(
        J,
        g.means_.ravel()[order],
        np.sqrt(g.covariances_.ravel()[order]),
        g.weights_[order],
        bic,
        rank[g.predict(X)],
    )


# --------------------------------------------------------------------------- fast path


def fit_gmm_bic(
    f_hz,
    j_max: int = 10,
    *,
    init: np.ndarray | None = None,
    bin_frac: float = 0.35,
    smooth_s: float = 10e-6,
    max_iter: int = 100,
    tol: float = 1e-3,
    reg_covar: float = 1e-6,
    exact_margin: float = 10.0,
) -> GmmFit:
    """1-D GMM + BIC over J = 1..j_max, fast (see the module docstring for the method).

    ``f_hz``: (N,) frequencies (Hz, > 0); ``init``: optional initial means (Hz) for the warm start,
    e.g. the previous window's ``means``; ``bin_frac``: period bin width as a fraction of the
    period spread of the narrowest big cluster; ``smooth_s``: kernel width (s) of the period
    histogram whose peaks seed the means; ``max_iter``, ``tol``: EM stops when no model's
    log-likelihood per point changes by more than ``tol`` (scikit-learn's rule); ``reg_covar``:
    added to every variance (Hz^2, as scikit-learn); ``exact_margin``: the best model on the
    binned BIC and the runner-up, if within this of it, have their BIC re-evaluated exactly on the
    raw points, and J_opt is chosen among them (the others keep the binned value, corrected to second
    order for the within-bin scatter; it was measured within 2.3 of the exact value in 95 % of
    models).
    Input is not modified.
    """
    f = _check_f(f_hz, j_max)
    return _fit_gmm_bic(f, j_max, init, bin_frac, smooth_s, max_iter, tol, reg_covar, exact_margin)


_FIT_DEFAULTS = {k: v for k, v in fit_gmm_bic.__kwdefaults__.items() if k != "init"}


def _model_offsets(jm: int) -> tuple[np.ndarray, np.ndarray]:
    """For J = 1..jm: (jm + 1,) component offsets of the models (model m owns offs[m]:offs[m + 1])
    and (jm,) their numbers of parameters (read-only); cached, not to be modified."""
    got = _OFFSETS.get(jm)
    if got is None:
        offs = np.concatenate([[0], np.cumsum(np.arange(1, jm + 1))])
        k = _n_params(np.arange(1, jm + 1)).astype(np.float64)
        k.flags.writeable = False
        got = _OFFSETS[jm] = (offs, k)
    return got


_OFFSETS: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _fit_gmm_bic(f, j_max, init, bin_frac, smooth_s, max_iter, tol, reg_covar, exact_margin) -> GmmFit:
    """:func:`fit_gmm_bic` on (N,) float64 ``f`` already checked (finite, > 0 Hz; ``j_max`` valid)."""
    n = f.size
    if n == 0:
        return GmmFit.empty(0, j_max)
    jm = int(min(j_max, n))
    u = 1.0 / f
    peaks_u, peaks_m, sd_u = _period_peaks(u, smooth_s)
    # ---- bins in period space, bin_frac of the cluster spread: count, mean f, within-bin scatter
    x, w, s_in, inv = _period_bins(f, u, max(bin_frac * sd_u, 1e-9))  # ascending in f
    x_ref = float(np.dot(w, x) / n)  # centred frequencies keep the quadratic forms below exact
    xc = x - x_ref

    # ---- all models at once: model m (J = m + 1) owns components offs[m]:offs[m + 1]
    offs, k_params = _model_offsets(jm)
    cand = _candidates(init, peaks_u, peaks_m, sd_u, 1.0 / x, jm, n)
    mu, var, pi = _hard_init(cand - x_ref, xc, w, s_in, sd_u, reg_covar, x_ref)
    ll = _em_all_models(xc, w, s_in, mu, var, pi, offs, float(n), int(max_iter), float(tol), float(reg_covar))
    mu = mu + x_ref
    bic = np.full(j_max, np.inf)
    log_n = np.log(n)
    bic[:jm] = -2.0 * ll + k_params * log_n
    # ---- exact BIC on the raw points for the winner and its closest contender (if close)
    order_b = np.argsort(bic[:jm], kind="stable")[:2]
    close = order_b[bic[order_b] <= bic[order_b[0]] + max(exact_margin, 0.0)]
    fc = f - x_ref
    for m in close:
        sl = slice(offs[m], offs[m + 1])
        bic[m] = -2.0 * _exact_loglik(fc, mu[sl] - x_ref, var[sl], pi[sl]) + _n_params(m + 1) * log_n
    best = int(close[np.argmin(bic[close])])
    J = best + 1
    sl = slice(offs[best], offs[best + 1])
    order = np.argsort(mu[sl])
    rank = np.empty(J, dtype=np.int64)
    rank[order] = np.arange(J)
    # labels: the most probable component at each bin (bins are a fraction of a spread wide)
    labels = _bin_labels(x, mu[sl], var[sl], pi[sl], rank, inv)
    return GmmFit(J, mu[sl][order], np.sqrt(var[sl][order]), pi[sl][order], bic, labels)


@njit(cache=True)
def _period_bins(f: np.ndarray, u: np.ndarray, bw: float):  # pragma: no cover (compiled)
    """Bins of width ``bw`` (s) in period ``u = 1/f`` (N,): the non-empty ones, ascending in f.

    Returns (B,) each bin's mean frequency (Hz), count, within-bin scatter ``sum (f - mean)^2``
    (Hz^2), and (N,) each point's bin. Sums run in input order (as ``np.bincount``).
    """
    n = f.size
    ub = np.empty(n, dtype=np.int64)
    for i in range(n):
        ub[i] = np.int64(np.floor(u[i] / bw))
    ub0 = ub.min()
    span = ub.max() - ub0 + 1
    inv = np.empty(n, dtype=np.int64)
    if span <= 8 * n + 4096:  # counting
        cnt = np.zeros(span, dtype=np.int64)
        for i in range(n):
            cnt[ub[i] - ub0] += 1
        remap = np.empty(span, dtype=np.int64)
        n_b = 0
        for k in range(span - 1, -1, -1):  # descending period = ascending f
            if cnt[k]:
                remap[k] = n_b
                n_b += 1
        for i in range(n):
            inv[i] = remap[ub[i] - ub0]
    else:
        uq = np.unique(ub)
        n_b = uq.size
        for i in range(n):
            inv[i] = n_b - 1 - np.searchsorted(uq, ub[i])
    w = np.zeros(n_b)
    x = np.zeros(n_b)
    s_in = np.zeros(n_b)
    for i in range(n):
        w[inv[i]] += 1.0
        x[inv[i]] += f[i]
    for b in range(n_b):
        x[b] /= w[b]
    for i in range(n):
        d = f[i] - x[inv[i]]
        s_in[inv[i]] += d * d
    return x, w, s_in, inv


@njit(cache=True, error_model="numpy")
def _exact_loglik(fc: np.ndarray, mc: np.ndarray, var: np.ndarray, pi: np.ndarray) -> float:  # pragma: no cover
    """Mixture log-likelihood of (N,) centred frequencies ``fc`` (Hz) under components (J,)
    centred means ``mc`` (Hz), variances ``var`` (Hz^2), weights ``pi``; log-sum-exp per point."""
    J = mc.size
    q0 = np.empty(J)
    q1 = np.empty(J)
    q2 = np.empty(J)
    for j in range(J):
        iv = 1.0 / var[j]
        q0[j] = -0.5 * iv
        q1[j] = mc[j] * iv
        q2[j] = np.log(pi[j]) - 0.5 * (_LOG_2PI + np.log(var[j]) + mc[j] * mc[j] * iv)
    z = np.empty(J)
    tot_ll = 0.0
    for i in range(fc.size):
        x = fc[i]
        xx = x * x
        zmax = -np.inf
        for j in range(J):
            z[j] = q0[j] * xx + q1[j] * x + q2[j]
            zmax = max(zmax, z[j])
        tot = 0.0
        for j in range(J):
            tot += np.exp(z[j] - zmax)
        tot_ll += zmax + np.log(tot)
    return tot_ll


@njit(cache=True, error_model="numpy")
def _bin_labels(x, mu, var, pi, rank, inv):  # pragma: no cover (compiled)
    """(N,) ``rank`` of the most probable component (first on ties, as ``np.argmax``) of each
    point's bin: ``x`` (B,) bin mean frequencies (Hz), ``mu, var, pi`` (J,) the mixture,
    ``inv`` (N,) each point's bin."""
    J = mu.size
    c = np.empty(J)
    for j in range(J):
        c[j] = np.log(pi[j]) - 0.5 * (_LOG_2PI + np.log(var[j]))
    lab_b = np.empty(x.size, dtype=np.int64)
    for b in range(x.size):
        best, zb = 0, -np.inf
        for j in range(J):
            d = x[b] - mu[j]
            z = d * d * (-0.5 / var[j]) + c[j]
            if j == 0 or z > zb:
                best, zb = j, z
        lab_b[b] = rank[best]
    out = np.empty(inv.size, dtype=np.int64)
    for i in range(inv.size):
        out[i] = lab_b[inv[i]]
    return out


def _log_weighted_pdf(f: np.ndarray, mu: np.ndarray, var: np.ndarray, pi: np.ndarray) -> np.ndarray:
    """(C, N) log(pi_c N(f | mu_c, var_c))."""
    d = f[None, :] - mu[:, None]
    d *= d
    d *= (-0.5 / var)[:, None]
    with np.errstate(divide="ignore"):
        d += (np.log(pi) - 0.5 * (_LOG_2PI + np.log(var)))[:, None]
    return d


@njit(cache=True, error_model="numpy")
def _em_all_models(xc, w, s_in, mu, var, pi, offs, n, max_iter, tol, reg_covar):  # pragma: no cover (compiled)
    """EM (eqs. 5-8) on weighted bins for every model at once; updates ``mu, var, pi`` in place.

    ``xc, w, s_in``: (B,) bin mean frequencies (centred, Hz), counts and within-bin scatter
    (Hz^2); ``mu, var, pi``: (C,) flat component parameters, model ``m`` (J = m + 1) owning
    ``offs[m]:offs[m + 1]``; ``n``: number of points. Returns (M,) the log-likelihood of each
    model at its last E step. Each model stops on scikit-learn's rule (change of the
    log-likelihood < ``tol`` per point) or, when far behind the best one by more than
    ``_SETTLE_BIC`` plus 40 iterations of its current gain, as settled (it cannot become J_opt);
    its parameters are then those of one M step after its last E step, as in scikit-learn.
    The log-likelihood is corrected to second order for the within-bin scatter.
    """
    n_m = offs.size - 1
    n_b = xc.size
    log_n = np.log(n)
    ll = np.full(n_m, -np.inf)
    active = np.ones(n_m, dtype=np.bool_)
    ll_new = np.empty(n_m)
    gain = np.empty(n_m)
    j_max = offs[n_m] - offs[n_m - 1]
    z = np.empty(j_max)
    q0 = np.empty(j_max)
    q1 = np.empty(j_max)
    q2 = np.empty(j_max)
    mom = np.empty((j_max, 4))
    eps10 = 10.0 * np.finfo(np.float64).eps
    for _ in range(max_iter):
        n_active = 0
        for m in range(n_m):
            if not active[m]:
                continue
            c0 = offs[m]
            J = offs[m + 1] - c0
            for j in range(J):
                iv = 1.0 / var[c0 + j]
                q0[j] = -0.5 * iv
                q1[j] = mu[c0 + j] * iv
                q2[j] = np.log(pi[c0 + j]) - 0.5 * (_LOG_2PI + np.log(var[c0 + j]) + mu[c0 + j] * q1[j])
                mom[j, 0] = mom[j, 1] = mom[j, 2] = mom[j, 3] = 0.0
            lm = 0.0
            for b in range(n_b):  # E step (eq. 5), log domain with one shift per bin
                x = xc[b]
                xx = x * x
                zmax = -np.inf
                for j in range(J):
                    z[j] = q0[j] * xx + q1[j] * x + q2[j]
                    if z[j] > zmax:
                        zmax = z[j]
                tot = 0.0
                for j in range(J):
                    d = z[j] - zmax
                    # exp underflows to exactly 0 below -745.2: skip it (and the zero moments below)
                    z[j] = np.exp(d) if d > _EXP_ZERO else 0.0
                    tot += z[j]
                lm += w[b] * (np.log(tot) + zmax)
                wb, wx, wxx, sb = w[b], w[b] * x, w[b] * xx + s_in[b], s_in[b]
                for j in range(J):
                    if z[j] == 0.0:
                        continue  # adds exact zeros to the moments
                    r = z[j] / tot  # responsibility
                    mom[j, 0] += r * wb
                    mom[j, 1] += r * wx
                    mom[j, 2] += r * wxx
                    mom[j, 3] += r * sb
            for j in range(J):  # M step (eqs. 6-8), weighted by bin counts, within-bin scatter included
                lm += mom[j, 3] * q0[j]  # -0.5 s_in / var: 2nd-order correction of ln L
                nk = max(mom[j, 0], eps10)
                mk = mom[j, 1] / nk
                mu[c0 + j] = mk
                var[c0 + j] = max(mom[j, 2] / nk - mk * mk, 0.0) + reg_covar
                pi[c0 + j] = nk / n
            ll_new[m] = lm
            gain[m] = lm - ll[m]
            ll[m] = lm
            n_active += 1
        if n_active == 0:
            break
        bic_min = np.inf
        for m in range(n_m):
            if active[m]:
                bic_min = min(bic_min, -2.0 * ll_new[m] + (3.0 * m + 2.0) * log_n)  # k(J) = 3J - 1
        for m in range(n_m):
            if active[m]:
                bic_m = -2.0 * ll_new[m] + (3.0 * m + 2.0) * log_n
                if abs(gain[m]) < tol * n or bic_m - bic_min > _SETTLE_BIC + 40.0 * abs(gain[m]):
                    active[m] = False
    return ll


@njit(cache=True)
def _period_peaks(u: np.ndarray, smooth_s: float):  # pragma: no cover (compiled)
    """Peaks of the smoothed period histogram: positions (s) and masses (points within two
    spreads), tallest first, and the clusters' period spread (s).

    The histogram (2 us bins) is smoothed by two boxes (~ a Gaussian of sigma ``smooth_s``). The
    spread is the narrowest half-width at half maximum (as a Gaussian sigma, the kernel removed)
    among the peaks at least a quarter as tall as the tallest: transition jitter is a period
    jitter, so the landmark clusters share one spread in period space whatever their frequency.
    (Counts are integers, so the running sums are exact whatever their order.)
    """
    lo, hi = u.min(), u.max()
    fine = max(2e-6, (hi - lo) / 20_000.0)
    sk = smooth_s / fine
    k = max(1, int(round((np.sqrt(6.0 * sk * sk + 1.0) - 1.0) / 2.0)))  # two boxes of 2k+1 bins
    var_k = ((2 * k + 1) ** 2 - 1) / 6.0
    pad = 2 * k + 2
    ub = np.floor((u - lo) / fine).astype(np.int64) + pad
    L = ub.max() + pad + 1
    ch = np.zeros(L + 2 * k + 1)  # cumulative sum of the histogram, k + 1 zeros before, k after
    for i in range(ub.size):
        ch[ub[i] + k + 1] += 1.0
    for i in range(1, ch.size):
        ch[i] += ch[i - 1]
    c2 = np.zeros(L + 2 * k + 1)  # moving sum over 2k+1 bins, twice
    for i in range(L):
        c2[i + k + 1] = ch[i + 2 * k + 1] - ch[i]
    for i in range(1, c2.size):
        c2[i] += c2[i - 1]
    hs = np.empty(L)
    for i in range(L):
        hs[i] = c2[i + 2 * k + 1] - c2[i]
    n_pk = 0
    pk = np.empty(L, dtype=np.int64)
    for i in range(1, L - 1):
        if hs[i] > hs[i - 1] and hs[i] >= hs[i + 1]:
            pk[n_pk] = i
            n_pk += 1
    if n_pk == 0:
        pk[0] = np.argmax(hs)
        n_pk = 1
    pk = pk[:n_pk]
    pk = pk[np.argsort(-hs[pk], kind="mergesort")][:64]
    # half width at half maximum of each big peak (>= 1/4 of the tallest, the first 5), within +-win bins
    win = 8 * k + 64
    sd = np.inf
    n_big = 0
    for b in pk:
        if n_big == 5 or hs[b] < 0.25 * hs[pk[0]]:
            break
        n_big += 1
        half = 0.5 * hs[b]
        r = win
        for s in range(1, win + 1):
            if hs[min(b + s, L - 1)] < half:
                r = s
                break
        l = win
        for s in range(1, win + 1):
            if hs[max(b - s, 0)] < half:
                l = s
                break
        hw = 0.5 * (l + r) - 0.5
        sd = min(sd, np.sqrt(max((hw / 1.1774) ** 2 - var_k, 1.0)))
    # mass within +-2 spreads, from the first cumulative sum (h[i] is ch[i + k + 1] - ch[i + k])
    reach = max(1, int(round(2.0 * sd)))
    mass = np.empty(pk.size)
    for i in range(pk.size):
        mass[i] = ch[min(pk[i] + reach, L - 1) + k + 1] - ch[max(pk[i] - reach, 0) + k]
    return lo + (pk - pad + 0.5) * fine, mass, sd * fine


def _candidates(init, peaks_u, peaks_m, sd_u, ub, jm, n) -> np.ndarray:
    """Initial means (Hz, (jm,)) in order of use: model J starts from the first J.

    The warm-start means that have a histogram peak within two spreads, then the histogram peaks
    holding at least ``max(5, 2 % of N)`` points (tallest first, each more than two spreads from
    those before), then farthest-first bins (``ub``: bin periods, s): the bin farthest in f from
    every candidate so far, so that isolated outliers get a component as k-means++ seeding gives
    them, then the remaining peaks, then quantiles.
    """
    init_a = np.empty(0) if init is None else np.ascontiguousarray(init, dtype=np.float64).ravel()
    cu, nc = _candidates_kernel(init_a, peaks_u, peaks_m, float(sd_u), ub, int(jm), float(n))
    cu = cu[:nc]
    if nc < jm:  # fewer distinct places than components: spread the rest over the quantiles
        cu = np.concatenate([cu, np.quantile(ub, (np.arange(jm - nc) + 0.5) / (jm - nc))])
    return 1.0 / cu


@njit(cache=True)
def _candidates_kernel(init, pk, peaks_m, sd_u, ub, jm, n):  # pragma: no cover (compiled)
    """:func:`_candidates` up to the quantiles: (jm,) candidate periods (s) and how many are set."""
    sep = 2.0 * sd_u
    cu = np.empty(jm)
    nc = 0
    for v in init:
        if np.isfinite(v) and v > 0 and nc < jm:
            c = 1.0 / v
            # a stale warm-start mean (its landmark gone from view) is dropped
            if np.min(np.abs(pk - c)) <= sep:
                cu[nc] = c
                nc += 1
    thr = max(5.0, 0.02 * n)
    for i in range(pk.size):
        if nc >= jm:
            break
        if peaks_m[i] >= thr and (nc == 0 or np.min(np.abs(cu[:nc] - pk[i])) > sep):
            cu[nc] = pk[i]
            nc += 1
    if nc == 0:
        cu[0] = pk[0]
        nc = 1
    if nc < jm:
        # farthest-first in f (k-means++ seeding measures D^2 in f): isolated outliers first
        fb = 1.0 / ub
        dist = np.full(ub.size, np.inf)
        for j in range(nc):
            fc = 1.0 / cu[j]
            for b in range(ub.size):
                dist[b] = min(dist[b], abs(fb[b] - fc))
        while nc < jm:
            i = np.argmax(dist)
            c = ub[i]
            if np.min(np.abs(cu[:nc] - c)) <= sep:
                break
            cu[nc] = c
            nc += 1
            for b in range(ub.size):
                dist[b] = min(dist[b], abs(fb[b] - fb[i]))
    for i in range(pk.size):
        if nc >= jm:
            break
        if peaks_m[i] < thr and np.min(np.abs(cu[:nc] - pk[i])) > 0.5 * sep:
            cu[nc] = pk[i]
            nc += 1
    return cu, nc


@njit(cache=True)
def _hard_init(cand, x, w, s_in, sd_u, reg_covar, x_ref):  # pragma: no cover (compiled)
    """Means, variances, weights of every model (flat (C,), model-major, ascending in f), compiled.

    Model J starts from the first J candidates; each bin goes to its nearest one (``x``
    ascending, so the partition is into contiguous runs) and each component starts at its run's
    moments, as scikit-learn starts from k-means labels (Lloyd iterations on top were measured to
    change nothing here). ``cand`` (J_max,) and ``x`` (B,) (bin mean frequencies) are centred on
    ``x_ref`` (Hz); ``w, s_in`` (B,) the bins' counts and within-bin scatter (Hz^2); ``sd_u`` the
    clusters' period spread (s). A component without bins keeps its candidate and the variance
    of ``sd_u`` in f.
    """
    jm = cand.size
    nb = x.size
    n = 0.0
    for b in range(nb):
        n += w[b]
    # prefix sums of count, first and second moments (with the within-bin scatter)
    P = np.zeros((3, nb + 1))
    for b in range(nb):
        P[0, b + 1] = P[0, b] + w[b]
        P[1, b + 1] = P[1, b] + w[b] * x[b]
        P[2, b + 1] = P[2, b] + (w[b] * x[b] * x[b] + s_in[b])
    n_c = jm * (jm + 1) // 2
    mu = np.empty(n_c)
    v = np.empty(n_c)
    pi = np.empty(n_c)
    c = 0
    for m in range(jm):
        m0 = np.sort(cand[: m + 1])
        lo = 0
        for k in range(m + 1):
            hi = nb if k == m else np.searchsorted(x, 0.5 * (m0[k + 1] + m0[k]))
            nk = P[0, hi] - P[0, lo]
            sx = P[1, hi] - P[1, lo]
            sxx = P[2, hi] - P[2, lo]
            safe = nk if nk > 0 else 1.0
            mk = sx / safe if nk > 0 else m0[k]
            v_default = ((m0[k] + x_ref) ** 2 * sd_u) ** 2  # sigma_f = f^2 sigma_u
            vk = sxx / safe - mk * mk if nk > 1 else v_default
            mu[c] = mk
            v[c] = max(vk, 0.01 * v_default) + reg_covar
            pi[c] = max(nk, 0.5) / n
            c += 1
            lo = hi
    return mu, v, pi


# --------------------------------------------------------------------------- identification


@dataclass(frozen=True)
class Identification:
    """One landmark identified in one window.

    ``freq_hz``: tracked frequency (Hz; a Kalman filter over the windows where the landmark was
    identified, this one included); ``std_hz``: spread of the members' frequencies (Hz);
    ``member``: (N,) bool over the window's transitions; ``n``: number of members;
    ``window_freq_hz``: this window's estimate (1 / median period of the members);
    ``cluster_mean_hz``: the (first) matched GMM component's mean (Hz); ``index``: (n,) the
    members' indices into the window's transitions, ascending (``np.flatnonzero(member)``), or
    ``None`` when not given.
    """

    landmark_id: int
    freq_hz: float
    std_hz: float
    member: np.ndarray
    n: int
    window_freq_hz: float = float("nan")
    cluster_mean_hz: float = float("nan")
    index: np.ndarray | None = None


@dataclass
class _Track:
    """Scalar Kalman filter on a landmark's (constant) frequency, Hz."""

    f: float = float("nan")
    P: float = float("inf")  # Hz^2
    rejects: int = 0  # consecutive window estimates outside the gate


class LandmarkIdentifier:
    """Window transitions -> identified landmarks (paper §III-B), with frequency tracking.

    ``frequencies_hz``, ``landmark_ids``: the rig's table, (L,) each, distinct. Per window:

    1. transitions with ``f < fd_hz`` are ignored (paper), and so are those outside the band
       ``[min F / (1 + band_rel), max F (1 + band_rel)]`` where no landmark can match: they could
       only be dropped after clustering and would take GMM components (mains flicker at
       100-150 Hz takes one to three);
    2. :func:`fit_gmm_bic` (``j_max``) on the transitions measured over at least
       ``cluster_min_periods`` periods (one precision for all, so that a landmark is one
       Gaussian: a mix of 1..K-period estimates is heavy-tailed and takes two components), warm
       started from the previous window's means when ``warm_start``; the other transitions are
       labelled by the fitted mixture;
    3. ``pixel_vote``: every transition of a pixel takes the pixel's majority label (a pixel
       watches one LED: this recovers the tails the GMM hands to a neighbouring component, which
       would bias both estimates inwards); members further than 5 component stds (scaled for
       fewer periods) from their component's mean are dropped;
    4. each cluster with at least ``min_transitions`` members and a spread under
       ``max_std_rel * F`` is matched to the nearest rig frequency ``F`` if within
       ``tol = min(max(tol_k * std / sqrt(n), tol_floor_rel * F), tol_gap * gap, tol_max_rel * F)``
       (``gap``: distance to the nearest other rig frequency); unmatched clusters (mains, hot
       pixels, clutter) are dropped; a cluster names at most one landmark (its nearest), and the
       clusters that name the same landmark are pooled (the GMM may split one LED in two);
       4b. ``split_merged``: a cluster that matched nothing but spans two or more unclaimed rig
       frequencies (mean +- ``split_sigmas`` std) is two LEDs the GMM merged -- close high
       frequencies whose transition spreads overlap (760 and 800 Hz with 30-40 us jitter: one
       component of mean 780 Hz, std 28 Hz, in a fifth of the windows on a simulated 450-800 Hz
       rig, both landmarks lost); their spots are apart in the image, so its pixels are cut into
       blobs (largest first, at most ``split_max_blobs``) and each blob is matched on its own
       estimate, as a cluster (:meth:`_split_merged`; that rig: 94.2 -> 98.5 % identified, 0
       wrong);
    5. ``spatial_refine``: the members are cut down to their largest blob
       (:func:`~frontend.centroids.largest_blob`: a landmark is one spot; a cluster that also
       took transitions elsewhere is cleaned) and the match is checked again;
    6. the window estimate, 1 / median period of the members measured over at least
       ``cluster_min_periods`` periods (all members if too few), feeds the landmark's frequency
       track, a scalar Kalman filter (constant frequency, ``Q = (track_q_rel F)^2`` per
       window, ``R = track_r_scale * max(std^2 / n, (track_r_floor_rel F)^2)``, innovation gate
       ``track_gate`` sigmas, restart after 3 consecutive gated-out windows); ``freq_hz`` is the
       filtered frequency.

    ``last_fit`` holds the last window's :class:`GmmFit` (or ``None``) and ``last_kept`` the
    indices of the in-band transitions.
    """

    def __init__(
        self,
        frequencies_hz,
        landmark_ids,
        *,
        fd_hz: float = 100.0,
        j_max: int = 10,
        band_rel: float = 0.15,
        warm_start: bool = True,
        pixel_vote: bool = True,
        cluster_min_periods: int = 3,
        min_transitions: int = 8,
        max_std_rel: float = 0.08,
        tol_k: float = 4.0,
        tol_floor_rel: float = 0.02,
        tol_gap: float = 0.5,
        tol_max_rel: float = 0.1,
        spatial_refine: bool = True,
        track_gate: float = 4.0,
        track_r_floor_rel: float = 2e-4,
        track_r_scale: float = 4.0,
        track_q_rel: float = 1e-5,
        split_merged: bool = True,
        split_sigmas: float = 2.0,
        split_max_blobs: int = 3,
    ):
        F = np.asarray(frequencies_hz, dtype=np.float64).ravel()
        ids = np.asarray(landmark_ids).ravel()
        if F.size == 0 or F.size != ids.size:
            raise ValueError(
                "LandmarkIdentifier: frequencies_hz and landmark_ids must be non-empty and of one length, "
                f"got {F.size} and {ids.size}"
            )
        if not (np.isfinite(fd_hz) and fd_hz > 0.0):
            raise ValueError(f"LandmarkIdentifier: fd_hz must be > 0 Hz, got {fd_hz!r}")
        if not np.all(np.isfinite(F)) or np.any(F <= fd_hz):
            raise ValueError(
                f"LandmarkIdentifier: frequencies must be finite and > fd_hz = {fd_hz} Hz, got {F}"
            )
        if np.unique(F).size != F.size or np.unique(ids).size != ids.size:
            raise ValueError("LandmarkIdentifier: landmark frequencies and ids must be distinct")
        if not (isinstance(j_max, (int, np.integer)) and 1 <= j_max <= 50):
            raise ValueError(f"LandmarkIdentifier: j_max must be an int in 1..50, got {j_max!r}")
        ok = min_transitions >= 2 and cluster_min_periods >= 1 and track_gate > 0
        if not (ok and 0.0 < tol_gap <= 0.5):
            raise ValueError(
                "LandmarkIdentifier: need min_transitions >= 2, cluster_min_periods >= 1, track_gate > 0, "
                "0 < tol_gap <= 0.5"
            )
        order = np.argsort(F)
        self.frequencies_hz = F[order]
        self.landmark_ids = ids[order].astype(np.int64)
        self.fd_hz = float(fd_hz)
        self.j_max = int(j_max)
        self.band_hz = (max(self.fd_hz, F.min() / (1.0 + band_rel)), F.max() * (1.0 + band_rel))
        self.warm_start = warm_start
        self.pixel_vote = pixel_vote
        self.cluster_min_periods = int(cluster_min_periods)
        self.min_transitions = int(min_transitions)
        self.max_std_rel = max_std_rel
        self.tol_k = tol_k
        self.tol_floor_rel = tol_floor_rel
        self.spatial_refine = spatial_refine
        self.track_gate = float(track_gate)
        self.track_r_floor_rel = track_r_floor_rel
        self.track_r_scale = track_r_scale
        self.track_q_rel = track_q_rel
        self.split_merged = bool(split_merged)
        self.split_sigmas = float(split_sigmas)
        self.split_max_blobs = int(split_max_blobs)
        gaps = np.full(F.size, np.inf)
        if F.size > 1:
            d = np.diff(self.frequencies_hz)
            gaps = np.minimum(np.concatenate([[np.inf], d]), np.concatenate([d, [np.inf]]))
        self._tol_cap = np.minimum(tol_gap * gaps, tol_max_rel * self.frequencies_hz)
        # the per-cluster matching runs on Python floats (numpy scalars cost ~5x per operation)
        self._F_list = self.frequencies_hz.tolist()
        self._tol_cap_list = self._tol_cap.tolist()
        self.reset()

    def reset(self) -> None:
        """Forget the warm start and every tracked frequency."""
        self._tracks: dict[int, _Track] = {}
        self._prev_means: np.ndarray | None = None
        self.last_fit: GmmFit | None = None
        self.last_kept = np.empty(0, dtype=np.intp)

    def tracked_frequency(self, landmark_id: int) -> float | None:
        """The tracked frequency of a landmark (Hz), ``None`` if never identified."""
        tr = self._tracks.get(int(landmark_id))
        return None if tr is None else tr.f

    def tracked_std(self, landmark_id: int) -> float:
        """Posterior standard deviation of a landmark's tracked frequency (Hz), ``inf`` if never identified."""
        tr = self._tracks.get(int(landmark_id))
        return float("inf") if tr is None else math.sqrt(tr.P)

    def _tol(self, kk: int, std: float, n: float) -> float:
        F = self._F_list[kk]
        tol = max(self.tol_k * std / math.sqrt(max(n, 1.0)), self.tol_floor_rel * F)
        return min(tol, self._tol_cap_list[kk])

    def __call__(self, transitions: np.ndarray) -> list[Identification]:
        """Identify the landmarks in one window's ``TRANSITION_DTYPE`` array; sorted by landmark id."""
        f_all = transitions["f"]
        n_all = f_all.shape[0]
        lo, hi = self.band_hz
        kept = np.flatnonzero((f_all >= self.fd_hz) & (f_all >= lo) & (f_all <= hi))
        self.last_kept = kept
        if kept.size < self.min_transitions:
            self.last_fit = None
            return []
        f = f_all[kept]
        if "periods" in transitions.dtype.names:
            kp = transitions["periods"][kept].astype(np.float64)
        else:
            kp = np.ones(kept.size)
        longp = kp >= self.cluster_min_periods
        if np.count_nonzero(longp) < self.min_transitions:
            longp[:] = True
        # f is finite and > 0 (in the band, above fd_hz > 0): fit_gmm_bic's check of f is skipped
        _check_j_max(self.j_max)
        f_fit = np.asarray(f[longp], dtype=np.float64)
        fit = _fit_gmm_bic(f_fit, self.j_max, self._prev_means if self.warm_start else None, **_FIT_DEFAULTS)
        self.last_fit = fit
        self._prev_means = fit.means
        # ---- labels (the mixture's for the short chains too), pixel vote, outlier cut, pooled statistics
        x_k = transitions["x"][kept]
        y_k = transitions["y"][kept]
        J = fit.n_components
        labels, cnt, f_win, std = _window_labels(
            f, kp, x_k, y_k, longp, fit.labels, fit.means, fit.stds, fit.weights,
            self.pixel_vote and J > 1, float(self.cluster_min_periods),
        )
        # ---- match clusters to rig frequencies
        near = np.argmin(np.abs(f_win[:, None] - self.frequencies_hz[None, :]), axis=1).tolist()
        cnt_l, f_win_l, std_l = cnt.tolist(), f_win.tolist(), std.tolist()
        groups: dict[int, list[int]] = {}
        for j in range(J):
            kk = near[j]
            F = self._F_list[kk]
            if (
                cnt_l[j] >= self.min_transitions
                and std_l[j] <= self.max_std_rel * F
                and abs(f_win_l[j] - F) <= self._tol(kk, std_l[j], cnt_l[j])
            ):
                groups.setdefault(kk, []).append(j)
        out = []
        gid = np.full(J + 1, -1)  # label -> matched rig index (the last slot serves label -1)
        for kk, js in groups.items():
            gid[js] = kk
        g_of = gid[labels]
        if self.split_merged:
            self._split_merged(groups, g_of, labels, cnt_l, f_win_l, std_l, x_k, y_k, kp, f)
        for kk in sorted(groups, key=lambda g: self.landmark_ids[g]):
            lid = int(self.landmark_ids[kk])
            F = float(self.frequencies_hz[kk])
            js = groups[kk]
            sel, f_j, std_j = _members(
                g_of, kk, x_k, y_k, kp, f, self.spatial_refine, float(self.cluster_min_periods), self.min_transitions
            )
            n_j = int(sel.size)
            if n_j < self.min_transitions:
                continue
            if abs(f_j - F) > self._tol(kk, std_j, n_j) or std_j > self.max_std_rel * F:
                continue
            index = kept[sel]  # ascending: kept and sel are
            member = np.zeros(n_all, dtype=bool)
            member[index] = True
            R = self.track_r_scale * max(std_j * std_j / n_j, (self.track_r_floor_rel * F) ** 2)
            f_track = self._track(lid, f_j, R, F)
            out.append(Identification(lid, f_track, std_j, member, n_j, f_j, float(fit.means[js[0]]), index))
        return out

    # ------------------------------------------------------------------ internals

    def _split_merged(self, groups, g_of, labels, cnt, f_win, std, x, y, kp, f) -> None:
        """Step 4b: a component that matched nothing but spans two or more free rig frequencies
        (mean +- ``split_sigmas`` std) is two LEDs the mixture merged (close frequencies, e.g.
        760 and 800 Hz, whose transition spreads overlap): their spots are apart in the image, so
        the component's pixels are cut into blobs (largest first, up to ``split_max_blobs``) and
        each blob with ``min_transitions`` is matched on its own estimate (1 / median period of
        its long chains) like a cluster. Fills ``groups`` (rig index -> [component]) and relabels
        ``g_of`` in place."""
        F_all = self.frequencies_hz
        for j in range(len(cnt)):
            if any(j in js for js in groups.values()) or cnt[j] < 2 * self.min_transitions or not math.isfinite(std[j]):
                continue
            half = self.split_sigmas * std[j]
            free = [kk for kk in np.flatnonzero(np.abs(F_all - f_win[j]) <= half).tolist() if kk not in groups]
            if len(free) < 2:
                continue
            rest = np.flatnonzero(labels == j)
            for _ in range(self.split_max_blobs):
                if rest.size < self.min_transitions:
                    break
                blob = rest[_largest_blob(x[rest].astype(np.int64), y[rest].astype(np.int64), 1)]
                rest = np.setdiff1d(rest, blob, assume_unique=True)
                if blob.size < self.min_transitions:
                    break
                # the blob's estimate and spread as a matched cluster's members get them (_members)
                one = np.full(labels.size, -1)
                one[blob] = 0
                _sel, f_b, std_b = _members(one, 0, x, y, kp, f, False, float(self.cluster_min_periods),
                                            self.min_transitions)
                kk = int(np.argmin(np.abs(F_all - f_b)))
                if kk in groups or kk not in free:
                    continue
                if std_b <= self.max_std_rel * self._F_list[kk] and abs(f_b - self._F_list[kk]) <= self._tol(kk, std_b, blob.size):
                    groups[kk] = [j]
                    g_of[blob] = kk

    def _track(self, lid: int, z: float, R: float, F: float) -> float:
        """Fuse a window estimate ``z`` (variance ``R``, Hz^2) into the landmark's frequency track."""
        tr = self._tracks.get(lid)
        if tr is None:
            tr = self._tracks[lid] = _Track(z, R)
            return tr.f
        P = tr.P + (self.track_q_rel * F) ** 2  # predict: P = P + Q (a stable LED drifts slowly)
        nu = z - tr.f
        S = P + R
        if nu * nu > self.track_gate**2 * S:
            tr.rejects += 1
            tr.P = P
            if tr.rejects < _TRACK_RESTART:
                return tr.f  # an implausible jump: keep the track
            tr.f, tr.P, tr.rejects = z, R, 0  # the track itself was wrong: restart it
            return tr.f
        K = P / S
        tr.f += K * nu  # f = f + K nu
        tr.P = (1.0 - K) * P  # P = (1 - K) P
        tr.rejects = 0
        return tr.f


@njit(cache=True, error_model="numpy")
def _window_labels(f, kp, x, y, longp, fit_labels, means, stds, weights, vote, min_periods):  # pragma: no cover
    """Steps 2-3 of :class:`LandmarkIdentifier` and the clusters' pooled statistics, compiled.

    ``f, kp, x, y``: (N,) frequencies (Hz), periods, pixel columns and rows of the in-band
    transitions; ``longp``: (N,) those the mixture was fitted on, ``fit_labels`` their labels;
    the others take the most probable component (:meth:`GmmFit.predict`). ``vote``: each
    transition takes its pixel's majority label (ties: the lower label); then members further
    than ``5 std * max(1, min_periods / k)`` from their component's mean get -1. Returns the
    (N,) labels and per component (J,) the count, the frequency (total periods / total time, Hz:
    unbiased in 1/f) and the period-weighted spread of f (Hz).
    """
    n = f.size
    J = means.size
    labels = np.empty(n, dtype=np.int64)
    var = stds * stds
    c = np.log(weights) - 0.5 * (_LOG_2PI + np.log(var))
    m = 0
    for i in range(n):
        if longp[i]:
            labels[i] = fit_labels[m]
            m += 1
        else:  # argmax of the log weighted densities, the first on ties (as np.argmax)
            best, zb = 0, -np.inf
            for j in range(J):
                d = f[i] - means[j]
                z = d * d * (-0.5 / var[j]) + c[j]
                if z > zb or (j == 0):
                    best, zb = j, z
            labels[i] = best
    if vote:
        key = (y.astype(np.int64) << 16) | x.astype(np.int64)
        order = np.argsort(key)
        votes = np.zeros(J, dtype=np.int64)
        a = 0
        while a < n:
            b = a
            while b < n and key[order[b]] == key[order[a]]:
                votes[labels[order[b]]] += 1
                b += 1
            win = np.argmax(votes)
            for i in range(a, b):
                labels[order[i]] = win
            votes[:] = 0
            a = b
    cnt = np.zeros(J)
    s_k = np.zeros(J)
    s_t = np.zeros(J)
    s_f = np.zeros(J)
    s_ff = np.zeros(J)
    for i in range(n):
        l = labels[i]
        widen = max(1.0, min_periods / kp[i])
        if abs(f[i] - means[l]) > 5.0 * stds[l] * widen:
            labels[i] = -1
            continue
        k = kp[i]
        cnt[l] += 1.0
        s_k[l] += k
        s_t[l] += k / f[i]
        s_f[l] += k * f[i]
        s_ff[l] += k * f[i] * f[i]
    f_win = np.empty(J)
    std = np.empty(J)
    for j in range(J):
        f_win[j] = s_k[j] / (s_t[j] if s_t[j] > 0 else np.inf)
        sk = max(s_k[j], 1e-300)
        std[j] = np.sqrt(max(s_ff[j] / sk - (s_f[j] / sk) ** 2, 0.0))
    return labels, cnt, f_win, std


@njit(cache=True)
def _members(g_of, kk, x, y, kp, f, refine, min_periods, min_transitions):  # pragma: no cover (compiled)
    """Steps 5-6 of :class:`LandmarkIdentifier` for rig index ``kk``: the indices of its members
    (``g_of == kk``; cut to their largest blob when ``refine``), the window estimate (1 / median
    period of the members with >= ``min_periods`` periods, all members if fewer than
    ``min_transitions``) and the period-weighted spread of f (Hz); NaN for both under
    ``min_transitions`` members.

    Short chains come from pixels the spot's edge is crossing: their brightness, hence latency,
    drifts and biases their periods (all members pooled: window errors of 2-3 Hz rms at 500-600
    Hz on the simulator's hover; this way 0.7-1.0 Hz).
    """
    sel = np.flatnonzero(g_of == kk)
    if refine and sel.size > 0:
        sel = sel[_largest_blob(x[sel].astype(np.int64), y[sel].astype(np.int64), 1)]
    n = sel.size
    if n < min_transitions:
        return sel, np.nan, np.nan
    n_long = 0
    for i in sel:
        n_long += kp[i] >= min_periods
    use_all = n_long < min_transitions
    per = np.empty(n if use_all else n_long)
    m = 0
    sk = skf = skff = 0.0
    for i in sel:
        if use_all or kp[i] >= min_periods:
            per[m] = 1.0 / f[i]
            m += 1
        sk += kp[i]
        skf += kp[i] * f[i]
        skff += kp[i] * (f[i] * f[i])
    per.sort()
    med = per[m // 2] if m % 2 else (per[m // 2 - 1] + per[m // 2]) / 2.0
    mf = skf / sk
    return sel, 1.0 / med, np.sqrt(max(skff / sk - mf * mf, 0.0))
