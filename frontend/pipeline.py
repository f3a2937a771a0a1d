"""``FrontEnd``: events and IMU in, NVBMs and LTKF tracks out (paper §III, §IV-A).

A pure object: no I/O, no clocks. Feed it, in time order (camera clock), event batches with
:meth:`FrontEnd.process_events` and IMU samples with :meth:`FrontEnd.process_imu` (IMU clock, as
recorded: the rig's ``time_offset_s`` is applied here). Each call returns what became final:

- NVBMs (``NVBM_DTYPE``), one per identified landmark per closed window of ``window_s`` (10 ms,
  = tau, so NVBMs come at 100 Hz); ``t`` is the window's end, ``u_px, v_px`` raw sensor pixels;
- tracks (``TRACK_DTYPE``), every live LTKF track at each IMU sample, undistorted pixels.

The blocks, in order: :mod:`~nvbm.frontend.transitions` (polarity transitions and their
frequencies), :mod:`~nvbm.frontend.identify` (landmarks per window, over the mixture fit of
:mod:`~nvbm.frontend.clustering`), :mod:`~nvbm.frontend.centroids` (the spot's centre),
:mod:`~nvbm.frontend.ltkf` (tracks), with the rotation of :mod:`~nvbm.frontend.gyro`.

A window ``[t0, t0 + window_s)`` is closed by the first IMU sample at or after its end (the caller
delivers events and IMU merged in time order, so nothing earlier can still arrive, and the gyro
then covers the whole window); if no IMU sample comes, events ``imu_wait_s`` past its end close it.

Time of a centroid, motion compensation. A window's centroid averages the spot over the window:
it locates the landmark near the mean time of its transitions, not at the window's end, and motor
vibration (tenths of a degree at 20-60 Hz, i.e. a pixel or more) smears it. With motion
compensation on (default) every transition is carried to the window's end along the pixel motion
predicted by the interaction matrix: ``d_k = L_s(c) [v_C (t_end - t_k); Theta(t_end) - Theta(t_k)]``
with ``Theta`` the integral of the gyro rate in C (:class:`~nvbm.frontend.gyro.GyroIntegral`), and
the centroid is the mean of the carried transitions, so that ``t`` and ``(u, v)`` of an NVBM agree.
``L_s`` is held at the centroid over the window (the spot moves a few pixels at most), so only the
means of ``t_end - t_k`` and of ``Theta(t_end) - Theta(t_k)`` over the blob are needed.

LTKF control. At each IMU sample the rate history (bias-corrected, in C) is rebuilt into
``Theta`` once and handed to the LTKF with the back end's velocity of the body origin in C, the
depths and the lever arm ``r_C = R_CB t_BC`` (camera centre relative to B, in C); the LTKF
re-predicts each track from its last correction with it (``frontend/ltkf.py``: the camera
centre's displacement is ``R_CL v_L dt + dTheta x r_C``, i.e. ``v_cam = v_B + R_LB (w_B x t_BC)``
integrated). The windows this sample closes are corrected with the same ``Theta``, which then
covers their ends. ``Theta`` is the gyro model of :mod:`~nvbm.frontend.gyro` (natural spline, an
AR-predicted continuation over the newest interval, a local spectral model near the gyro's
Nyquist frequency), configured by ``FrontEndConfig.gyro_*``.

Where a transition says the spot was. A transition at ``t`` exists where its pixel fired ON
runs at ``t`` and one period earlier, ``t - 1/f`` (with the OFF run between): one valid period
ending at ``t``. The chain's earlier periods (k <= 4) only refine ``f``; every pixel lit at both
edges has a transition at ``t``, whatever its k. So the transitions at an edge are the pixels lit
at both of its last two edges, the intersection of the spot at ``t`` and at ``t - 1/f``, whose
centroid is the mean of the two positions. The carry therefore uses, per transition, the mean of
``Theta`` at ``t`` and ``t - 1/f`` (:func:`_period_mean_theta`) and, for the velocity term,
``t_eff = t - 1/(2f)``: so dated, the centroids neither lead nor lag the simulator's pixel truth
(tests/frontend/test_pipeline.py); dated by the whole k-period chain they would lead it by up to
``1/f``.

Confirmation. A landmark's first windows after it enters the view are biased in frequency (its
pixels brighten, their latency shrinks, the periods come out short: a few Hz high on the first
window). A landmark's NVBMs are therefore emitted once its tracked frequency's posterior std is
<= ``confirm_freq_std_hz`` (1 Hz: one or two windows; ``stats["unconfirmed"]`` counts the withheld
ones). Tracks persist over occlusions, so a landmark coming back is not held again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np
from numba import njit

from nvbm.messages.camera import distort_pixels, undistort_pixels
from nvbm.messages.events import NVBM_DTYPE, TRACK_DTYPE
from nvbm.messages.feedback import BackendFeedback
from nvbm.messages.profiling import Profiler, no_profile
from nvbm.messages.rig import DEFAULT_FD_HZ, Rig

from .centroids import blob_centroid
from .clustering import MIXTURE_FITS
from .gyro import GyroIntegral
from .identify import LandmarkIdentifier
from .ltkf import Ltkf, LtkfConfig, pixel_motion
from .transitions import TRANSITION_DTYPE, TransitionDetector


@dataclass(frozen=True)
class FrontEndConfig:
    """:class:`FrontEnd` tuning; a checked field with a bad value raises ``ValueError`` naming it.

    ``clustering`` selects the mixture fit the landmark identifier runs on each window
    (:data:`~nvbm.frontend.clustering.MIXTURE_FITS`): ``"fast"`` (default), the binned EM of
    :func:`~nvbm.frontend.clustering.fit_gmm_bic`, well inside the 10 ms window; or ``"sklearn"``,
    the reference, scikit-learn's ``GaussianMixture`` fitted for J = 1..``j_max`` and the J of least
    BIC kept (:func:`~nvbm.frontend.clustering.fit_gmm_bic_sklearn`): orders of magnitude slower
    (``bench/clustering.py``), far from real time, so for checking the fast fit offline rather than
    for flight. Both identify the same landmarks (tests/frontend/test_identify.py).
    """

    tau_s: float = 1.0 / DEFAULT_FD_HZ  # max period considered (paper: 10 ms, f_d = 100 Hz)
    window_s: float = 0.01  # NVBM window (100 Hz)
    j_max: int = 10  # GMM components swept by BIC
    clustering: str = "fast"  # the mixture fit: "fast" or "sklearn" (the reference, slow; see above)
    motion_compensation: bool = True
    # A landmark's NVBMs start once its tracked frequency is known to this (Hz, posterior std):
    # see the module docstring ("Confirmation").
    confirm_freq_std_hz: float = 1.0
    imu_wait_s: float = 0.02  # close windows on events alone when the IMU is this late
    gyro_history_s: float = 0.15  # >= the LTKF's max_unseen_s: Theta covers every track's last correction
    # The LTKF's rotation between corrections: the rate's spline runs through this many samples
    # predicted by an AR(gyro_ar_order) predictor fitted to the last gyro_ar_fit samples (0: none);
    # see GyroIntegral.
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
        if not (isinstance(self.clustering, str) and self.clustering in MIXTURE_FITS):
            raise ValueError(f"FrontEndConfig.clustering must be one of {', '.join(map(repr, MIXTURE_FITS))}, "
                             f"got {self.clustering!r}")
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
            rig.frequencies_hz, rig.landmark_ids, fd_hz=1.0 / self.config.tau_s, j_max=self.config.j_max,
            clustering=self.config.clustering,
        )
        self.ltkf = Ltkf(cam, self.config.ltkf)
        self.calibration_version = 0  # the calibration in use (0: the rig file; see set_calibration)
        self._use_rig(rig)
        self._theta: GyroIntegral | None = None  # the LTKF's rate integral, rebuilt per sample
        self._carry_u: tuple | None = None  # (v_cam_C, depths) for the centroid carry (see _carry_to)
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

    def _use_rig(self, rig: Rig) -> None:
        """The camera, extrinsic and map the LTKF and the centroids use."""
        self.rig = rig
        self._cam_distorted = rig.camera.has_distortion  # one camera per calibration: decide the (un)distortion once
        self._R_CB = rig.camera_imu.R_CB
        self._t_CB = rig.camera_imu.t_CB
        self._t_BC = -self._R_CB.T @ self._t_CB  # camera centre in B
        self._lever_C = self._R_CB @ self._t_BC  # ... relative to B's origin, in C (= -t_CB)
        self._positions = {lm.id: lm.position for lm in rig.landmarks}

    def set_calibration(self, cal) -> bool:
        """Use calibration ``cal`` (:class:`~nvbm.messages.calibration.Calibration`, the back end's
        online estimate) if its version is newer than the one in use: the LTKF's undistortion and
        pinhole model switch to its camera (live tracks carried over, :meth:`Ltkf.set_camera`), the
        depths and lever arm to its extrinsic and map. The clock offset stays the rig file's (a
        shifted data clock would reorder the samples). Returns whether it was taken; the tracks
        and NVBMs made from then on carry ``calibration_version``."""
        if int(cal.version) <= self.calibration_version:
            return False
        rig = cal.apply(self.rig, with_sigmas=False)
        rig = replace(rig, camera_imu=replace(rig.camera_imu, time_offset_s=self.rig.camera_imu.time_offset_s))
        self.ltkf.set_camera(rig.camera)
        self._use_rig(rig)
        self.calibration_version = int(cal.version)
        return True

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

    def _gyro_integral(self, t_hist: np.ndarray, w_hist: np.ndarray) -> GyroIntegral:
        c = self.config
        return GyroIntegral(t_hist, w_hist, c.gyro_lookahead, c.gyro_ar_order, c.gyro_ar_fit,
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
    moments of :func:`~nvbm.frontend.centroids.blob_centroid` with ``find_blob=False`` (exact integer sums)."""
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


def _cat(parts: list[np.ndarray], dtype: np.dtype) -> np.ndarray:
    parts = [p for p in parts if p.shape[0]]
    if not parts:
        return np.empty(0, dtype)
    return parts[0] if len(parts) == 1 else np.concatenate(parts)
