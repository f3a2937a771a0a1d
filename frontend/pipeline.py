"""``FrontEnd``: events and IMU in, NVBMs and LTKF tracks out (paper §III, §IV-A).

A pure object: no I/O, no clocks. Feed it, in time order (camera clock), event batches with
:meth:`FrontEnd.process_events` and IMU samples with :meth:`FrontEnd.process_imu` (IMU clock, as
recorded: the rig's ``time_offset_s`` is applied here). Each call returns what became final:

- NVBMs (``NVBM_DTYPE``), one per identified landmark per closed window of ``window_s`` (10 ms,
  = tau, so NVBMs come at 100 Hz); ``t`` is the window's end, ``u_px, v_px`` raw sensor pixels;
- tracks (``TRACK_DTYPE``), every live LTKF track at each IMU sample, undistorted pixels.

A window ``[t0, t0 + window_s)`` is closed by the first IMU sample at or after its end (the caller
delivers events and IMU merged in time order, so nothing earlier can still arrive, and the gyro
then covers the whole window); if no IMU sample comes, events ``imu_wait_s`` past its end close it.

Time of a centroid, motion compensation. A window's centroid averages the spot over the window:
it locates the landmark near the mean time of its transitions, not at the window's end, and motor
vibration (tenths of a degree at 20-60 Hz, i.e. a pixel or more) smears it. With motion
compensation on (default) every transition is carried to the window's end along the pixel motion
predicted by the interaction matrix: ``d_k = L_s(c) [v_C (t_end - t_k); Theta(t_end) - Theta(t_k)]``
with ``Theta`` the integral of the gyro rate in C (:class:`_GyroIntegral`), and the centroid is the mean
of the carried transitions, so that ``t`` and ``(u, v)`` of an NVBM agree. ``L_s`` is held at the
centroid over the window (the spot moves a few pixels at most), so only the means of
``t_end - t_k`` and of ``Theta(t_end) - Theta(t_k)`` over the blob are needed.

LTKF control. At each IMU sample the rate history (bias-corrected, in C) is rebuilt into
``Theta`` once and handed to the LTKF with the back end's velocity of the body origin in C, the
depths and the lever arm ``r_C = R_CB t_BC`` (camera centre relative to B, in C); the LTKF
re-predicts each track from its last correction with it (``frontend/ltkf.py``: the camera
centre's displacement is ``R_CL v_L dt + dTheta x r_C``, i.e. ``v_cam = v_B + R_LB (w_B x t_BC)``
integrated). The windows this sample closes are corrected with the same ``Theta``, which then
covers their ends.

Where a transition says the spot was. A transition at ``t`` exists where its pixel fired ON
runs at ``t`` and one period earlier, ``t - 1/f`` (with the OFF run between): one valid period
ending at ``t``. The chain's earlier periods (k <= 4) only refine ``f``; every pixel lit at both
edges has a transition at ``t``, whatever its k. So the transitions at an edge are the pixels lit
at both of its last two edges, the intersection of the spot at ``t`` and at ``t - 1/f``, whose
centroid is the mean of the two positions. The carry therefore uses, per transition, the mean of
``Theta`` at ``t`` and ``t - 1/f`` (:func:`_period_mean_theta`, natural-spline
:class:`_SplineGyroIntegral`) and, for the velocity term, ``t_eff = t - 1/(2f)``. Measured on the
simulated scenarios (12 s) against the simulator's 1 kHz pixel truth, mean centroid error:
paper-square 0.463 px (``Theta(t - k/(2f))``, the intersection over all k periods, Catmull-Rom
rate) -> 0.384 px (mean over all k + 1 edges) -> 0.128 px (this); paper-square without vibration
0.257 -> 0.115 px (the k-period dating made its centroids lead the truth by ~1/f, 6 ms at
200 Hz); paper-hover 0.39 -> 0.120, mars-far 0.41 -> 0.126 px. The TDKF's mean position error
follows: 1.12 -> 0.70 mm on paper-square, 4.15 -> 0.89 mm without vibration.

The LTKF's tracks, predicted between corrections at the IMU rate, and the centroids' carry use
the rotation reconstructed from 200 Hz gyro samples of 20-60 Hz vibration. The rate's spline runs
through two samples predicted by a linear (AR) predictor of the recent rate, so that the newest
interval, where a track is output after each correction, is interpolated rather than left to the
spline's free end; and over the newest intervals, where the rate's local spectral model (the
predictor's oscillating poles, least squares) reproduces the samples, ``Theta`` is that model's
integral (:class:`_SplineGyroIntegral`, ``FrontEndConfig.gyro_lookahead``, ``gyro_model_span``).
Mean track error on paper-square 0.143 -> 0.096 px against centroids of 0.125 px (calm platform
0.101 vs 0.115 px, unchanged); with the wobble at 60-95 Hz, near the gyro's Nyquist frequency,
tracks 1.21 -> 0.093 px and centroids 0.369 -> 0.138 px.

Confirmation. A landmark's first windows after it enters the view are biased in frequency (its
pixels brighten, their latency shrinks, the periods come out short: +2.6 to +4.3 Hz on the
first window of the simulator's entering landmarks, 21-45 transitions). A landmark's NVBMs are
therefore emitted once its tracked frequency's posterior std is <= ``confirm_freq_std_hz``
(1 Hz: one or two windows; ``stats["unconfirmed"]`` counts the withheld ones). Tracks persist
over occlusions, so a landmark coming back is not held again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numba import njit

from nvbm.messages.camera import distort_pixels, undistort_pixels
from nvbm.messages.events import NVBM_DTYPE, TRACK_DTYPE
from nvbm.messages.feedback import BackendFeedback
from nvbm.messages.profiling import Profiler, no_profile
from nvbm.messages.rig import DEFAULT_FD_HZ, Rig

from .centroids import blob_centroid
from .clustering import LandmarkIdentifier
from .ltkf import Ltkf, LtkfConfig, pixel_motion
from .transitions import TRANSITION_DTYPE, TransitionDetector


@dataclass(frozen=True)
class FrontEndConfig:
    tau_s: float = 1.0 / DEFAULT_FD_HZ  # max period considered (paper: 10 ms, f_d = 100 Hz)
    window_s: float = 0.01  # NVBM window (100 Hz)
    j_max: int = 10  # GMM components swept by BIC
    motion_compensation: bool = True
    # A landmark's NVBMs start once its tracked frequency is known to this (Hz, posterior std):
    # see the module docstring ("Confirmation").
    confirm_freq_std_hz: float = 1.0
    imu_wait_s: float = 0.02  # close windows on events alone when the IMU is this late
    gyro_history_s: float = 0.15  # >= the LTKF's max_unseen_s: Theta covers every track's last correction
    # The LTKF's rotation between corrections: the rate's spline runs through this many samples
    # predicted by an AR(gyro_ar_order) predictor fitted to the last gyro_ar_fit samples (0: none);
    # see _SplineGyroIntegral.
    gyro_lookahead: int = 2
    gyro_ar_order: int = 4
    gyro_ar_fit: int = 12
    # ... and over the newest gyro_model_span intervals, where the rate's local spectral model (the
    # predictor's oscillating poles, fitted to the same samples) reproduces them to gyro_model_tol
    # of their spread, Theta is that model's integral (0: never).
    gyro_model_span: int = 3
    gyro_model_tol: float = 0.1
    ltkf: LtkfConfig = field(default_factory=LtkfConfig)

    def __post_init__(self) -> None:
        if not (0 < self.window_s <= 1.0):
            raise ValueError(f"FrontEndConfig.window_s must be in (0, 1] s, got {self.window_s}")
        if not (0 < self.tau_s <= 1.0):
            raise ValueError(f"FrontEndConfig.tau_s must be in (0, 1] s, got {self.tau_s}")
        if not (1 <= self.j_max <= 20):
            raise ValueError(f"FrontEndConfig.j_max must be in 1..20, got {self.j_max}")
        for name, lo, hi in (("gyro_lookahead", 0, 8), ("gyro_ar_order", 1, 8), ("gyro_ar_fit", 2, 200)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ValueError(f"FrontEndConfig.{name} must be an integer in {lo}..{hi}, got {v!r}")
        if self.gyro_ar_fit <= self.gyro_ar_order:
            raise ValueError(f"FrontEndConfig.gyro_ar_fit ({self.gyro_ar_fit}) must exceed gyro_ar_order "
                             f"({self.gyro_ar_order}): a least-squares fit needs more rows than unknowns")


class FrontEndOutput(NamedTuple):
    nvbms: np.ndarray  # NVBM_DTYPE
    tracks: np.ndarray  # TRACK_DTYPE


_ZERO3 = np.zeros(3)  # read only by convention: never handed out to be modified
_ZERO3.flags.writeable = False


class FrontEnd:
    """Events + IMU -> NVBMs + LTKF tracks; see the module docstring for the contract."""

    def __init__(self, rig: Rig, config: FrontEndConfig | None = None, *, profiler: Profiler | None = None):
        self.rig = rig
        self.config = config or FrontEndConfig()
        self._profile = profiler or no_profile
        cam = rig.camera
        self.detector = TransitionDetector(cam.width, cam.height, tau_s=self.config.tau_s)
        self.identifier = LandmarkIdentifier(
            rig.frequencies_hz, rig.landmark_ids, fd_hz=1.0 / self.config.tau_s, j_max=self.config.j_max
        )
        self.ltkf = Ltkf(cam, self.config.ltkf)
        self._cam_distorted = cam.has_distortion  # the camera is frozen: decide the (un)distortion once
        self._R_CB = rig.camera_imu.R_CB
        self._t_CB = rig.camera_imu.t_CB
        self._t_BC = -self._R_CB.T @ self._t_CB  # camera centre in B
        self._lever_C = self._R_CB @ self._t_BC  # ... relative to B's origin, in C (= -t_CB)
        self._theta: _SplineGyroIntegral | None = None  # the LTKF's rate integral, rebuilt per sample
        self._carry_u: tuple | None = None  # (v_cam_C, depths) for the centroid carry (see _carry_to)
        self._positions = {lm.id: lm.position for lm in rig.landmarks}
        self._pending: list[np.ndarray] = []
        self._window_start: float | None = None
        self._feedback: BackendFeedback | None = None
        self._gyro_t: list[float] = []
        self._gyro_w: list[np.ndarray] = []  # bias-corrected rate in C
        self._imu_seen = False
        self.last_fit = None  # the last window's GMM fit (for plots)
        self.last_window_freqs: np.ndarray | None = None  # ... and its transition frequencies
        self.stats = {"windows": 0, "windows_with_nvbm": 0, "nvbms": 0, "unconfirmed": 0, "transitions": 0, "events": 0,
                      "imu": 0, "gyro_only_imu": 0}

    # ------------------------------------------------------------------ inputs

    def set_estimate(self, feedback: BackendFeedback | None) -> None:
        """Hand the back end's latest estimate to the LTKF (``None`` forgets it)."""
        self._feedback = feedback

    def process_events(self, events: np.ndarray, *, close_windows: bool = True) -> FrontEndOutput:
        """Feed a time-ordered ``EVENT_DTYPE`` batch (camera clock).

        ``close_windows=False`` only buffers (an offline runner that feeds events ahead of the
        IMU and lets the IMU samples close the windows, in order).
        """
        if events.shape[0] == 0:
            return FrontEndOutput(np.empty(0, NVBM_DTYPE), np.empty(0, TRACK_DTYPE))
        self.stats["events"] += int(events.shape[0])
        if self._window_start is None:
            w = self.config.window_s
            self._window_start = float(np.floor(events["t"][0] / w) * w)
        with self._profile("transitions"):
            tr = self.detector(events)
        if tr.shape[0]:
            self._pending.append(tr)
            self.stats["transitions"] += int(tr.shape[0])
        if not close_windows:
            return FrontEndOutput(np.empty(0, NVBM_DTYPE), np.empty(0, TRACK_DTYPE))
        t_close = float(events["t"][-1])
        if self._imu_seen:
            t_close -= self.config.imu_wait_s
        nv = self._close_windows(t_close)
        return FrontEndOutput(nv, np.empty(0, TRACK_DTYPE))

    def process_imu(self, imu: np.ndarray) -> FrontEndOutput:
        """Feed ``IMU_DTYPE`` samples (IMU clock); returns NVBMs closed by them and one track set per sample."""
        nvbms, tracks = [], []
        offset = self.rig.camera_imu.time_offset_s
        imu = np.atleast_1d(imu)
        t_all = (imu["t"].astype(np.float64) + offset).tolist()
        g_all = np.empty((imu.shape[0], 3))
        g_all[:, 0], g_all[:, 1], g_all[:, 2] = imu["gx"], imu["gy"], imu["gz"]
        finite = np.isfinite(g_all).all(axis=1).tolist()
        for t_cam, gyro_B, ok in zip(t_all, g_all, finite):
            if not ok or (self._gyro_t and t_cam <= self._gyro_t[-1]):
                continue  # a bad or repeated sample is skipped, never propagated
            self._imu_seen = True
            w_C = self._R_CB @ (gyro_B - self._gyro_bias())
            self._gyro_t.append(t_cam)
            self._gyro_w.append(w_C)
            while self._gyro_t[0] < t_cam - self.config.gyro_history_s:
                del self._gyro_t[0], self._gyro_w[0]
            with self._profile("ltkf_predict"):
                self._theta = self._gyro_integral(np.asarray(self._gyro_t), np.asarray(self._gyro_w))
                self._carry_u = self._cam_velocity()  # the previous sample's, as the carry was measured with
                self._set_control(t_cam, w_C)
            nvbms.append(self._close_windows(t_cam))  # corrections at the window ends, with this Theta
            with self._profile("ltkf_predict"):
                self.ltkf.predict_to(t_cam)
                self.ltkf.prune()
            self.stats["imu"] += 1
            if self.ltkf.mode != "full":
                self.stats["gyro_only_imu"] += 1
            tracks.append(self._track_rows(t_cam))
        return FrontEndOutput(_cat(nvbms, NVBM_DTYPE), _cat(tracks, TRACK_DTYPE))

    def flush(self, t_end_s: float | None = None) -> FrontEndOutput:
        """Close the windows that end by ``t_end_s`` (default: all complete ones seen so far)."""
        t = t_end_s if t_end_s is not None else (self.ltkf.t_s or -np.inf)
        return FrontEndOutput(self._close_windows(t), np.empty(0, TRACK_DTYPE))

    # ------------------------------------------------------------------ internals

    @property
    def status(self) -> dict:
        return {"ltkf_mode": self.ltkf.mode, "tracks": sorted(self.ltkf.tracks), **self.stats}

    def _fresh_feedback(self, t_cam: float) -> BackendFeedback | None:
        fb = self._feedback
        if fb is not None and abs(t_cam - fb.t_s) <= self.config.ltkf.stale_s:
            return fb
        return None

    def _gyro_bias(self) -> np.ndarray:
        fb = self._feedback
        if fb is not None and fb.gyro_bias_B is not None:
            return fb.gyro_bias_B  # the bias drifts slowly: an old estimate is still the best one
        return _ZERO3

    def _set_control(self, t_cam: float, w_C: np.ndarray) -> None:
        fb = self._fresh_feedback(t_cam)
        if fb is None:
            self.ltkf.set_control(w_C, theta=self._theta)
            return
        # camera centre velocity in L: v_B + R_LB (w_B x t_BC); in C: R_CL v_B + w_C x r_C, the
        # rotation's share integrated by the LTKF from Theta
        R_CL = self._R_CB @ fb.R_LB.T
        v_C = R_CL @ fb.v_L
        p_cam_L = fb.p_LB + fb.R_LB @ self._t_BC
        depths = {i: float(R_CL[2] @ (X - p_cam_L)) for i, X in self._positions.items()}
        self.ltkf.set_control(w_C, v_C, depths, theta=self._theta, lever_C=self._lever_C)

    def _cam_velocity(self) -> tuple[np.ndarray | None, dict[int, float] | None]:
        """The held control's camera-centre velocity in C (m/s, lever arm with the held rate) and depths."""
        w_C, v_C, depths = self.ltkf.control
        if v_C is None:
            return None, None
        return v_C + np.cross(w_C, self._lever_C), depths

    def _carry_to(
        self, uv_und: np.ndarray, landmark_id: int, t_end: float, dt_mean: float, dtheta: np.ndarray
    ) -> np.ndarray:
        """Mean pixel displacement (2,) that carries a blob's transitions to the window's end (module doc).

        ``dt_mean``: mean of ``t_end - t_k`` over the blob (s); ``dtheta``: (3,) mean of
        ``Theta(t_end) - Theta(t_k)`` over the blob (rad).
        """
        v_C, depths = self._carry_u if self._carry_u is not None else (None, None)
        fresh = self._fresh_feedback(t_end)
        dth = dtheta.tolist()
        if fresh is not None and v_C is not None and depths is not None and depths.get(landmark_id, 0.0) > 0.05:
            vt = (v_C * dt_mean).tolist()
            return np.array(pixel_motion(self.rig.camera, uv_und, depths[landmark_id], vt, dth))
        return np.array(pixel_motion(self.rig.camera, uv_und, None, None, dth))

    def _track_rows(self, t_cam: float) -> np.ndarray:
        tracks = self.ltkf.tracks
        if not tracks:
            return np.empty(0, TRACK_DTYPE)
        rows = []
        for i in sorted(tracks):
            tr = tracks[i]
            x0, x1 = tr.x.tolist()
            (p00, _p01), (_p10, p11) = tr.P.tolist()
            rows.append((t_cam, i, x0, x1, 0.5 * (p00 + p11)))
        return np.array(rows, dtype=TRACK_DTYPE)

    def _close_windows(self, t_now: float) -> np.ndarray:
        if self._window_start is None:
            return np.empty(0, NVBM_DTYPE)
        w = self.config.window_s
        rows = []
        # tolerate float rounding of window edges (1 ns)
        while self._window_start + w <= t_now + 1e-9:
            t0, t1 = self._window_start, self._window_start + w
            self._window_start = t1
            rows.append(self._process_window(t0, t1))
        return _cat(rows, NVBM_DTYPE)

    def _take(self, t1: float) -> np.ndarray:
        if not self._pending:
            return np.empty(0, TRANSITION_DTYPE)
        buf = self._pending[0] if len(self._pending) == 1 else np.concatenate(self._pending)
        k = int(np.searchsorted(buf["t"], t1, side="left"))
        head, tail = buf[:k], buf[k:]
        self._pending = [tail] if tail.shape[0] else []
        return head

    def _gyro_integral(self, t_hist: np.ndarray, w_hist: np.ndarray) -> "_SplineGyroIntegral":
        c = self.config
        return _SplineGyroIntegral(t_hist, w_hist, c.gyro_lookahead, c.gyro_ar_order, c.gyro_ar_fit,
                                   c.gyro_model_span, c.gyro_model_tol)

    def _process_window(self, t0: float, t1: float) -> np.ndarray:
        self.stats["windows"] += 1
        tr = self._take(t1)
        if tr.shape[0] == 0:
            return np.empty(0, NVBM_DTYPE)
        with self._profile("clustering"):
            ids = self.identifier(tr)
        if ids and math.isfinite(self.config.confirm_freq_std_hz):
            n_all = len(ids)
            ids = [i for i in ids if self.identifier.tracked_std(i.landmark_id) <= self.config.confirm_freq_std_hz]
            self.stats["unconfirmed"] += n_all - len(ids)
        self.last_fit = getattr(self.identifier, "last_fit", None)
        self.last_window_freqs = tr["f"]
        if not ids:
            return np.empty(0, NVBM_DTYPE)
        cam = self.rig.camera
        # the identifier's members are already their largest blob when it refines spatially
        find_blob = not self.identifier.spatial_refine
        theta = None
        if self.config.motion_compensation and self._gyro_t:
            # Where a transition's pixel says the spot was: lit at t and at t - 1/f, so transition
            # pixels are the intersection of the spot at those two edges (module docstring).
            t_eff = tr["t"] - 0.5 / tr["f"]
            # Theta at every transition of the window and at its end, once for all landmarks
            sp = self._theta  # rebuilt at every accepted IMU sample, from the history as it is now
            if not (sp is not None and sp.t.size == len(self._gyro_t) and sp.t[0] == self._gyro_t[0]
                    and sp.t[-1] == self._gyro_t[-1]):
                sp = self._gyro_integral(np.asarray(self._gyro_t), np.asarray(self._gyro_w))
            theta = _period_mean_theta(sp, tr, t1)
        out = []
        x_all, y_all = tr["x"], tr["y"]
        distorted = self._cam_distorted
        window_s = self.config.window_s
        if not find_blob:  # the members are one blob: its moments only (blob_centroid's, exact int sums)
            x64, y64 = x_all.astype(np.int64), y_all.astype(np.int64)
        for ident in ids:
            idx = ident.index if ident.index is not None else np.flatnonzero(ident.member)
            if idx.size == 0:
                continue
            with self._profile("centroids"):
                if find_blob:
                    c = blob_centroid(x_all[idx], y_all[idx], cam.width, cam.height, find_blob=True)
                    u, v, _n = c
                else:
                    u, v = _weighted_mean_xy(idx, x64, y64)
            uv_raw = np.array([[u, v]])
            uv_und = undistort_pixels(cam, uv_raw)[0] if distorted else uv_raw[0]
            if theta is not None:
                dt_mean, dtheta = _carry_means(idx, t1, t_eff, theta)
                uv_und = uv_und + self._carry_to(uv_und, ident.landmark_id, t1, dt_mean, dtheta)
                uv_raw = distort_pixels(cam, uv_und[None]) if distorted else uv_und[None]
            with self._profile("ltkf_update"):
                self.ltkf.update(ident.landmark_id, uv_und, t1)
            out.append((t1, window_s, ident.landmark_id, ident.freq_hz,
                        float(uv_raw[0, 0]), float(uv_raw[0, 1]), int(idx.size)))
        if out:
            self.stats["windows_with_nvbm"] += 1
            self.stats["nvbms"] += len(out)
        return np.array(out, dtype=NVBM_DTYPE)


