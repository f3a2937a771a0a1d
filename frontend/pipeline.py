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
from .roi import RoiGate, blob_moments
from .transitions import TRANSITION_DTYPE, TransitionDetector, catch_up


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

    ``roi_gating`` (default on) drops the events outside small boxes around the tracked and
    expected landmarks before the transition detector (:mod:`nvbm.frontend.roi`, which says how the
    boxes are made and when a window is full-frame): ``full_frame_every`` (one window in N is
    full-frame; ``full_frame_every_pose`` with a fresh back-end pose, whose boxes wait where every
    landmark of the map is or enters), ``roi_preroll_s`` (the dropped events a full-frame window replays first),
    ``roi_sigmas``, ``roi_margin_px``, ``roi_min_px``, ``roi_max_px`` (a track's box radius),
    ``roi_entry_px`` (the box of an entering or unconfirmed landmark), ``roi_entry_windows`` (an
    entering landmark's hold), ``roi_max_share`` (a scene whose boxes hold more than this share of a
    full-frame window's events is not gated: 1 gates every scene). Off, every event of every
    window goes through the detector (``nvbm run --no-roi``).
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
    roi_gating: bool = True
    full_frame_every: int = 10
    full_frame_every_pose: int = 50
    roi_preroll_s: float = 0.03
    roi_sigmas: float = 4.0
    roi_margin_px: float = 4.0
    roi_min_px: float = 6.0
    roi_max_px: float = 40.0
    roi_entry_px: float = 24.0
    roi_entry_windows: int = 3
    roi_max_share: float = 0.5

    def __post_init__(self) -> None:
        if not isinstance(self.roi_gating, bool):
            raise ValueError(f"FrontEndConfig.roi_gating must be a bool, got {self.roi_gating!r}")
        for name in ("full_frame_every", "full_frame_every_pose"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 10_000:
                raise ValueError(f"FrontEndConfig.{name} must be an integer in 1..10000 windows, got {v!r}")
        for name in ("roi_preroll_s", "roi_sigmas", "roi_margin_px"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"FrontEndConfig.{name} must be a finite number >= 0, got {v!r}")
        for name in ("roi_min_px", "roi_max_px", "roi_entry_px"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 < v <= 10_000):
                raise ValueError(f"FrontEndConfig.{name} must be in (0, 10000] px, got {v!r}")
        v = self.roi_entry_windows
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 100:
            raise ValueError(f"FrontEndConfig.roi_entry_windows must be an integer in 1..100, got {v!r}")
        v = self.roi_max_share
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
            raise ValueError(f"FrontEndConfig.roi_max_share must be a number in [0, 1], got {v!r}")
        if self.roi_min_px > self.roi_max_px:
            raise ValueError(f"FrontEndConfig.roi_min_px ({self.roi_min_px}) must not exceed roi_max_px "
                             f"({self.roi_max_px})")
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


POSE_MIN_TRACKS = 4  # the back end's PnP needs this many landmarks in one window (a pose: the gate's map boxes)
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
        # region-of-interest gating (frontend/roi.py): the events not yet through the detector, as
        # (events, contiguous times) pieces; the gated windows' pieces a full-frame window replays
        self._gate = RoiGate(cam.width, cam.height) if self.config.roi_gating else None
        self._raw: list[tuple[np.ndarray, np.ndarray]] = []
        self._raw_t_prev = -np.inf
        self._history: list[list[tuple[np.ndarray, np.ndarray]]] = []
        self._preroll_windows = int(math.ceil(self.config.roi_preroll_s / self.config.window_s - 1e-9))
        self._since_full = 0  # windows since the last full-frame one
        self._box_share = 0.0  # the share of the last full-frame window's events inside its boxes
        self._since_share = 1 << 30  # windows since that share was measured (the first: at once)
        self._reacquire = False  # a landmark predicted in view was not found: next window full-frame
        self._searched: set[int] = set()  # missing landmarks a full-frame pass has looked for since
        self._expected: set[int] = set()  # landmarks the current window's plan expects in view
        self._seen: dict[int, tuple[float, float, float]] = {}  # id -> (t, u, v raw px) last identified
        self._blob_half: dict[int, float] = {}  # id -> transition blob half-extent (px), last measured
        self._seen_run: dict[int, int] = {}  # id -> windows in a row it was identified in, up to the last
        self._last_t1 = -np.inf  # the end of the last window processed (not shed)
        self._shed_level = 0
        self._shed_phase = False
        self.roi_stats = {"events_in": 0, "events_kept": 0, "full_frame_windows": 0, "gated_windows": 0,
                          "shed_windows": 0, "reacquisitions": 0, "events_replayed": 0}

    def _use_rig(self, rig: Rig) -> None:
        """The camera, extrinsic and map the LTKF and the centroids use."""
        self.rig = rig
        self._cam_distorted = rig.camera.has_distortion  # one camera per calibration: decide the (un)distortion once
        self._R_CB = rig.camera_imu.R_CB
        self._t_CB = rig.camera_imu.t_CB
        self._t_BC = -self._R_CB.T @ self._t_CB  # camera centre in B
        self._lever_C = self._R_CB @ self._t_BC  # ... relative to B's origin, in C (= -t_CB)
        self._positions = {lm.id: lm.position for lm in rig.landmarks}
        self._map_ids = [lm.id for lm in rig.landmarks]
        self._map_X = np.array([lm.position for lm in rig.landmarks], dtype=np.float64).reshape(-1, 3)
        # tracks the gate needs without a pose: PnP's minimum (or every landmark of a smaller map)
        self._pose_min = min(POSE_MIN_TRACKS, len(self._map_ids))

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

    def set_shed_level(self, level: int) -> None:
        """How much to shed under overload (a live node that cannot keep up; offline: 0).

        0: normal. 1: no periodic full-frame passes; a window is full-frame only to re-acquire (nothing
        tracked, or a landmark predicted in view not found), otherwise only the events in the boxes
        are processed. 2: as 1, and every other window is dropped whole (no identification, centroids
        or LTKF correction; its box events still go through the detector, so the next window's pixels
        have their history; ``status["roi"]["shed_windows"]`` counts them). Without gating, 1 is 0.
        """
        if isinstance(level, bool) or not isinstance(level, (int, np.integer)) or not 0 <= int(level) <= 2:
            raise ValueError(f"FrontEnd.set_shed_level: level must be 0, 1 or 2, got {level!r}")
        self._shed_level = int(level)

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
        if self._gate is not None:  # detected window by window, once the window's boxes are known
            self._raw.append((events, np.ascontiguousarray(events["t"])))
        else:
            with self._profile("transitions"):
                tr = self.detector(events)
            self.roi_stats["events_in"] += int(events.shape[0])
            self.roi_stats["events_kept"] += int(events.shape[0])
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
        """The LTKF's mode and tracks, :attr:`stats`, and ``"roi"``: the gating's counters
        (``events_in``: events of the windows processed so far; ``events_kept``: those the detector
        saw; ``full_frame_windows``, ``gated_windows``, ``shed_windows``; ``reacquisitions``: the
        full-frame windows asked for by a missing landmark; ``events_replayed``: the dropped events
        full-frame windows replayed, see :mod:`nvbm.frontend.roi`)."""
        return {"ltkf_mode": self.ltkf.mode, "tracks": sorted(self.ltkf.tracks), **self.stats,
                "roi": dict(self.roi_stats), "shed_level": self._shed_level}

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

    # ------------------------------------------------------------------ region-of-interest gating

    def _take_raw(self, t1: float) -> list[tuple[np.ndarray, np.ndarray]]:
        """The buffered (events, times) pieces before ``t1`` (views, in time order)."""
        out = []
        while self._raw:
            ev, t = self._raw[0]
            k = int(np.searchsorted(t, t1, side="left"))
            if k == t.shape[0]:
                out.append((ev, t))
                del self._raw[0]
                continue
            if k:
                out.append((ev[:k], t[:k]))
                self._raw[0] = (ev[k:], t[k:])
            break
        return out

    def _roi_plan(self, t1: float) -> tuple[np.ndarray, bool]:
        """The boxes (K, 4) raw px of window ``[., t1)`` and whether the window is full-frame (its boxes
        then only measure the scene's share inside them); sets :attr:`_expected` (the landmarks
        predicted well inside the image). See :mod:`nvbm.frontend.roi`."""
        c = self.config
        cam = self.rig.camera
        W, H = cam.width, cam.height
        max_unseen = c.ltkf.max_unseen_s
        for i in [i for i, s in self._seen.items() if t1 - s[0] > max_unseen]:
            del self._seen[i]
        tracks = self.ltkf.tracks
        expected: set[int] = set()
        boxes: list[tuple[float, float, float, float]] = []
        t_f = self.ltkf.t_s
        pts, rad, halves, ids = [], [], [], []
        for i, tr in tracks.items():
            x0, x1 = tr.x.tolist()
            a0, a1 = tr.x_anchor.tolist()
            ta = tr.t_anchor_s
            e0, e1 = x0, x1
            if t_f is not None and ta is not None and t_f > ta and t1 > t_f:
                k = min((t1 - t_f) / (t_f - ta), 1.0)  # the motion since the anchor, carried on to t1
                e0, e1 = x0 + k * (x0 - a0), x1 + k * (x1 - a1)
            (p00, _), (_, p11) = tr.P.tolist()
            half = self._blob_half.get(i, c.roi_min_px)
            r = c.roi_sigmas * math.sqrt(max(p00, p11)) + half + c.roi_margin_px
            pts.append((a0, a1, x0, x1, e0, e1))
            rad.append(min(max(r, c.roi_min_px), c.roi_max_px))
            halves.append(half + c.roi_margin_px)
            ids.append(i)
        if pts and self._cam_distorted:
            d = distort_pixels(cam, np.array(pts, dtype=np.float64).reshape(-1, 2)).reshape(-1, 6)
            pts = [tuple(row) for row in d.tolist()]
        for (a0, a1, x0, x1, e0, e1), r, m, i in zip(pts, rad, halves, ids):
            boxes.append((min(a0, x0, e0) - r, min(a1, x1, e1) - r, max(a0, x0, e0) + r, max(a1, x1, e1) + r))
            # "predicted in view": the current prediction inside the image by the blob and the margin
            if m - 0.5 <= x0 <= W - 0.5 - m and m - 0.5 <= x1 <= H - 0.5 - m:
                expected.add(i)
        extra = boxes
        E = c.roi_entry_px
        m = c.roi_margin_px
        for i, (_t, u, v) in self._seen.items():  # identified lately, no track yet (entering, unconfirmed)
            if i not in tracks:
                extra.append((u - E, v - E, u + E, v + E))
                if m - 0.5 <= u <= W - 0.5 - m and m - 0.5 <= v <= H - 0.5 - m:
                    expected.add(i)  # last seen inside the image: not found in its box, it is searched for
        fb = self._fresh_feedback(t1)
        if fb is not None and self._map_X.shape[0]:
            # the rig's map through the back end's pose (extrapolated to t1 with its velocity)
            R_CL = self._R_CB @ fb.R_LB.T
            p_cam = fb.p_LB + fb.v_L * (t1 - fb.t_s) + fb.R_LB @ self._t_BC
            Xc = (self._map_X - p_cam) @ R_CL.T
            front = Xc[:, 2] > 0.05
            if front.any():
                z = np.where(front, Xc[:, 2], 1.0)
                uv = np.column_stack([cam.fx * Xc[:, 0] / z + cam.cx, cam.fy * Xc[:, 1] / z + cam.cy])
                if self._cam_distorted:
                    uv = distort_pixels(cam, uv)
                for k, i in enumerate(self._map_ids):
                    if not front[k] or i in tracks:
                        continue
                    u, v = float(uv[k, 0]), float(uv[k, 1])
                    if not (-E - 0.5 <= u <= W - 0.5 + E and -E - 0.5 <= v <= H - 0.5 + E):
                        continue
                    if i not in self._seen:
                        extra.append((u - E, v - E, u + E, v + E))
                    if m - 0.5 <= u <= W - 0.5 - m and m - 0.5 <= v <= H - 0.5 - m:
                        expected.add(i)
        self._expected = expected
        plan = np.array(boxes, dtype=np.float64).reshape(-1, 4)
        if fb is None and len(tracks) < self._pose_min:
            # no pose, and too few tracks to make one (PnP): nothing predicts where the other landmarks
            # are, so every window is full-frame until there is (module roi, "Full-frame windows")
            return plan, True
        if not tracks and not self._seen:
            return plan, True  # nothing tracked yet, or all lost: every window full-frame
        if self._reacquire:
            return plan, True
        every = c.full_frame_every if fb is None else c.full_frame_every_pose
        if self._shed_level == 0 and self._since_full + 1 >= every:
            return plan, True  # the periodic full-frame pass
        if self._shed_level == 0 and self._box_share > c.roi_max_share:
            return plan, True  # a sparse scene: the boxes hold most events, the gate would cost more than it drops
        return plan, False

    def _detect_window(self, t1: float, shed: bool) -> tuple[np.ndarray, bool]:
        """The window's transitions through the gate (or full-frame), and whether it was full-frame."""
        pieces = self._take_raw(t1)
        n_in = sum(p[0].shape[0] for p in pieces)
        self.roi_stats["events_in"] += n_in
        plan, full = self._roi_plan(t1)
        self._since_share += 1
        det = self.detector
        out = []
        if full and shed:  # nothing to gate with, and no time for a full frame: the next full-frame
            # window replays these events (its pre-roll) with the others it has to
            self._history.append(pieces)
            del self._history[: -max(self._preroll_windows, 1)]
            return np.empty(0, TRANSITION_DTYPE), False
        if full and self._reacquire and (self.ltkf.tracks or self._seen):
            self.roi_stats["reacquisitions"] += 1
        with self._profile("transitions"):
            if full:
                # the dropped events of the last gated windows: the pixels' history (a shed window with
                # no events leaves an empty entry)
                hist = [p for w in self._history for p in w]
                if hist:
                    ev = hist[0][0] if len(hist) == 1 else np.concatenate([p[0] for p in hist])
                    self.roi_stats["events_replayed"] += catch_up(det, ev)
                self._history.clear()
                # the share of the events inside the boxes: measured once in full_frame_every windows
                # (a sparse scene's windows are all full-frame; the boxes' painting is not free)
                measure = self._since_share >= self.config.full_frame_every and n_in > 0 and plan.shape[0] > 0
                if measure:
                    self._gate.set_boxes(plan)
                inside = 0
                for ev, t in pieces:
                    if ev.shape[0]:
                        if measure:
                            inside += self._gate.count(ev["x"], ev["y"])
                        out.append(det.detect(t, ev["x"], ev["y"], ev["p"]))  # (t: the piece's contiguous times)
                        self._raw_t_prev = float(t[-1])
                if measure:
                    self._box_share = inside / n_in
                    self._since_share = 0
                self.roi_stats["events_kept"] += n_in
            else:
                self._gate.set_boxes(plan)
                kept_n = 0
                for ev, t in pieces:
                    if not ev.shape[0]:
                        continue
                    kt, kx, ky, kp, ok = self._gate.filter(t, ev["x"], ev["y"], ev["p"], self._raw_t_prev)
                    if not ok:
                        det._check(t, ev["x"], ev["y"])  # raises, saying what is wrong
                        raise ValueError("FrontEnd: events must be time-ordered within and across batches "
                                         f"(a batch from {float(t[0])!r} s after {self._raw_t_prev!r} s)")
                    self._raw_t_prev = float(t[-1])
                    kept_n += kt.shape[0]
                    if kt.shape[0]:
                        out.append(det.detect(kt, kx, ky, kp))
                self.roi_stats["events_kept"] += kept_n
                if self._preroll_windows:
                    self._history.append(pieces)
                    del self._history[: -self._preroll_windows]
        tr = _cat(out, TRANSITION_DTYPE)
        self.stats["transitions"] += int(tr.shape[0])
        return tr, full

    def _after_window(self, found: set[int], full: bool) -> None:
        """Re-acquisition: a landmark expected in view and not found asks for one full-frame pass."""
        self._searched -= found
        missing = self._expected - found
        if full:
            self._since_full = 0
            self._reacquire = False
            self._searched |= missing
        else:
            self._since_full += 1
            if missing - self._searched:
                self._reacquire = True

    # ------------------------------------------------------------------ windows

    def _process_window(self, t0: float, t1: float) -> np.ndarray:
        self.stats["windows"] += 1
        shed = False
        if self._shed_level >= 2:
            self._shed_phase = not self._shed_phase
            shed = self._shed_phase
        if self._gate is not None:
            tr, full = self._detect_window(t1, shed)
        else:
            tr, full = self._take(t1), True
        if shed:
            self.roi_stats["shed_windows"] += 1
            return np.empty(0, NVBM_DTYPE)
        self.roi_stats["full_frame_windows" if full else "gated_windows"] += 1
        if tr.shape[0] == 0:
            if self._gate is not None:
                self._seen_run = {}
                self._last_t1 = t1
                self._after_window(set(), full)
            return np.empty(0, NVBM_DTYPE)
        with self._profile("clustering"):
            ids = self.identifier(tr)
        held: set[int] = set()
        if self._gate is not None:
            # a landmark without a track identified in a gated window (inside its entry box): the gate
            # took the clutter that keeps an ungated fit from seeing it yet, so it is found a window
            # or two earlier, while still entering, its entry bias largest (module docstring,
            # "Confirmation"); its NVBMs wait until it has been identified roi_entry_windows in a row
            # (part of the confirmation: off with it)
            self._note_seen(ids, tr, t0, t1)
            if not full and math.isfinite(self.config.confirm_freq_std_hz):
                held = {i.landmark_id for i in ids if i.landmark_id not in self.ltkf.tracks
                        and self._seen_run.get(i.landmark_id, 0) < self.config.roi_entry_windows}
            self._after_window({i.landmark_id for i in ids}, full)
        if ids and (held or math.isfinite(self.config.confirm_freq_std_hz)):
            n_all = len(ids)
            std_max = self.config.confirm_freq_std_hz
            ids = [i for i in ids if i.landmark_id not in held and self.identifier.tracked_std(i.landmark_id) <= std_max]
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


    def _note_seen(self, ids, tr: np.ndarray, t0: float, t1: float) -> None:
        """Each identified landmark's blob (centre, raw px, and half-extent) for the next boxes, and
        in how many windows in a row it has been identified."""
        run = {}
        for ident in ids:
            i = ident.landmark_id
            prev = self._seen.get(i)
            # in a row: in the previous processed window (a shed window in between does not count)
            run[i] = self._seen_run.get(i, 0) + 1 if prev is not None and prev[0] >= self._last_t1 - 1e-9 else 1
        self._seen_run = run
        self._last_t1 = t1
        if not ids:
            return
        x64, y64 = tr["x"].astype(np.int64), tr["y"].astype(np.int64)
        for ident in ids:
            idx = ident.index if ident.index is not None else np.flatnonzero(ident.member)
            if idx.size == 0:
                continue
            u, v, h = blob_moments(idx, x64, y64)
            self._seen[ident.landmark_id] = (t1, u, v)
            self._blob_half[ident.landmark_id] = h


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
