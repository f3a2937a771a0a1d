"""The mixture fit: a 1-D GMM over a window's transition frequencies, J by BIC (paper §III-B, Alg. 1).

Each 10 ms window's transition frequencies ``F`` are modelled as a 1-D Gaussian mixture (paper
eq. 3) fitted by EM (eqs. 5-8) for J = 1..J_max; the J minimising the BIC is the number of
frequency clusters in view. :mod:`nvbm.frontend.identify` matches the clusters to the rig's
frequency table.

BIC. The paper's eqs. 9-10 are garbled: the "error covariance" ``1/N sum (f_n - mu_j)`` lacks
a square (and a responsibility weighting), and the parameter count ``alpha = 4`` does not grow
with J, so it cannot penalise extra components. The standard criterion is used instead,

    BIC(J) = -2 ln L(J) + k(J) ln N,   k(J) = 3J - 1   (J means, J variances, J-1 free weights),

with ``ln L`` the mixture log-likelihood of the N frequencies: what scikit-learn's
``GaussianMixture(covariance_type="full").bic`` computes.

Two fits, one result (:class:`GmmFit`), registered in :data:`MIXTURE_FITS` under the names
``FrontEndConfig.clustering`` takes:

- ``"sklearn"``, the reference (:func:`fit_gmm_bic_sklearn`): scikit-learn's ``GaussianMixture``
  for each J, k-means initialised. Its k-means initialisation and per-J Python overhead put it far
  over the 10 ms window budget (``bench/clustering.py`` prints both fits' latencies).
- ``"fast"``, the default (:func:`fit_gmm_bic`):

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

  The histogram peaks, the binning, the seeding and the hard initialisation, the EM, the exact
  BIC and the bin labels are compiled (numba).

Agreement of the two. On clean windows (each cluster Gaussian) they choose the same J_opt and
means (0.5 Hz) on all but a few windows, and where they differ the fast fit's BIC is not the worse;
with mains and isolated outliers the BIC optimum has degenerate one-point components, both fits
are local optima, and the fast one is not the worse and keeps every landmark's component
(tests/frontend/test_clustering.py). On the simulator's windows (heavy-tailed clusters: ``f = k /
span`` is not Gaussian) the BIC has many near-equal optima, through components on a few stray
transitions or a core-and-tail pair on one landmark, and which of them a fit reports depends on its
seeding: scikit-learn's own J_opt changes with its random seed, so "the same J_opt as
scikit-learn" there is a statement about seeding, not about the fit. The identifications do not
depend on it (tests/frontend/test_identify.py identifies with both); ``bench/frontend.py`` prints
the two fits' agreement on a simulated recording's windows.

One module over the usual size: the fast fit is one algorithm whose steps (peaks, bins, seeds,
initialisation, EM, exact BIC, labels) share its data layout (period bins; every model's components
in one flat, model-major array) and are read together; split, each part would need the others to
be understood.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from numba import njit

_LOG_2PI = float(np.log(2.0 * np.pi))
_SETTLE_BIC = 30.0  # BIC lead beyond which a still-improving model is settled (see fit_gmm_bic)
_EXP_ZERO = -750.0  # np.exp(x) == 0.0 exactly for x below this (float64 underflow at -745.13)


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
    (the best likelihood is kept). Slow (``bench/clustering.py``): the reference, for tests,
    benchmarks and ``FrontEndConfig(clustering="sklearn")``; on the simulator's windows its J_opt
    depends on ``seed`` (see the module docstring).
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
    order for the within-bin scatter). Input is not modified.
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
    moments, as scikit-learn starts from k-means labels. ``cand`` (J_max,) and ``x`` (B,) (bin mean frequencies) are centred on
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


# --------------------------------------------------------------------------- the fits by name


MixtureFit = Callable[[np.ndarray, int, "np.ndarray | None"], GmmFit]


def _fast_fit(f: np.ndarray, j_max: int, init: np.ndarray | None) -> GmmFit:
    """:func:`fit_gmm_bic` with its defaults on checked input (float64, finite, > 0 Hz; ``j_max`` valid)."""
    return _fit_gmm_bic(f, j_max, init, **_FIT_DEFAULTS)


def _sklearn_fit(f: np.ndarray, j_max: int, init: np.ndarray | None) -> GmmFit:
    """:func:`fit_gmm_bic_sklearn` (``seed`` 0, one k-means start per J); ``init`` is not used."""
    return fit_gmm_bic_sklearn(f, j_max)


MIXTURE_FITS: dict[str, MixtureFit] = {"fast": _fast_fit, "sklearn": _sklearn_fit}
"""The mixture fits by the name ``FrontEndConfig.clustering`` and ``LandmarkIdentifier(clustering=...)``
take: ``fit(f_hz, j_max, init) -> GmmFit`` on (N,) checked frequencies, ``init`` the warm-start means
(Hz) or ``None``."""