def _period_mean_theta(integral, tr: np.ndarray, t_end: float) -> np.ndarray:
    """(N + 1, 3): per transition the mean of ``Theta`` at its two ON edges ``t`` and ``t - 1/f``
    (the edges every transition's pixel was lit at, module docstring) and, last, ``Theta(t_end)``."""
    n = tr.shape[0]
    th = integral(np.concatenate([tr["t"], tr["t"] - 1.0 / tr["f"], [t_end]]))
    return np.vstack([0.5 * (th[:n] + th[n : 2 * n]), th[-1:]])


@njit(cache=True)
def _weighted_mean_xy(idx: np.ndarray, x: np.ndarray, y: np.ndarray):  # pragma: no cover (compiled)
    """Mean ``(u, v)`` (px) of the (n >= 1,) points ``idx`` of int64 ``x, y`` (N,): the count-weighted
    moments of :func:`~frontend.centroids.blob_centroid` with ``find_blob=False`` (exact integer sums)."""
    sx = np.int64(0)
    sy = np.int64(0)
    for i in idx:
        sx += x[i]
        sy += y[i]
    n = idx.size
    return float(sx) / n, float(sy) / n


@njit(cache=True)
def _carry_means(idx: np.ndarray, t_end: float, t_eff: np.ndarray, theta: np.ndarray):  # pragma: no cover
    """Over a blob's transitions ``idx`` (n,): the mean of ``t_end - t_eff`` (s) and (3,) the mean
    of ``Theta(t_end) - Theta(t_eff)`` (rad); ``t_eff`` (N,) the window's effective transition
    times, ``theta`` (N + 1, 3) ``Theta`` at them and, last, at ``t_end``."""
    n = idx.size
    st = 0.0
    sth = np.zeros(3)
    for i in idx:
        st += t_eff[i]
        for c in range(3):
            sth[c] += theta[i, c]
    last = theta.shape[0] - 1
    dth = np.empty(3)
    for c in range(3):
        dth[c] = theta[last, c] - sth[c] / n
    return t_end - st / n, dth


