"""Landmark identification and frequency tracks (paper §III-B): a window's transitions -> landmarks.

:class:`LandmarkIdentifier` (see its docstring for the steps). Transitions under ``fd_hz`` are
ignored, and so are those out of the band where a landmark could match; the mixture of
:mod:`nvbm.frontend.clustering` is fitted on the transitions measured over >= 3 periods; a
pixel-majority vote and the largest blob clean each cluster; a cluster is matched to the nearest
rig frequency within a tolerance from its spread, bounded by half the gap to the neighbouring rig
frequency; unmatched clusters (mains flicker, hot pixels, clutter) are dropped, one landmark is
reported at most once. The window estimate is 1 / median period of the members with >= 3 periods
(periods, not frequencies: the mean of ``f = 1/dt`` is biased up by ``var(dt) / T^2``), and
``freq_hz`` a per-landmark Kalman filter over windows (LED frequencies are stable). The tests hold
every window's frequency within the paper's 3.21 Hz with no landmark identified wrongly, on
synthetic scenes at 200-800 Hz with 30-40 us jitter, moving spots and LEDs 0.3 % off nominal
(tests/frontend/test_identify.py) and on the simulator's recordings (tests/test_run_e2e.py).

The per-window steps after the fit (labels of the short chains, pixel vote, outlier cut, pooled
statistics, the members' blob and median period) are compiled (numba), so that with the fast fit
a window's identification is well inside its 10 ms (``bench/clustering.py`` and
``bench/frontend.py`` print its time per window).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .centroids import _largest_blob
from .clustering import MIXTURE_FITS, GmmFit

_LOG_2PI = float(np.log(2.0 * np.pi))
_TRACK_RESTART = 3  # consecutive gated-out windows after which a frequency track restarts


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
    2. the mixture fit named by ``clustering`` (:data:`~nvbm.frontend.clustering.MIXTURE_FITS`:
       ``"fast"``, :func:`~nvbm.frontend.clustering.fit_gmm_bic`, or ``"sklearn"``, the slow
       reference) with ``j_max`` on the transitions measured over at least
       ``cluster_min_periods`` periods (one precision for all, so that a landmark is one
       Gaussian: a mix of 1..K-period estimates is heavy-tailed and takes two components), warm
       started from the previous window's means when ``warm_start`` (the fast fit only); the
       other transitions are labelled by the fitted mixture;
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
       frequencies whose transition spreads overlap (760 and 800 Hz with 30-40 us jitter can
       come out as one component of mean 780 Hz, and both landmarks would be lost); their spots
       are apart in the image, so its pixels are cut into blobs (largest first, at most
       ``split_max_blobs``) and each blob is matched on its own estimate, as a cluster
       (:meth:`_split_merged`);
    5. ``spatial_refine``: the members are cut down to their largest blob
       (:func:`~nvbm.frontend.centroids.largest_blob`: a landmark is one spot; a cluster that also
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
        clustering: str = "fast",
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
        if not (isinstance(clustering, str) and clustering in MIXTURE_FITS):
            raise ValueError(f"LandmarkIdentifier: clustering must be one of {', '.join(map(repr, MIXTURE_FITS))}, "
                             f"got {clustering!r}")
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
        self.clustering = clustering
        self._fit = MIXTURE_FITS[clustering]
        gaps = np.full(F.size, np.inf)
        if F.size > 1:
            d = np.diff(self.frequencies_hz)
            gaps = np.minimum(np.concatenate([[np.inf], d]), np.concatenate([d, [np.inf]]))
        self._tol_cap = np.minimum(tol_gap * gaps, tol_max_rel * self.frequencies_hz)
        # the per-cluster matching runs on Python floats (numpy scalars cost several times more per operation)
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
        # f is finite and > 0 (in the band, above fd_hz > 0) and j_max checked: the fit takes them as they are
        f_fit = np.asarray(f[longp], dtype=np.float64)
        fit = self._fit(f_fit, self.j_max, self._prev_means if self.warm_start else None)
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
    drifts and biases their periods, so the estimate leaves them out when there are enough long ones.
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