class _SplineGyroIntegral:
    """Integral ``Theta(t)`` of the gyro rate in C over the recent history (rad), ``Theta(t_0) = 0``.

    The natural cubic spline through the rate samples (the smoothest interpolant: least
    integrated squared second derivative, zero curvature at both ends), integrated in closed
    form. Motor vibration at 20-60 Hz is sampled only 3-10 times a period at 200 Hz: a
    piecewise-linear rate under-estimates its excursions (the trapezoid's gain on a 60 Hz
    sine over 5 ms is ~0.7), and the newest step, which has no sample after it, is where a
    causal interpolant errs most. Measured on the simulated paper-square (seed 5, noise-free
    samples, rotation since a window end, in px at fx = 772.5): 3.2 ms later 0.33 px (linear),
    0.25 px (Catmull-Rom with a one-sided end slope, or not-a-knot spline), 0.21 px (natural
    spline); 8.2 ms later 0.54 / 0.21 / 0.19 px. Outside the knots the rate is held (zero order).

    Predicted continuation (``lookahead`` > 0, what the LTKF's tracks are carried with): the newest
    interval's shape is set by the spline's free end. With ``lookahead`` further knots, the rates
    at the next sample times predicted by a linear predictor fitted to the last ``ar_fit`` samples
    (per axis, AR(``ar_order``) with a constant, least squares: :func:`_ar_predict`), the newest
    interval is interpolated instead, and past the newest sample the rate follows the prediction.
    The predictor is the textbook one for a rate made of a few sinusoids on a drift (an AR(2)
    carries a sinusoid exactly, a trend adds order), and it is not used when it does not predict
    the history itself (one-step residual RMS not below half that of holding the last sample:
    a calm or noise-dominated rate), when the sampling is irregular, or with too few samples --
    the plain natural spline then, as before. Measured (12 s simulated runs, mean LTKF track error
    against the 1 kHz pixel truth, without -> with the prediction, centroids in brackets):
    paper-square 0.143 -> 0.096 px (0.128), paper-hover 0.111 -> 0.065 (0.114), mars-far
    0.140 -> 0.094 (0.126), no vibration 0.101 -> 0.101 (0.115). Order 2 and 4 did the same; 3
    predicted knots 0.001-0.03 px better than 2, 1 knot 0.006 px worse. The centroids' carry
    (:func:`_period_mean_theta`) made alone with it changed nothing or cost 0.002 px.

    Local spectral model (``model_span`` > 0): a cubic between samples cannot follow a wobble near
    the gyro's Nyquist frequency (the simulator's wobble drawn at 60-95 Hz instead of 20-60 Hz:
    tracks 1.21 px, 0.74 with the prediction, against centroids of 0.37 px; a rotation known
    exactly gives 0.23 px). So, per axis, the rate over its last ``ar_fit + 1`` samples is also
    fitted as ``a + b tau + sum_j (c_j cos om_j tau + d_j sin om_j tau)`` by least squares, the
    frequencies ``om_j`` being those of the oscillating poles of an AR(``ar_order``) predictor
    fitted to the same samples (:func:`_mode_fit`; the poles by :func:`_monic_roots`): a few
    sinusoids on a drift, sampled above twice their frequency, are band limited and the model
    represents them between the samples too. Where it reproduces the samples (residual RMS below
    ``model_tol`` = 10 % of their spread; and regular sampling), ``Theta`` over the newest
    ``model_span`` intervals and one interval beyond the newest sample (its rate held after that,
    over an IMU gap) is its integral, joined to the spline's
    at the start of that span (:func:`_mode_eval`); elsewhere, and on an axis it does not fit (a
    calm or noise-dominated rate: 39 of 10,722 axis fits accepted on the vibration-free run), the
    spline. Measured (12 s runs; centroid / track mean error, px, prediction alone -> with the
    model): paper-square 0.128 / 0.096 -> 0.125 / 0.096, wobble at 60-95 Hz 0.369 / 0.740 -> 0.138 /
    0.093, paper-hover 0.114 / 0.065 -> 0.111 / 0.066, mars-far 0.126 / 0.094 -> 0.122 / 0.093, no
    vibration 0.115 / 0.101 unchanged. Spans of 3 and 6 intervals did the same, 1 interval
    (tracks 0.68 px at 60-95 Hz) not. Cost: the front end ~9 % slower than with the plain spline.

    ``t_hist`` (n,) increasing sample times (s), ``w_hist`` (n, 3) rates (rad/s). Built once per
    IMU sample: construction and evaluation are compiled (:func:`_gyro_build`,
    :func:`_spline_eval`, :func:`_mode_eval`). ``predicted``: the number of predicted knots;
    ``modelled`` (3,): the axes the spectral model carries.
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


@njit(cache=True)
def _gyro_build(t, w, lookahead: int, order: int, n_fit: int, span: int, tol: float):  # pragma: no cover
    """:class:`_SplineGyroIntegral`'s construction, compiled (see there)."""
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
    (Weierstrass) iteration: for the few roots of a low-order predictor it is ~10x cheaper than
    ``np.roots``' companion eigenvalues, to the same 1e-12 (tests). Iterations stop when no root
    moves by more than 1e-13 relative to the roots' scale (at most 500)."""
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


class _GyroIntegral:
    """Integral ``Theta(t)`` of the gyro rate in C over the recent history (rad).

    A cubic Hermite (Catmull-Rom) interpolant of the rate samples, integrated in closed form:
    motor vibration at 20-60 Hz is sampled only 3-10 times per period at 200 Hz, and a
    piecewise-linear rate under-estimates its excursions (measured on the simulated paper
    scenarios: mean centroid error 1.10 px without compensation, 0.56 px with a linear rate,
    0.47 px with a cubic one). Outside the samples the rate is held (zero order).

    ``t_hist`` (n,) increasing sample times (s), ``w_hist`` (n, 3) rates (rad/s); compiled
    (:func:`_hermite_integral`).
    """

    def __init__(self, t_hist: np.ndarray, w_hist: np.ndarray):
        self.t = np.ascontiguousarray(t_hist, dtype=np.float64)
        self.w = np.ascontiguousarray(w_hist, dtype=np.float64)

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """(M, 3) ``Theta`` at (M,) times ``t`` (s), ``Theta(t_hist[0]) = 0``."""
        return _hermite_integral(self.t, self.w, np.ascontiguousarray(t, dtype=np.float64))


@njit(cache=True)
def _hermite_integral(th: np.ndarray, w: np.ndarray, t: np.ndarray):  # pragma: no cover (compiled)
    """(K, 3) :class:`_GyroIntegral` at (K,) times ``t``: slopes from central differences
    (one-sided at the ends), the Hermite basis integrated from each sample, held end rates outside."""
    n = th.size
    out = np.empty((t.size, 3))
    if n < 2:
        for k in range(t.size):
            for c in range(3):
                out[k, c] = (t[k] - th[0]) * w[0, c]
        return out
    m = np.empty((n, 3))
    cum = np.zeros((n, 3))
    for c in range(3):
        m[0, c] = (w[1, c] - w[0, c]) / (th[1] - th[0])
        m[n - 1, c] = (w[n - 1, c] - w[n - 2, c]) / (th[n - 1] - th[n - 2])
    for i in range(1, n - 1):
        for c in range(3):
            m[i, c] = (w[i + 1, c] - w[i - 1, c]) / (th[i + 1] - th[i - 1])
    for i in range(n - 1):
        h = th[i + 1] - th[i]
        for c in range(3):
            cum[i + 1, c] = cum[i, c] + (0.5 * h * (w[i, c] + w[i + 1, c]) + h * h / 12.0 * (m[i, c] - m[i + 1, c]))
    for k in range(t.size):
        tk = t[k]
        tc = min(max(tk, th[0]), th[n - 1])
        i = min(max(np.searchsorted(th, tc, side="right") - 1, 0), n - 2)
        h = th[i + 1] - th[i]
        s = (tc - th[i]) / h
        s2 = s * s
        s3 = s2 * s
        s4 = s3 * s
        H00 = s - s3 + 0.5 * s4  # integrals of the Hermite basis from 0 to s
        H10 = 0.5 * s2 - 2.0 / 3.0 * s3 + 0.25 * s4
        H01 = s3 - 0.5 * s4
        H11 = -s3 / 3.0 + 0.25 * s4
        for c in range(3):
            out[k, c] = cum[i, c] + h * (H00 * w[i, c] + H10 * h * m[i, c] + H01 * w[i + 1, c] + H11 * h * m[i + 1, c])
            if tk < th[0]:
                out[k, c] += (tk - tc) * w[0, c]
            elif tk > th[n - 1]:
                out[k, c] += (tk - tc) * w[n - 1, c]
    return out


def _cat(parts: list[np.ndarray], dtype: np.dtype) -> np.ndarray:
    parts = [p for p in parts if p.shape[0]]
    if not parts:
        return np.empty(0, dtype)
    return parts[0] if len(parts) == 1 else np.concatenate(parts)
