"""GTSAM factor-graph smoother: the alternative to the paper's TDKF (DESIGN.md block 8).

States per keyframe ``k`` (one keyframe per NVBM window by default, 100 Hz):
``X(k)`` = ``T_LB`` (Pose3), ``V(k)`` = velocity of B in L (m/s), ``B(k)`` = IMU bias
(accelerometer m/s², gyro rad/s). Landmark variables ``L(id)`` (Point3, metres in L) are held by
``PriorFactorPoint3`` with the rig's ``position_sigma_m`` (DESIGN: tight priors, not
``NonlinearEquality``, which makes Cholesky fail); each ``landmark_memory_s`` segment of time has
its own (see :class:`SmootherConfig`: what the projections teach them is bounded in time).

Factors:

* IMU between consecutive keyframes: preintegrated ``CombinedImuFactor`` (``imu_factor=
  "combined"``, the default) or ``ImuFactor`` + ``BetweenFactorConstantBias`` (``"imu+between"``).
  The preintegration params (gravity ``[0, 0, -g]`` in L, the rig's noise densities and bias
  random walks) are built once.
* ``GenericProjectionFactorCal3_S2`` of every landmark centroid of the NVBM (undistorted pinhole
  pixels), camera-IMU extrinsic as ``body_P_sensor = T_BC``, isotropic ``sigma_px`` under a robust
  m-estimator (Cauchy by default, or Huber) applied to the whitened 2-D residual norm.

Two forms:

* :class:`FixedLagSmoother` -- real time: GTSAM ``IncrementalFixedLagSmoother`` (iSAM2) with
  ``lag_s``. Every new key is stamped; the current landmark keys are *re-stamped at every update*
  so that they are never marginalised while in use (DESIGN: otherwise the next projection factor
  refers to a marginalised key and the update fails); those of a finished landmark-memory segment
  are no longer used and leave the window with the keyframes that observed them. Keyframe keys are stamped on a 0.1 s grid so that old
  keyframes are marginalised in blocks (``marginalise_every_s``). The first ``warmup_keyframes``
  are solved by Levenberg-Marquardt and then handed to iSAM2 (see :class:`_Warmup`). A GTSAM
  failure re-seeds a fresh smoother from the last estimate and its marginal covariances
  (``stats["reseeds"]``); if even that fails the smoother re-initialises from PnP
  (``stats["resets"]``). Cost per update is bounded: no Python work grows with history.
* :class:`BatchSmoother` -- offline: the same factors over the whole recording, Levenberg-Marquardt
  initialised from PnP per keyframe (DESIGN: not from dead reckoning) or from a caller's trajectory.

IMU integration: sample values are linearly interpolated between samples and each segment
integrated with its midpoint value; past the newest sample the value is held (also across an IMU
dropout). The keyframe at ``t_k`` therefore splits the IMU interval exactly at ``t_k``. IMU samples
that arrive before the NVBM they precede (the normal live case, since an NVBM is published after
its window) are kept in a small buffer and integrated into the right interval.

Measured on this machine (``bench/smoother.py``, 10 min at 100 Hz keyframes, 1 s lag, per-keyframe
covariance, load average ~1 on 2 cores):

* ``"combined"``: keyframe update mean 1.13 ms, p50 0.89, p99 6.7, max 22 ms, flat over the 10
  minutes, 0 re-seeds; ``"imu+between"``: mean 1.51, p99 8.4 ms, the same accuracy (position RMS
  1.5-3.2 mm per minute). DESIGN warns that the combined factor at 100 Hz "can raise indeterminant
  linear system": here both forms fail the same way, and only at start-up (a loose velocity prior
  against a 10 ms IMU factor, iSAM2 Cholesky), which the LM warm-up removes -- so the cheaper
  combined factor is the default.
* Marginalising one keyframe per update cost 4.0 ms mean (combined) / 6.0 ms (imu+between);
  marginalising in 0.1 s blocks 1.1 / 1.5 ms, at the same accuracy and a p99 no worse.
* ``IncrementalFixedLagSmoother.marginalCovariance`` builds ``Marginals`` on the whole window
  (~1.6 ms); the iSAM2 Bayes-tree marginal (``getISAM2().marginalCovariance``) is used instead.
* (Figures above: an earlier session's host.) The marginalisation of a block is deferred to
  :meth:`FixedLagSmoother.maintain` and, the Bayes tree being kept in time order, costs next to
  nothing: on this session's host keyframe update p50 1.4 ms, p99 2.1-2.2 ms, the deferred part
  p99 1.1-1.2 ms (see ``SmootherConfig.defer_marginalisation``).

Times are the camera clock (the caller adds ``rig.camera_imu.time_offset_s`` to IMU times).
``update_ms`` is the measured wall time of the call (``time.perf_counter``), reported for the
benchmark and the live comparison; it never changes the estimate.
"""

from __future__ import annotations

import bisect
import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, L, V, X

from nvbm.messages.errors import NvbmError
from nvbm.messages.rig import Rig

from .geometry import quat_xyzw_from_R
from .pnp import PnpSolver

__all__ = ["SmootherConfig", "SmootherEstimate", "FixedLagSmoother", "BatchSmoother", "SmootherError"]

ROBUST_KERNELS = ("huber", "cauchy", "none")
IMU_FACTORS = ("imu+between", "combined")

#: Slack on ``keyframe_min_dt_s`` so that NVBM windows exactly 10 ms apart are never skipped.
_KEYFRAME_DT_SLACK_S = 1e-4
#: Exceptions GTSAM raises from a failed update (IndeterminantLinearSystemException,
#: CheiralityException, marginalisation of a missing key, ValuesKeyDoesNotExist ...).
_GTSAM_ERRORS = (RuntimeError, ValueError, IndexError, KeyError)


class SmootherError(NvbmError):
    """The smoother cannot produce an estimate (e.g. a batch with no keyframe PnP can initialise)."""


@dataclass(frozen=True)
class SmootherConfig:
    """Parameters of both smoother forms.

    Attributes:
        lag_s: fixed-lag window, seconds.
        marginalise_every_s: keyframes leave the window in blocks of this length (0: one at
            every update), so the lag is between ``lag_s`` and ``lag_s + marginalise_every_s``.
        keyframe_min_dt_s: an NVBM closer than this to the last keyframe is skipped (0.01 s: a
            keyframe at every 10 ms NVBM window).
        sigma_px: standard deviation of one centroid coordinate, pixels. 0.7, several times the
            centroids' white spread (~0.1 px per coordinate against the simulator's pixel
            truth): their errors are correlated from window to window (motor-vibration residue,
            slowly varying pixel quantisation on a calm platform, a weak geometry while few
            landmarks are in view), so 100 windows a second carry far less independent
            information than white noise would, and a smoother that believes them lets its
            biases swing. Chosen with ``imu_noise_scale`` and ``landmark_memory_s`` on the
            simulated paper-square (seeds 0 and 2), paper-hover, mars-far and a vibration-free
            paper-square: of 0.5 / 0.7 px x ``imu_noise_scale`` 5 / 10 x memory 0.5 / 1 s, the
            two settings (0.5 px / 10 and 0.7 px / 10, at 1 s) whose fixed-lag mean and max
            position error were below the TDKF's on all five; 0.7 px had the larger margins.
        robust: m-estimator on the projection residuals: "cauchy" (default), "huber" or "none".
            Measured (tests/backend/test_smoother.py, 0.2 s of one centroid 50 px off, 5 seeds):
            no kernel is dragged 200-400 mm, Huber (k = 2.5) ~20 mm (5-7 mm at sigma_px 0.5),
            Cauchy not measurably; the inlier accuracy is the same (2.60 vs 2.62 mm RMS over 30 s,
            measured at sigma_px 0.5).
        robust_k: kernel width in whitened units (times ``sigma_px`` in pixels). The kernel acts
            on the norm of the 2-D whitened residual (GTSAM's block reweighting), whose inlier
            95 % quantile is 2.45.
        imu_factor: "combined" (CombinedImuFactor, default) or "imu+between" (ImuFactor +
            BetweenFactorConstantBias): same estimates, the combined factor is ~25 % cheaper
            (measured, see the module docstring).
        imu_noise_scale: multiplies the rig's accelerometer and gyro noise densities in the
            preintegration: what the samples really carry beyond the datasheet. 10: motor
            vibration at 20-60 Hz is sampled 3-10 times a period at 200 Hz, and the
            preintegration's piecewise interpolation of it errs by ~3e-4 rad per 10 ms keyframe
            interval (0.1-0.2 px of carried rotation, frontend/pipeline.py), an order of
            magnitude above the datasheet gyro noise over that interval.
        bias_rw_scale: multiplies the rig's bias random walks in the bias between-factor (and in
            the combined factor), to absorb unmodelled drift and keep the system well conditioned.
        integration_sigma: preintegration integration noise (continuous, m/s²/sqrt(Hz)).
        prior_sigma_bias_acc, prior_sigma_bias_gyro: prior on the first bias (m/s², rad/s) -- the
            bias is initialised at zero.
        init_sigma_rot_rad, init_sigma_pos_m, init_sigma_vel_mps: prior on the first pose
            (PnP) and velocity (initialised at zero).
        min_landmarks_init: landmarks needed for the PnP initialisation (>= 4).
        relinearize_threshold, relinearize_skip: iSAM2 relinearisation settings.
        extra_iterations: additional iSAM2 iterations (empty updates) per keyframe.
        warmup_keyframes: the first keyframes (at most ``lag_s / 2`` of them) are solved by
            Levenberg-Marquardt on the whole short graph, which is then handed to iSAM2 (see
            :class:`_Warmup`).
        compute_covariance: compute the marginal pose covariance at every keyframe.
        cov_refresh_keyframes: velocity/bias marginals (used only to re-seed after a failure)
            are refreshed every this many keyframes.
        landmark_memory_s: how long a set of landmark variables keeps learning (0: for ever).
            Landmarks are variables held by their surveyed positions (``position_sigma_m``); the
            projections also inform them, and 100 windows a second of centroids whose errors are
            correlated over seconds (a weak 4-landmark geometry at take-off biases depth by
            ~2 mm for 3 s, in PnP and the TDKF too) teach them a map that is confidently wrong
            and then biases every later pose (measured: a -1 mm depth bias for the rest of a
            paper-square run, while the TDKF, which keeps the survey, recovers). So the learning
            is bounded: time is cut into segments of ``landmark_memory_s`` and each segment has
            its own landmark variables, from the survey priors, in both forms. In the fixed-lag
            form the current segment's variables are re-stamped at every update (never
            marginalised while in use); a finished segment's leave the window with the keyframes
            that saw them (``stats["landmark_segments"]``). Measured on simulated 12 s runs
            (fixed-lag keyframe estimates, mean / max position error per axis, mm; memory
            for ever -> 0.5 s; the TDKF in brackets): paper-square 0.83 / 2.09 -> 0.46 / 1.90
            (0.70 / 2.56), its seed 2 0.74 / 2.53 -> 0.55 / 2.20 (0.62 / 2.78), paper-hover
            0.44 / 2.76 -> 0.43 / 2.31 (0.52 / 3.63), mars-far 1.49 / 4.65 -> 1.37 / 5.01
            (1.47 / 7.20), 4 s of take-off 1.13 / 2.06 -> 0.82 / 1.99 (0.93 / 2.04). 0.25 s was
            as good, 1 s worse at take-off.
        defer_marginalisation: a keyframe's update leaves the marginalisation of old keyframes to
            :meth:`FixedLagSmoother.maintain` (run after the estimate is used, or at the next
            NVBM): for the update the lag is one block longer, so its estimate is out before the
            block leaves. Same estimates (tests). maintain() also keeps the Bayes tree in time
            order (``FixedLagSmoother._order_recent``), so that the block that leaves is a set of
            leaves and costs next to nothing. Measured (bench/smoother.py, 3 minutes, this
            session's host, after the first minute): the deferred part p99 13 -> 1.1-1.2 ms, max
            14.5-28 -> 1.3-1.5 ms; keyframe update p50 1.4 ms, p99 2.1-2.2 ms (2.7-3.2 before);
            the keyframe update plus it within the 10 ms between windows 99.98 %.
        max_keyframe_gap_s: longer than this without a keyframe (no NVBM arrived), the
            fixed-lag smoother re-initialises from PnP instead of bridging the gap with the IMU.
        batch_max_iterations, batch_relative_tol: Levenberg-Marquardt stopping rule (batch).
        batch_covariance: compute per-keyframe pose marginals after the batch solve (costly on
            long recordings).
    """

    lag_s: float = 1.0
    marginalise_every_s: float = 0.1
    keyframe_min_dt_s: float = 0.01
    sigma_px: float = 0.7
    robust: str = "cauchy"
    robust_k: float = 2.5
    imu_factor: str = "combined"
    bias_rw_scale: float = 30.0
    imu_noise_scale: float = 10.0
    integration_sigma: float = 1e-4
    prior_sigma_bias_acc: float = 0.1
    prior_sigma_bias_gyro: float = 0.01
    init_sigma_rot_rad: float = 0.1
    init_sigma_pos_m: float = 0.2
    init_sigma_vel_mps: float = 1.0
    min_landmarks_init: int = 4
    relinearize_threshold: float = 0.01
    relinearize_skip: int = 1
    extra_iterations: int = 0
    warmup_keyframes: int = 20
    compute_covariance: bool = True
    cov_refresh_keyframes: int = 10
    max_keyframe_gap_s: float = 5.0
    landmark_memory_s: float = 0.5
    defer_marginalisation: bool = True
    batch_max_iterations: int = 50
    batch_relative_tol: float = 1e-6
    batch_covariance: bool = False

    def __post_init__(self) -> None:
        positive = (
            "lag_s", "sigma_px", "robust_k", "bias_rw_scale", "imu_noise_scale", "integration_sigma",
            "prior_sigma_bias_acc", "prior_sigma_bias_gyro", "init_sigma_rot_rad",
            "init_sigma_pos_m", "init_sigma_vel_mps", "relinearize_threshold",
            "max_keyframe_gap_s", "batch_relative_tol",
        )
        for name in positive:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"SmootherConfig.{name}: expected a finite number > 0, got {v!r}")
        for name in ("keyframe_min_dt_s", "marginalise_every_s", "landmark_memory_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"SmootherConfig.{name}: expected a finite number >= 0, got {v!r}")
        for name in ("compute_covariance", "batch_covariance", "defer_marginalisation"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"SmootherConfig.{name}: expected True or False, got {getattr(self, name)!r}")
        if self.robust not in ROBUST_KERNELS:
            raise ValueError(f"SmootherConfig.robust: expected one of {ROBUST_KERNELS}, got {self.robust!r}")
        if self.imu_factor not in IMU_FACTORS:
            raise ValueError(f"SmootherConfig.imu_factor: expected one of {IMU_FACTORS}, got {self.imu_factor!r}")
        for name, lo in (
            ("min_landmarks_init", 4), ("relinearize_skip", 1), ("extra_iterations", 0), ("warmup_keyframes", 1),
            ("cov_refresh_keyframes", 1), ("batch_max_iterations", 1),
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"SmootherConfig.{name}: expected an integer >= {lo}, got {v!r}")
        if self.lag_s < 5 * self.keyframe_min_dt_s:
            raise ValueError(
                f"SmootherConfig.lag_s: expected at least 5 keyframe intervals "
                f"({5 * self.keyframe_min_dt_s} s), got {self.lag_s}"
            )


@dataclass
class SmootherEstimate:
    """One estimate of the UAV state.

    Attributes:
        t_s: time, camera clock, seconds.
        R_LB: (3, 3) orientation of B in L.
        p_LB: (3,) position of the IMU origin in L, metres.
        v_L: (3,) velocity of B in L, m/s.
        bias_acc: (3,) accelerometer bias, m/s² (in B).
        bias_gyro: (3,) gyro bias, rad/s (in B).
        cov_pose: (6, 6) covariance of ``[δθ_L, δp_L]`` (rad, m): left rotation perturbation in L
            (``R = exp([δθ]x) R̂``) and position in L -- the convention of ``backend.pnp`` -- or
            ``None`` (IMU-rate predictions, or covariance disabled).
        update_ms: wall time spent in the call that produced it, milliseconds.
        keyframe: True for a smoother keyframe, False for an IMU-rate prediction.
    """

    t_s: float
    R_LB: np.ndarray
    p_LB: np.ndarray
    v_L: np.ndarray
    bias_acc: np.ndarray
    bias_gyro: np.ndarray
    cov_pose: np.ndarray | None
    update_ms: float
    keyframe: bool

    @property
    def q_xyzw(self) -> np.ndarray:
        """(4,) orientation as a unit quaternion, scalar last (TUM order)."""
        return quat_xyzw_from_R(self.R_LB)


# ---------------------------------------------------------------------------------------------
# Shared pieces: input checks, IMU integration, factor construction


def _check_imu(t_s, accel_B, gyro_B) -> tuple[float, np.ndarray, np.ndarray] | None:
    """Shapes are a ValueError (a caller bug); non-finite values give ``None`` (bad data)."""
    a = np.asarray(accel_B, dtype=np.float64).reshape(-1)
    w = np.asarray(gyro_B, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or w.shape != (3,):
        raise ValueError(
            f"add_imu: accel_B and gyro_B must have shape (3,), got {np.shape(accel_B)} and {np.shape(gyro_B)}"
        )
    t = float(t_s)
    if not (math.isfinite(t) and np.all(np.isfinite(a)) and np.all(np.isfinite(w))):
        return None
    return t, a, w


def _check_nvbm(t_s, landmark_ids, uv_undist) -> tuple[float, np.ndarray, np.ndarray]:
    ids = np.asarray(landmark_ids)
    uv = np.asarray(uv_undist)
    if ids.ndim != 1 or not (np.issubdtype(ids.dtype, np.integer) or ids.size == 0):
        raise ValueError(f"add_nvbm: landmark_ids must be a 1-D integer array, got {ids.dtype} {ids.shape}")
    if uv.shape != (ids.shape[0], 2) or not (np.issubdtype(uv.dtype, np.number) or uv.size == 0):
        raise ValueError(f"add_nvbm: uv_undist must be ({ids.shape[0]}, 2) numbers, got {uv.dtype} {uv.shape}")
    return float(t_s), ids.astype(np.int64), uv.astype(np.float64)


def _named_insert() -> bool:
    """Whether this GTSAM's ``Values.insert`` takes its overloads' argument names (``pose3=``, ``constant_bias=``)."""
    try:
        v = gtsam.Values()
        v.insert(j=0, pose3=gtsam.Pose3())
        v.insert(j=1, constant_bias=gtsam.imuBias.ConstantBias())
        return True
    except TypeError:
        return False


_NAMED_INSERT = _named_insert()


def _insert_state(values: gtsam.Values, k: int, pose: gtsam.Pose3, v, bias: gtsam.imuBias.ConstantBias) -> None:
    """Insert keyframe ``k``'s ``X``, ``V``, ``B``. The pose and bias by overload name: pybind tries
    ``Values.insert``'s ~46 overloads in order, and by position a ``ConstantBias`` (the 44th) took
    74 us, a ``Pose3`` 12 us, by name 24 and 7 us (a vector, the 2nd, is as cheap either way)."""
    if _NAMED_INSERT:
        values.insert(j=X(k), pose3=pose)
        values.insert(V(k), v)
        values.insert(j=B(k), constant_bias=bias)
    else:
        values.insert(X(k), pose)
        values.insert(V(k), v)
        values.insert(B(k), bias)


def _finite(*arrays: np.ndarray) -> bool:
    """Every element of the arrays finite: one sum each (a NaN or inf anywhere makes it non-finite;
    only sums past ~1e308 of finite values would be refused) instead of an array of flags each."""
    return all(math.isfinite(float(np.add.reduce(a, axis=None))) for a in arrays)


def _imu_segments(ts: np.ndarray, acc: np.ndarray, gyro: np.ndarray, t0: float, t1: float):
    """Piecewise-constant IMU values to integrate over ``[t0, t1]``.

    Args:
        ts: (M,) sorted sample times, s; acc, gyro: (M, 3) samples (m/s², rad/s).
    Returns:
        dts (S,) s, acc (S, 3), gyro (S, 3): the interval split at the samples inside it, each
        segment with the linearly interpolated value at its midpoint (held beyond the samples).
    """
    inner = ts[(ts > t0) & (ts < t1)]
    edges = np.concatenate(([t0], inner, [t1]))
    mids = 0.5 * (edges[:-1] + edges[1:])
    a = np.column_stack([np.interp(mids, ts, acc[:, i]) for i in range(3)])
    w = np.column_stack([np.interp(mids, ts, gyro[:, i]) for i in range(3)])
    return np.diff(edges), a, w


def _imu_segments_few(ts: list, acc: list, gyro: list, t0: float, t1: float) -> list:
    """:func:`_imu_segments` for samples held in lists (the fixed-lag smoother's buffer: a few
    samples per keyframe), as ``[(dt, acc, gyro), ...]``: the same values bit for bit (numpy's
    interpolation formula, ``(f1 - f0) / (x1 - x0) * (x - x0) + f0``; tested) without its dozen
    array calls per keyframe (~0.1 ms)."""
    n = len(ts)
    edges = [t0, *ts[bisect.bisect_right(ts, t0):bisect.bisect_left(ts, t1)], t1]
    out = []
    for e0, e1 in zip(edges, edges[1:]):
        m = 0.5 * (e0 + e1)
        j = bisect.bisect_right(ts, m) - 1  # ts[j] <= m < ts[j + 1]
        if j < 0:
            a, w = acc[0], gyro[0]
        elif j >= n - 1:
            a, w = acc[-1], gyro[-1]
        else:
            h, d = ts[j + 1] - ts[j], m - ts[j]
            a = (acc[j + 1] - acc[j]) / h * d + acc[j]
            w = (gyro[j + 1] - gyro[j]) / h * d + gyro[j]
        out.append((e1 - e0, a, w))
    return out


class _Factors:
    """Noise models, calibration and preintegration params, built once; factor constructors."""

    def __init__(self, rig: Rig, cfg: SmootherConfig):
        self.cfg = cfg
        cam = rig.camera
        self.K = gtsam.Cal3_S2(cam.fx, cam.fy, 0.0, cam.cx, cam.cy)
        self.body_P_sensor = gtsam.Pose3(rig.camera_imu.T_BC)  # camera pose in B
        base = gtsam.noiseModel.Isotropic.Sigma(2, cfg.sigma_px)
        m = gtsam.noiseModel.mEstimator
        if cfg.robust == "huber":
            self.px_noise = gtsam.noiseModel.Robust.Create(m.Huber.Create(cfg.robust_k), base)
        elif cfg.robust == "cauchy":
            self.px_noise = gtsam.noiseModel.Robust.Create(m.Cauchy.Create(cfg.robust_k), base)
        else:
            self.px_noise = base
        ids = rig.landmark_ids
        order = np.argsort(ids)
        self.ids_sorted = ids[order]
        self.lm_pos = {int(lm.id): np.asarray(lm.position, dtype=np.float64) for lm in rig.landmarks}
        self.lm_noise = {int(lm.id): gtsam.noiseModel.Isotropic.Sigma(3, lm.position_sigma_m) for lm in rig.landmarks}
        self.lm_index = {int(i): n for n, i in enumerate(self.ids_sorted)}
        self.gravity_L = rig.imu.gravity_L

        imu = rig.imu
        self.combined = cfg.imu_factor == "combined"
        self.acc_rw = imu.accel_random_walk * cfg.bias_rw_scale
        self.gyro_rw = imu.gyro_random_walk * cfg.bias_rw_scale
        if self.combined:
            p = gtsam.PreintegrationCombinedParams.MakeSharedU(imu.gravity)  # gravity [0, 0, -g] in L
            p.setBiasAccCovariance(np.eye(3) * self.acc_rw**2)
            p.setBiasOmegaCovariance(np.eye(3) * self.gyro_rw**2)
        else:
            p = gtsam.PreintegrationParams.MakeSharedU(imu.gravity)
        k2 = cfg.imu_noise_scale**2
        p.setAccelerometerCovariance(np.eye(3) * k2 * imu.accel_noise_density**2)  # continuous-time
        p.setGyroscopeCovariance(np.eye(3) * k2 * imu.gyro_noise_density**2)
        p.setIntegrationCovariance(np.eye(3) * cfg.integration_sigma**2)
        self.imu_params = p

        self.init_pose_noise = gtsam.noiseModel.Diagonal.Sigmas(
            np.r_[np.full(3, cfg.init_sigma_rot_rad), np.full(3, cfg.init_sigma_pos_m)]
        )
        self.init_vel_noise = gtsam.noiseModel.Isotropic.Sigma(3, cfg.init_sigma_vel_mps)
        self.init_bias_noise = gtsam.noiseModel.Diagonal.Sigmas(
            np.r_[np.full(3, cfg.prior_sigma_bias_acc), np.full(3, cfg.prior_sigma_bias_gyro)]
        )
        self.zero_bias = gtsam.imuBias.ConstantBias()

    def known(self, ids: np.ndarray) -> np.ndarray:
        """(N,) bool: the id is a rig landmark."""
        pos = np.minimum(np.searchsorted(self.ids_sorted, ids), self.ids_sorted.size - 1)
        return self.ids_sorted[pos] == ids

    def usable(self, ids: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """(N,) bool: the NVBM rows both forms use -- a finite centroid of a rig landmark, the first
        row of a repeated id."""
        if not ids.size:
            return np.zeros(0, bool)
        ok = np.all(np.isfinite(uv), axis=1) & self.known(ids)
        if len(set(ids.tolist())) != ids.size:  # a repeated id: keep its first row
            first = np.zeros(ids.size, bool)
            first[np.unique(ids, return_index=True)[1]] = True
            ok &= first
        return ok

    def new_pim(self, bias: gtsam.imuBias.ConstantBias):
        if self.combined:
            return gtsam.PreintegratedCombinedMeasurements(self.imu_params, bias)
        return gtsam.PreintegratedImuMeasurements(self.imu_params, bias)

    def lm_key(self, landmark_id: int, segment: int = 0) -> int:
        """The variable of a landmark in a landmark-memory segment (see ``landmark_memory_s``)."""
        return L(segment * self.ids_sorted.size + self.lm_index[int(landmark_id)])

    def lm_keys(self, segment: int = 0) -> list[int]:
        return [self.lm_key(int(i), segment) for i in self.ids_sorted]

    @staticmethod
    def time_level(key: int, stamp: float) -> tuple[float, float]:
        """Where ``key`` (stamped ``stamp``) goes in a time-ordered elimination: by stamp, then a
        keyframe's variables by keyframe index, landmarks after the keyframes of their stamp.
        (GTSAM symbol keys carry their letter in the top byte and their index below it.)"""
        return stamp, (math.inf if key >> 56 == ord("l") else float(key & 0xFFFFFFFFFFFFFF))

    def landmark_priors(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, segment: int = 0) -> None:
        """Every landmark of the rig as a variable of ``segment``, held by its surveyed position."""
        for i in self.ids_sorted:
            i = int(i)
            key = self.lm_key(i, segment)
            graph.add(gtsam.PriorFactorPoint3(key, self.lm_pos[i], self.lm_noise[i]))
            values.insert(key, self.lm_pos[i])

    def projections(self, graph: gtsam.NonlinearFactorGraph, k: int, ids: np.ndarray, uv: np.ndarray,
                    segment: int = 0) -> None:
        for i, z in zip(ids.tolist(), uv):
            graph.add(
                gtsam.GenericProjectionFactorCal3_S2(
                    z, self.px_noise, X(k), self.lm_key(i, segment), self.K, False, False, self.body_P_sensor
                )
            )

    def imu(self, graph: gtsam.NonlinearFactorGraph, i: int, j: int, pim) -> None:
        if self.combined:
            graph.add(gtsam.CombinedImuFactor(X(i), V(i), X(j), V(j), B(i), B(j), pim))
            return
        graph.add(gtsam.ImuFactor(X(i), V(i), X(j), V(j), B(i), pim))
        dt = max(pim.deltaTij(), 1e-6)
        sig = np.r_[np.full(3, self.acc_rw), np.full(3, self.gyro_rw)] * math.sqrt(dt)  # random walk over dt
        graph.add(gtsam.BetweenFactorConstantBias(B(i), B(j), self.zero_bias, gtsam.noiseModel.Diagonal.Sigmas(sig)))

    def integrate(self, pim, ts, acc, gyro, t0: float, t1: float) -> None:
        """Integrate ``[t0, t1]`` (:func:`_imu_segments`); lists of samples take :func:`_imu_segments_few`."""
        if isinstance(ts, list):
            segs = _imu_segments_few(ts, acc, gyro, t0, t1)
        else:
            dts, a, w = _imu_segments(ts, acc, gyro, t0, t1)
            segs = zip(dts.tolist(), a, w)
        for dt, ai, wi in segs:
            if dt > 0.0:
                pim.integrateMeasurement(ai, wi, dt)

    def hover_sample(self, R_LB: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Specific force and rate of a body at rest, for intervals with no IMU sample at all."""
        return R_LB.T @ (-self.gravity_L), np.zeros(3)


def _cov_left_L(R_LB: np.ndarray, cov_body: np.ndarray) -> np.ndarray:
    """GTSAM Pose3 covariance (body ``[ω, ν]``, ``T = T̂ Exp(ξ)``) -> ``[δθ_L, δp_L]``."""
    J = np.zeros((6, 6))
    J[:3, :3] = R_LB  # δθ_L = R ω
    J[3:, 3:] = R_LB  # δp_L = R ν (first order)
    c = J @ cov_body @ J.T
    return 0.5 * (c + c.T)


def _estimate(t_s, pose: gtsam.Pose3, v, bias: gtsam.imuBias.ConstantBias, cov, ms, keyframe) -> SmootherEstimate:
    R = pose.rotation().matrix()
    return SmootherEstimate(
        t_s=float(t_s),
        R_LB=R,
        p_LB=np.asarray(pose.translation(), dtype=np.float64).copy(),
        v_L=np.asarray(v, dtype=np.float64).copy(),
        bias_acc=np.asarray(bias.accelerometer(), dtype=np.float64).copy(),
        bias_gyro=np.asarray(bias.gyroscope(), dtype=np.float64).copy(),
        cov_pose=None if cov is None else _cov_left_L(R, cov),
        update_ms=ms,
        keyframe=keyframe,
    )


# ---------------------------------------------------------------------------------------------
# Fixed-lag (real-time) smoother


def _common_parts(who: str, rig: Rig, config: SmootherConfig):
    """What both forms are built on: the checked config, the factors and the PnP initialiser."""
    if not isinstance(config, SmootherConfig):
        raise ValueError(f"{who}: config must be a SmootherConfig, got {type(config).__name__}")
    pnp = PnpSolver(rig, sigma_px=max(config.sigma_px, 0.5), min_points=config.min_landmarks_init)
    return rig, config, _Factors(rig, config), pnp


class FixedLagSmoother:
    """Real-time smoother: iSAM2 over a fixed lag, one keyframe per NVBM window.

    Feed :meth:`add_imu` and :meth:`add_nvbm` in (roughly) time order, camera clock. IMU samples
    may run ahead of the NVBMs (they are buffered until the keyframe that closes their interval);
    an IMU sample older than the last keyframe is counted in ``stats["imu_late"]`` and only
    used for the prediction.

    Args:
        rig: camera ``K`` (the NVBM centroids must be undistorted to it), extrinsic, IMU noise,
            landmark map.
        config: :class:`SmootherConfig`.

    Attributes:
        stats: counters -- ``keyframes``, ``reseeds`` (fresh smoother from the last estimate after
            a GTSAM failure), ``resets`` (back to PnP initialisation), ``nvbm_skipped`` (closer
            than ``keyframe_min_dt_s``, or older than the last keyframe), ``rows_rejected``
            (non-finite centroid or unknown landmark id), ``imu_rejected`` (non-finite or
            non-increasing time), ``imu_late``, ``last_error`` (message of the last GTSAM failure),
            ``update_ms`` (deque of the last 10 000 keyframe update times, ms), ``update_ms_max``.
    """

    def __init__(self, rig: Rig, config: SmootherConfig = SmootherConfig()):
        self.rig, self.config, self._f, self._pnp = _common_parts("FixedLagSmoother", rig, config)
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(config.relinearize_threshold)
        p.relinearizeSkip = config.relinearize_skip
        p.findUnusedFactorSlots = True  # removed (marginalised) factor slots are reused: bounded memory
        self._isam_params = p
        self.stats: dict = {
            "keyframes": 0,
            "reseeds": 0,
            "landmark_segments": 0,
            "resets": 0,
            "nvbm_skipped": 0,
            "rows_rejected": 0,
            "imu_rejected": 0,
            "imu_late": 0,
            "last_error": "",
            "update_ms": deque(maxlen=10_000),
            "update_ms_max": 0.0,
            "maintain_ms_max": 0.0,
            "reorders": 0,
        }
        # (keyframe time, variables re-eliminated) of each marginalisation (the tests read it)
        self._marginal_reelim: deque[tuple[float, int]] = deque(maxlen=1000)
        # IMU samples from just before the last keyframe on (bounded: trimmed at each keyframe).
        self._imu_t: list[float] = []
        self._imu_a: list[np.ndarray] = []
        self._imu_w: list[np.ndarray] = []
        self._last: SmootherEstimate | None = None
        self._reset_state()

    # ------------------------------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        return self._k >= 0

    def estimate(self) -> SmootherEstimate | None:
        """The latest estimate: the last keyframe, or the IMU prediction made after it."""
        return self._last

    def add_imu(self, t_s: float, accel_B: np.ndarray, gyro_B: np.ndarray,
                predict: bool = True) -> SmootherEstimate | None:
        """Add one IMU sample (specific force m/s² and angular rate rad/s in B, camera clock).

        Returns:
            The IMU-rate prediction at ``t_s`` (the last keyframe's state and bias propagated
            through the open preintegration; at the newest sample time for a late sample), or
            ``None`` before initialisation, for a rejected sample and when not ``predict`` (a
            caller that uses only the keyframe estimates saves the prediction, ~60 us). After
            ``max_keyframe_gap_s`` without a keyframe the smoother drops back to waiting for a
            PnP initialisation (``stats["resets"]``).
        """
        t0 = time.perf_counter()
        s = _check_imu(t_s, accel_B, gyro_B)
        if s is None or (self._imu_t and s[0] <= self._imu_t[-1]):
            self.stats["imu_rejected"] += 1
            return None
        t, a, w = s
        if self.initialised and t - self._t_kf > self.config.max_keyframe_gap_s:
            self.stats["resets"] += 1  # no NVBM for too long: the IMU alone is not trusted further
            self._reset_state()
        if not self.initialised:  # keep a few recent samples for the first interval
            self._imu_t.append(t)
            self._imu_a.append(a)
            self._imu_w.append(w)
            if len(self._imu_t) > 32:
                del self._imu_t[:-16], self._imu_a[:-16], self._imu_w[:-16]
            return None
        if t <= self._t_kf:
            self.stats["imu_late"] += 1
        prev_t = self._imu_t[-1] if self._imu_t else None
        self._imu_t.append(t)
        self._imu_a.append(a)
        self._imu_w.append(w)
        # Eager integration of the new segment [cursor, t] into the prediction preintegration.
        c = self._cursor
        if t > c:
            if prev_t is None:
                am, wm = a, w
            else:
                mid = 0.5 * (c + t)
                r = (mid - prev_t) / (t - prev_t)
                am = self._imu_a[-2] + r * (a - self._imu_a[-2])
                wm = self._imu_w[-2] + r * (w - self._imu_w[-2])
            self._pim_pred.integrateMeasurement(am, wm, t - c)
            self._cursor = t
        if not predict:
            return None
        nav = self._pim_pred.predict(self._nav, self._bias)
        est = _estimate(
            self._cursor, nav.pose(), nav.velocity(), self._bias, None, (time.perf_counter() - t0) * 1e3, False
        )
        self._last = est
        return est

    def add_nvbm(self, t_s: float, landmark_ids: np.ndarray, uv_undist: np.ndarray) -> SmootherEstimate | None:
        """Add one NVBM window: landmark ids (N,) int and undistorted centroids (N, 2) pixels at ``t_s``.

        Makes a keyframe at ``t_s`` (initialising from PnP on the first window with enough
        landmarks). Rows with a non-finite centroid or an unknown id are dropped.

        Returns:
            The keyframe estimate, or ``None`` (not initialised yet, or window skipped).
        """
        self.maintain()  # what the previous keyframe left, if the caller did not run it
        t0 = time.perf_counter()
        t, ids, uv = _check_nvbm(t_s, landmark_ids, uv_undist)
        ok = self._f.usable(ids, uv)
        if not ok.all():
            self.stats["rows_rejected"] += int((~ok).sum())
            ids, uv = ids[ok], uv[ok]
        if not math.isfinite(t):
            self.stats["nvbm_skipped"] += 1
            return None
        if self.initialised and t - self._t_kf > self.config.max_keyframe_gap_s:
            self.stats["resets"] += 1
            self._reset_state()
        if not self.initialised:
            est = self._initialise(t, ids, uv)
        else:
            if t - self._t_kf < self.config.keyframe_min_dt_s - _KEYFRAME_DT_SLACK_S or t <= self._t_kf:
                self.stats["nvbm_skipped"] += 1
                return None
            est = self._keyframe(t, ids, uv)
        if est is None:
            return None
        est.update_ms = (time.perf_counter() - t0) * 1e3
        self.stats["update_ms"].append(est.update_ms)
        self.stats["update_ms_max"] = max(self.stats["update_ms_max"], est.update_ms)
        self._last = est
        return est

    # ------------------------------------------------------------------------------------------
    def _reset_state(self) -> None:
        self._smoother = None
        self._warm: _Warmup | None = None
        self._k = -1
        self._t_kf = -math.inf
        self._nav: gtsam.NavState | None = None
        self._bias = gtsam.imuBias.ConstantBias()
        self._cov_x = self._cov_v = self._cov_b = None
        self._pim_pred = None
        self._cursor = -math.inf
        self._seg = 0  # the landmark-memory segment whose landmark variables are current
        self._clock = -math.inf  # the newest stamp the current iSAM2 smoother has seen
        self._clock_due = None  # (t, segment) the clock owes: marginalisation deferred to maintain()
        self._ordered_seg = 0  # the segment whose landmarks _order_recent last re-eliminated
        self._order_all_due = False  # the next maintain() re-eliminates the whole window in time order
        self._reseed_next = False
        self._t_seg0 = math.nan  # start of segment 0

    def _new_smoother(self) -> gtsam.IncrementalFixedLagSmoother:
        return gtsam.IncrementalFixedLagSmoother(self.config.lag_s, self._isam_params)

    def _initialise(self, t: float, ids: np.ndarray, uv: np.ndarray) -> SmootherEstimate | None:
        if ids.size < self.config.min_landmarks_init:
            return None
        sol = self._pnp.solve(ids, uv)
        if sol is None:
            return None
        f = self._f
        pose = gtsam.Pose3(gtsam.Rot3(sol.R_LB), sol.t_LB)
        warm = _Warmup()
        f.landmark_priors(warm.graph, warm.values)
        warm.graph.add(gtsam.PriorFactorPose3(X(0), pose, f.init_pose_noise))
        warm.graph.add(gtsam.PriorFactorVector(V(0), np.zeros(3), f.init_vel_noise))
        warm.graph.add(gtsam.PriorFactorConstantBias(B(0), f.zero_bias, f.init_bias_noise))
        f.projections(warm.graph, 0, ids, uv)
        warm.add_state(0, t, pose, np.zeros(3), f.zero_bias)
        try:
            est = warm.solve(0, t, self.config.compute_covariance)
        except _GTSAM_ERRORS as exc:
            self.stats["last_error"] = str(exc)
            return None
        self._warm, self._k, self._t_kf = warm, 0, t
        self._after_keyframe(est, None, 0, t)
        return est

    def _warm_keyframe(self, t: float, ids: np.ndarray, uv: np.ndarray, pim, nav) -> SmootherEstimate | None:
        """A keyframe of the warm-up: LM over the whole (short) graph, then hand it to iSAM2."""
        f, warm = self._f, self._warm
        i, j = self._k, self._k + 1
        f.imu(warm.graph, i, j, pim)
        f.projections(warm.graph, j, ids, uv)
        warm.add_state(j, t, nav.pose(), nav.velocity(), self._bias)
        try:
            est = warm.solve(j, t, self.config.compute_covariance)
        except _GTSAM_ERRORS as exc:
            self.stats["last_error"] = str(exc)
            self.stats["resets"] += 1
            self._reset_state()
            return None
        if j + 1 >= self.config.warmup_keyframes or t - warm.t0 >= 0.5 * self.config.lag_s:
            # Hand the warm-up graph, at its LM solution, to the fixed-lag smoother.
            smoother = self._new_smoother()
            try:
                stamps = {key: self._stamp(st) for key, st in warm.stamps.items()}
                for key in f.lm_keys():
                    stamps[key] = self._stamp(t)
                smoother.update(warm.graph, warm.values, stamps)
                self._clock = self._stamp(t)
                self._order_all_due = True
                est = self._read(smoother, j, t)
                self._smoother, self._warm = smoother, None
            except _GTSAM_ERRORS as exc:  # keep warming up (LM) and try again at the next keyframe
                self.stats["last_error"] = str(exc)
                if t - warm.t0 > 0.8 * self.config.lag_s:
                    self.stats["resets"] += 1
                    self._reset_state()
                    return None
        self._k, self._t_kf = j, t
        self._after_keyframe(est, self._smoother, j, t)
        return est

    def _stamp(self, t: float) -> float:
        """The window stamp of a key made at ``t``: the start of its ``marginalise_every_s`` block."""
        b = self.config.marginalise_every_s
        return math.floor(t / b + 1e-6) * b if b > 0 else t  # (1e-6: 0.3 / 0.1 is 2.9999999999999996)

    def _update(self, smoother, graph, values, t: float, new_keys, seg: int | None = None) -> None:
        # Keys are stamped with the start of their ``marginalise_every_s`` block, so that iSAM2
        # marginalises a block of keyframes at a time instead of one at every update (measured: one
        # per update cost ~3.2 ms mean against ~1.4). The current landmark variables are re-stamped
        # with the newest keyframe's block at every update: never marginalised while in use (DESIGN),
        # and a finished landmark-memory segment's leave in the block of the last keyframe that saw
        # them, in the same marginalisation (see :meth:`_order_recent` for why that matters).
        seg = self._seg if seg is None else seg
        t_stamp = self._stamp(t)
        stamps = {key: t_stamp for key in new_keys}
        for key in self._f.lm_keys(seg):
            stamps[key] = t_stamp
        # Deferred marginalisation: for the keyframe's own update the lag is one block longer, so
        # nothing leaves the window there and its estimate is out at once; :meth:`maintain` then
        # marginalises the block at the true lag while the caller waits for the next window.
        defer = self.config.defer_marginalisation and smoother is self._smoother and t > self._clock > -math.inf
        if defer:
            smoother.setSmootherLag(self.config.lag_s + max(self.config.marginalise_every_s, self.config.keyframe_min_dt_s))
        try:
            smoother.update(graph, values, stamps)
        finally:
            if defer:
                smoother.setSmootherLag(self.config.lag_s)
        if defer:
            self._clock_due = (t, seg)
        else:
            self._clock, self._clock_due = t_stamp, None
        for _ in range(self.config.extra_iterations):
            smoother.update()

    def maintain(self) -> float:
        """What the newest keyframe's update deferred (see ``SmootherConfig.defer_marginalisation``):
        when it began a new block, the block past the lag is marginalised; then what that and the
        keyframe's update re-eliminated is re-eliminated in time order (:meth:`_order_recent`). Call
        it after using an estimate, while waiting for the next NVBM; :meth:`add_nvbm` calls it
        first otherwise. Returns the time it took (ms). A GTSAM failure here re-seeds at the next
        keyframe."""
        due, self._clock_due = self._clock_due, None
        if due is None or self._smoother is None:
            return 0.0
        t0 = time.perf_counter()
        t, seg = due
        sm = self._smoother
        try:
            marked: set = set()
            t_stamp = self._stamp(t)
            stamps = sm.timestamps()
            if self._order_all_due:  # a whole graph was just handed to iSAM2 (warm-up), in CCOLAMD's order
                self._order_all_due = False
                self._order_all(sm, seg, stamps)
            if t_stamp > self._clock:  # a new block began: the oldest block leaves the window
                n_before = len(stamps)
                sm.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), {})
                r = sm.getISAM2Result()
                stamps = sm.timestamps()
                if len(stamps) < n_before:  # it marginalised
                    self._marginal_reelim.append((t, r.getVariablesReeliminated()))
                if len(stamps) < n_before and r.getVariablesReeliminated() > 0.5 * len(stamps):  # the order was lost
                    self._order_all(sm, seg, stamps)
                    self.stats["reorders"] += 1
                elif r.getVariablesReeliminated():  # what it re-ordered its own way
                    marked |= set(r.getMarkedKeys())
                self._clock = t_stamp
            self._order_recent(sm, seg, marked, stamps)
        except _GTSAM_ERRORS as exc:
            self.stats["last_error"] = str(exc)
            self._reseed_next = True
        ms = (time.perf_counter() - t0) * 1e3
        self.stats["maintain_ms_max"] = max(self.stats["maintain_ms_max"], ms)
        return ms

    def _order_recent(self, smoother, seg: int, marked: set, stamps: dict) -> None:
        """Re-eliminate the newest two keyframes, the current landmarks and ``marked`` (what a
        marginalisation re-ordered its own way), with the tree above them, in time order: by stamp
        (block), within a block the keyframes in order and then the landmarks last seen in it, the
        current landmarks last (iSAM2 ordering constraint groups). In a tree kept so, that is its
        top: ~26 variables. At the first keyframe of a landmark-memory segment the previous
        segment's landmarks are re-eliminated too.

        Why: iSAM2 marginalises a block cheaply only when the block's variables are leaves of the
        Bayes tree -- nothing that stays in the window is eliminated before them, nor in a clique
        with them. A keyframe's own update orders the re-eliminated top by CCOLAMD with only "the
        keys of the new factors last", which may put a keyframe before an older block's, or (at a
        segment switch, the previous segment's landmarks no longer being in new factors) those
        landmarks before the keyframes that saw them; and a marginalisation re-orders what it
        re-eliminates with only "marginalised keys first". The marginalisation of such a block
        ~1 s later then re-eliminated the whole window (~350 variables, 13-20 ms) in an order that
        left the next such block as bad: one block in ten. Measured on this session's host
        (bench/smoother.py, 1 s lag, 0.1 s blocks; minutes 2-3 of 3, before -> after): the deferred
        part p99 13 -> 1.1-1.2 ms, max 14.5-28 -> 1.3-1.5 ms; the keyframe update p50 1.5-1.6 ->
        1.4 ms, p99 2.7-3.2 -> 2.1-2.2 ms. What is left: at start-up, while the warm-up's
        relinearisations settle, a keyframe's update can re-order a deep part of the tree; the
        marginalisation then finds the order lost and the whole window is re-ordered (:meth:`_order_all`,
        ~15-20 ms, ``stats["reorders"]``: 1-2 in the first 2 s, then none).

        The group numbers are ranks among the marked keys' levels (:meth:`_Factors.time_level`) --
        iSAM2 passes them to CCOLAMD as they are, which needs each below the number of variables
        re-eliminated -- and any other key re-eliminated with them gets the rank of the nearest level
        below its own (0, the default, below them all). ``stamps``: the smoother's key timestamps.
        """
        k = self._k
        current = set(self._f.lm_keys(seg))
        marked = set(marked) | current | {X(k), V(k), B(k), X(k - 1), V(k - 1), B(k - 1)}
        if self._ordered_seg != seg:  # the previous segment's landmarks, last re-eliminated at its end
            marked |= set(self._f.lm_keys(self._ordered_seg))
            self._ordered_seg = seg
        level = self._f.time_level
        marked = [key for key in marked if key in stamps]
        levels = sorted({level(key, stamps[key]) for key in marked if key not in current})
        top = len(levels) + 1
        groups = gtsam.KeyGroupMap()
        s_min = levels[0][0] if levels else math.inf
        for key, st in stamps.items():  # 0 (by default): older than every marked key; 1..: the marked keys' levels
            if key in current:
                groups.insert2(key, top)
            elif st >= s_min:
                g = bisect.bisect_right(levels, level(key, st))
                if g:
                    groups.insert2(key, g)
        self._reeliminate(smoother, groups, marked)

    def _order_all(self, smoother, seg: int, stamps: dict) -> None:
        """Re-eliminate the whole window in time order (as :meth:`_order_recent`, all keys marked):
        after the warm-up's graph is handed to iSAM2, and as the fallback when a marginalisation
        found the order lost (``stats["reorders"]``: 1-2 in the first ~2 s of bench/smoother.py,
        while the warm-up's relinearisations settle, then none)."""
        current = set(self._f.lm_keys(seg))
        level = self._f.time_level
        rank = {v: i for i, v in enumerate(sorted({level(key, st) for key, st in stamps.items()}))}
        groups = gtsam.KeyGroupMap()
        for key, st in stamps.items():  # every key re-eliminated: GTSAM's batch path, which compacts the groups
            groups.insert2(key, len(rank) if key in current else rank[level(key, st)])
        self._reeliminate(smoother, groups, stamps)

    @staticmethod
    def _reeliminate(smoother, groups: gtsam.KeyGroupMap, keys) -> None:
        """Re-eliminate ``keys`` (and the tree above them) under the ordering constraint ``groups``.
        ``getISAM2()`` is the smoother's own iSAM2 (a reference); an update without factors leaves
        the fixed-lag bookkeeping (timestamps, factor slots) as it was."""
        reelim = gtsam.KeyList()
        for key in keys:
            reelim.push_back(key)
        smoother.getISAM2().update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [], groups, None, reelim)

    def _read(self, smoother, k: int, t: float) -> SmootherEstimate:
        pose = smoother.calculateEstimatePose3(X(k))
        v = smoother.calculateEstimateVector(V(k))
        bias = smoother.calculateEstimateConstantBias(B(k))
        if not _finite(pose.matrix(), v, bias.vector()):
            raise RuntimeError("smoother estimate is not finite")
        cov = None
        if self.config.compute_covariance:
            cov = smoother.getISAM2().marginalCovariance(X(k))  # (the smoother's own builds Marginals)
            if not _finite(cov):
                raise RuntimeError("pose marginal covariance is not finite")
        return _estimate(t, pose, v, bias, cov, 0.0, True)

    def _after_keyframe(self, est: SmootherEstimate, smoother, k: int, t: float) -> None:
        """Store the new keyframe state; re-open the prediction preintegration at ``t``."""
        self._nav = gtsam.NavState(gtsam.Rot3(est.R_LB), est.p_LB, est.v_L)
        self._bias = gtsam.imuBias.ConstantBias(est.bias_acc, est.bias_gyro)
        if est.cov_pose is not None:
            R = est.R_LB  # back to GTSAM's body-frame tangent for a re-seed prior
            J = np.zeros((6, 6))
            J[:3, :3], J[3:, 3:] = R.T, R.T
            self._cov_x = J @ est.cov_pose @ J.T
        if smoother is not None and (k % self.config.cov_refresh_keyframes == 0 or self._cov_v is None):
            try:
                isam = smoother.getISAM2()
                if est.cov_pose is None:
                    self._cov_x = isam.marginalCovariance(X(k))
                self._cov_v = isam.marginalCovariance(V(k))
                self._cov_b = isam.marginalCovariance(B(k))
            except _GTSAM_ERRORS:
                pass
        self.stats["keyframes"] += 1
        # Keep the last sample at or before t (for interpolation), and everything after it.
        ts = self._imu_t
        n_old = 0
        while n_old + 1 < len(ts) and ts[n_old + 1] <= t:
            n_old += 1
        del self._imu_t[:n_old], self._imu_a[:n_old], self._imu_w[:n_old]
        self._pim_pred = self._f.new_pim(self._bias)
        self._cursor = t
        if self._imu_t and self._imu_t[-1] > t:
            self._f.integrate(self._pim_pred, self._imu_t, self._imu_a, self._imu_w, t, self._imu_t[-1])
            self._cursor = self._imu_t[-1]

    def _factor_pim(self, t: float):
        """Preintegration over ``[t_kf, t]`` for the IMU factor of the new keyframe."""
        f = self._f
        pim = f.new_pim(self._bias)
        if self._imu_t:
            ts, acc, gyro = self._imu_t, self._imu_a, self._imu_w
        else:  # no IMU sample at all since start-up: bridge with a body at rest
            a, w = f.hover_sample(self._nav.attitude().matrix())
            ts, acc, gyro = [self._t_kf], [a], [w]
        f.integrate(pim, ts, acc, gyro, self._t_kf, t)
        return pim

    def _keyframe(self, t: float, ids: np.ndarray, uv: np.ndarray) -> SmootherEstimate | None:
        f = self._f
        i, j = self._k, self._k + 1
        pim = self._factor_pim(t)
        nav = pim.predict(self._nav, self._bias)
        if self._warm is not None:
            return self._warm_keyframe(t, ids, uv, pim, nav)
        attempts = (
            (False, ids, uv),  # the current smoother
            (True, ids, uv),  # a fresh one seeded from the last estimate
            (True, ids[:0], uv[:0]),  # ... without this window's projections
        )
        mem = self.config.landmark_memory_s
        if math.isnan(self._t_seg0):
            self._t_seg0 = t
        seg = int((t - self._t_seg0) // mem) if mem > 0 else 0
        new_seg = seg != self._seg  # the landmarks' memory is full: new variables from the survey
        if self._reseed_next:  # the deferred marginalisation failed
            self._reseed_next = False
            attempts = attempts[1:]
        for reseed, ids_k, uv_k in attempts:
            graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
            f.imu(graph, i, j, pim)
            if new_seg and not reseed:
                f.landmark_priors(graph, values, seg)
            f.projections(graph, j, ids_k, uv_k, seg)
            _insert_state(values, j, nav.pose(), nav.velocity(), self._bias)
            smoother = self._smoother
            try:
                if reseed:
                    smoother = self._reseeded(i, seg)
                self._update(smoother, graph, values, t, (X(j), V(j), B(j)), seg)
                est = self._read(smoother, j, t)
            except _GTSAM_ERRORS as exc:
                self.stats["last_error"] = str(exc)
                continue
            if reseed:
                self.stats["reseeds"] += 1
            if new_seg:
                self.stats["landmark_segments"] += 1
                self._seg = seg
            self._smoother, self._k, self._t_kf = smoother, j, t
            self._after_keyframe(est, smoother, j, t)
            return est
        # Nothing worked: start over from PnP at the next window.
        self.stats["resets"] += 1
        self._reset_state()
        return None

    def _reseeded(self, k: int, seg: int) -> gtsam.IncrementalFixedLagSmoother:
        """A fresh smoother holding keyframe ``k`` under priors from its last estimate and marginals,
        the landmarks of segment ``seg`` under their survey priors."""
        f = self._f
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        f.landmark_priors(graph, values, seg)
        pose = self._nav.pose()
        noise_x = _gaussian(self._cov_x, f.init_pose_noise, floor=np.r_[np.full(3, 1e-4), np.full(3, 1e-3)])
        noise_v = _gaussian(self._cov_v, f.init_vel_noise, floor=np.full(3, 1e-3))
        noise_b = _gaussian(self._cov_b, f.init_bias_noise, floor=np.r_[np.full(3, 1e-4), np.full(3, 1e-5)])
        graph.add(gtsam.PriorFactorPose3(X(k), pose, noise_x))
        graph.add(gtsam.PriorFactorVector(V(k), self._nav.velocity(), noise_v))
        graph.add(gtsam.PriorFactorConstantBias(B(k), self._bias, noise_b))
        _insert_state(values, k, pose, self._nav.velocity(), self._bias)
        smoother = self._new_smoother()
        self._update(smoother, graph, values, self._t_kf, (X(k), V(k), B(k)), seg)  # (sets the clock)
        return smoother


class _Warmup:
    """The first keyframes, solved by Levenberg-Marquardt before iSAM2 takes over.

    Why: at the first keyframes the velocity is known only through its loose prior while a 10 ms
    IMU factor constrains the states to ~1e-5: iSAM2's Cholesky declares that system
    indeterminant (measured: with an initial velocity sigma above ~0.2 m/s). LM's damping solves
    it; after ``warmup_keyframes`` the projections have fixed the velocity and the graph is handed
    to iSAM2 whole, so no information is lost.
    """

    def __init__(self):
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        self.stamps: dict[int, float] = {}
        self.t0 = math.nan
        self.params = gtsam.LevenbergMarquardtParams()
        self.params.setMaxIterations(20)
        self.params.setRelativeErrorTol(1e-7)
        self.params.setAbsoluteErrorTol(0.0)

    def add_state(self, k: int, t: float, pose, v, bias) -> None:
        if not self.stamps:
            self.t0 = t
        _insert_state(self.values, k, pose, np.asarray(v, dtype=np.float64), bias)
        for key in (X(k), V(k), B(k)):
            self.stamps[key] = t

    def solve(self, k: int, t: float, covariance: bool) -> SmootherEstimate:
        self.values = gtsam.LevenbergMarquardtOptimizer(self.graph, self.values, self.params).optimize()
        pose, v, bias = self.values.atPose3(X(k)), self.values.atVector(V(k)), self.values.atConstantBias(B(k))
        if not _finite(pose.matrix(), v, bias.vector()):
            raise RuntimeError("warm-up estimate is not finite")
        cov = None
        if covariance:
            try:
                cov = gtsam.Marginals(self.graph, self.values).marginalCovariance(X(k))
            except _GTSAM_ERRORS:
                # GTSAM's Cholesky fails on the first, ill-conditioned keyframes: dense inverse of
                # the then small information matrix, X(k) ordered first. (Kept small: numpy's
                # threaded BLAS on a big matrix took 100-200 ms on the loaded 2-core machine.)
                if self.values.dim() > 200:
                    return _estimate(t, pose, v, bias, None, 0.0, True)
                keys = [X(k)] + [key for key in self.values.keys() if key != X(k)]
                H, _ = self.graph.linearize(self.values).hessian(gtsam.Ordering(keys))
                try:
                    cov = np.linalg.solve(H, np.eye(H.shape[0])[:, :6])[:6]
                except np.linalg.LinAlgError:
                    cov = None
            if cov is not None and not (
                np.all(np.isfinite(cov)) and np.all(np.linalg.eigvalsh(0.5 * (cov + cov.T)) > 0)
            ):
                cov = None
        return _estimate(t, pose, v, bias, cov, 0.0, True)


def _gaussian(cov: np.ndarray | None, fallback, floor: np.ndarray):
    """Gaussian noise model from a marginal covariance (with a per-axis sigma floor), else ``fallback``."""
    if cov is None or not np.all(np.isfinite(cov)):
        return fallback
    c = 0.5 * (cov + cov.T) + np.diag(floor**2)
    try:
        np.linalg.cholesky(c)
    except np.linalg.LinAlgError:
        return fallback
    return gtsam.noiseModel.Gaussian.Covariance(c)


# ---------------------------------------------------------------------------------------------
# Batch smoother


class BatchSmoother:
    """Offline smoother: the fixed-lag factors over a whole recording, solved by Levenberg-Marquardt.

    :meth:`add_imu` / :meth:`add_nvbm` take the same inputs as :class:`FixedLagSmoother` and only
    accumulate (they return ``None``); :meth:`solve` builds and optimises the graph.
    """

    def __init__(self, rig: Rig, config: SmootherConfig = SmootherConfig()):
        self.rig, self.config, self._f, self._pnp = _common_parts("BatchSmoother", rig, config)
        self._imu: list[tuple[float, np.ndarray, np.ndarray]] = []
        self._nvbm: list[tuple[float, np.ndarray, np.ndarray]] = []
        self.stats: dict = {"keyframes": 0, "rows_rejected": 0, "imu_rejected": 0, "iterations": 0,
                            "error_initial": math.nan, "error_final": math.nan, "solve_ms": math.nan}

    def add_imu(self, t_s: float, accel_B: np.ndarray, gyro_B: np.ndarray) -> None:
        """Accumulate one IMU sample (m/s², rad/s in B, camera clock)."""
        s = _check_imu(t_s, accel_B, gyro_B)
        if s is None:
            self.stats["imu_rejected"] += 1
            return None
        self._imu.append(s)
        return None

    def add_nvbm(self, t_s: float, landmark_ids: np.ndarray, uv_undist: np.ndarray) -> None:
        """Accumulate one NVBM window (ids (N,), undistorted centroids (N, 2) px at ``t_s``)."""
        t, ids, uv = _check_nvbm(t_s, landmark_ids, uv_undist)
        ok = self._f.usable(ids, uv)
        self.stats["rows_rejected"] += int((~ok).sum())
        if math.isfinite(t):
            self._nvbm.append((t, ids[ok], uv[ok]))
        return None

    # ------------------------------------------------------------------------------------------
    def solve(
        self,
        initial: Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None,
        progress: Callable[[int, int, float], None] | None = None,
    ) -> list[SmootherEstimate]:
        """Optimise the whole recording.

        Args:
            initial: ``t_s -> (R_LB (3, 3), p_LB (3,), v_L (3,))`` initial trajectory (e.g. the
                filter's). Default: PnP at every keyframe with enough landmarks, interpolated
                across the others, velocity from a local line fit of the PnP positions.
            progress: called after every LM iteration as ``progress(iteration, max_iterations,
                error)``.

        Returns:
            One :class:`SmootherEstimate` per keyframe (``update_ms`` is the solve time divided by
            the number of keyframes; ``cov_pose`` only with ``batch_covariance``).
        """
        t_start = time.perf_counter()
        cfg, f = self.config, self._f
        kf = self._keyframes()
        if initial is None:
            R0, p0, v0, first = self._pnp_initial(kf)
        else:
            R0, p0, v0 = self._user_initial(kf, initial)
            first = 0
        kf = kf[first:]
        R0, p0, v0 = R0[first:], p0[first:], v0[first:]
        n = len(kf)
        if n == 0:
            raise SmootherError("BatchSmoother.solve: no keyframe to solve")
        if self._imu:
            imu_t = np.array([s[0] for s in self._imu])
            order = np.argsort(imu_t, kind="stable")
            imu_t, first_of = np.unique(imu_t[order], return_index=True)  # sorted, one sample per time
            order = order[first_of]
            imu_a = np.array([self._imu[i][1] for i in order])
            imu_w = np.array([self._imu[i][2] for i in order])
        else:
            imu_t = None

        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        mem = cfg.landmark_memory_s
        segments: set[int] = set()  # landmark-memory segments with their own landmark variables
        graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(gtsam.Rot3(R0[0]), p0[0]), f.init_pose_noise))
        graph.add(gtsam.PriorFactorVector(V(0), v0[0], f.init_vel_noise))
        graph.add(gtsam.PriorFactorConstantBias(B(0), f.zero_bias, f.init_bias_noise))
        for k, (t, ids, uv) in enumerate(kf):
            _insert_state(values, k, gtsam.Pose3(gtsam.Rot3(R0[k]), p0[k]), v0[k], f.zero_bias)
            seg = int((t - kf[0][0]) // mem) if mem > 0 else 0
            if seg not in segments:
                segments.add(seg)
                f.landmark_priors(graph, values, seg)
            f.projections(graph, k, ids, uv, seg)
            if k == 0:
                continue
            pim = f.new_pim(f.zero_bias)
            t_prev = kf[k - 1][0]
            if imu_t is None:
                a, w = f.hover_sample(R0[k - 1])
                f.integrate(pim, np.array([t_prev]), a[None], w[None], t_prev, t)
            else:
                lo = max(int(np.searchsorted(imu_t, t_prev, side="right")) - 1, 0)
                hi = int(np.searchsorted(imu_t, t, side="left")) + 1
                f.integrate(pim, imu_t[lo:hi], imu_a[lo:hi], imu_w[lo:hi], t_prev, t)
            f.imu(graph, k - 1, k, pim)

        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(cfg.batch_max_iterations)
        params.setRelativeErrorTol(cfg.batch_relative_tol)
        params.setAbsoluteErrorTol(0.0)
        try:
            opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
            err = opt.error()
            self.stats["error_initial"] = err
            it = 0
            for it in range(1, cfg.batch_max_iterations + 1):
                opt.iterate()
                new_err = opt.error()
                if progress is not None:
                    progress(it, cfg.batch_max_iterations, new_err)
                done = gtsam.checkConvergence(cfg.batch_relative_tol, 0.0, 0.0, err, new_err)
                err = new_err
                if done:
                    break
            result = opt.values()
            marg = gtsam.Marginals(graph, result) if cfg.batch_covariance else None
        except _GTSAM_ERRORS as exc:
            raise SmootherError(f"BatchSmoother.solve: optimisation failed over {n} keyframes: {exc}") from None
        self.stats.update(keyframes=n, iterations=it, error_final=err)
        ms = (time.perf_counter() - t_start) * 1e3
        self.stats["solve_ms"] = ms
        out = []
        for k, (t, _, _) in enumerate(kf):
            cov = marg.marginalCovariance(X(k)) if marg is not None else None
            out.append(
                _estimate(
                    t, result.atPose3(X(k)), result.atVector(V(k)), result.atConstantBias(B(k)), cov, ms / n, True
                )
            )
        return out

    # ------------------------------------------------------------------------------------------
    def _keyframes(self) -> list[tuple[float, np.ndarray, np.ndarray]]:
        nv = sorted(self._nvbm, key=lambda m: m[0])
        out: list[tuple[float, np.ndarray, np.ndarray]] = []
        for m in nv:
            if out and (m[0] <= out[-1][0] or m[0] - out[-1][0] < self.config.keyframe_min_dt_s - _KEYFRAME_DT_SLACK_S):
                continue
            out.append(m)
        return out

    def _pnp_initial(self, kf):
        n = len(kf)
        R = np.zeros((n, 3, 3))
        p = np.zeros((n, 3))
        have = np.zeros(n, bool)
        prior, t_prior = None, -math.inf
        for k, (t, ids, uv) in enumerate(kf):
            if ids.size < self.config.min_landmarks_init:
                continue
            sol = self._pnp.solve(ids, uv, prior=prior if t - t_prior < 0.5 else None)
            if sol is None:
                continue
            R[k], p[k], have[k] = sol.R_LB, sol.t_LB, True
            prior, t_prior = sol, t
        if not have.any():
            raise SmootherError(
                f"BatchSmoother.solve: no keyframe of {n} has a PnP solution "
                f"(need >= {self.config.min_landmarks_init} landmarks)"
            )
        first = int(np.argmax(have))
        ts = np.array([m[0] for m in kf])
        idx = np.flatnonzero(have)
        for ax in range(3):
            p[:, ax] = np.interp(ts, ts[idx], p[idx, ax])
        if idx.size > 1:
            from scipy.spatial.transform import Rotation, Slerp

            slerp = Slerp(ts[idx], Rotation.from_matrix(R[idx]))
            R = slerp(np.clip(ts, ts[idx[0]], ts[idx[-1]])).as_matrix()
        else:
            R[:] = R[idx[0]]
        v = _local_slope(ts, p, have, half_window_s=0.1)
        return R, p, v, first

    def _user_initial(self, kf, initial):
        n = len(kf)
        R, p, v = np.zeros((n, 3, 3)), np.zeros((n, 3)), np.zeros((n, 3))
        for k, (t, _, _) in enumerate(kf):
            try:
                Rk, pk, vk = initial(t)
                R[k], p[k], v[k] = np.asarray(Rk).reshape(3, 3), np.asarray(pk).reshape(3), np.asarray(vk).reshape(3)
            except (TypeError, ValueError):
                raise ValueError(
                    "BatchSmoother.solve: initial(t) must return (R_LB (3, 3), p_LB (3,), v_L (3,))"
                ) from None
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
            raise ValueError("BatchSmoother.solve: initial(t) returned non-finite values")
        # Re-orthonormalise (a filter's rotation may drift off SO(3) slightly).
        U, _, Vt = np.linalg.svd(R)
        R = U @ Vt
        return R, p, v


def _local_slope(ts: np.ndarray, p: np.ndarray, have: np.ndarray, half_window_s: float) -> np.ndarray:
    """(N, 3) least-squares slope of ``p`` over the ``have`` samples within ``±half_window_s`` of each time."""
    w = have.astype(np.float64)
    tc = ts - ts[0]  # conditioning
    c0 = np.concatenate(([0.0], np.cumsum(w)))
    c1 = np.concatenate(([0.0], np.cumsum(w * tc)))
    c2 = np.concatenate(([0.0], np.cumsum(w * tc * tc)))
    cp = np.vstack((np.zeros((1, 3)), np.cumsum(w[:, None] * p, axis=0)))
    ctp = np.vstack((np.zeros((1, 3)), np.cumsum((w * tc)[:, None] * p, axis=0)))
    lo = np.searchsorted(ts, ts - half_window_s, side="left")
    hi = np.searchsorted(ts, ts + half_window_s, side="right")
    n = c0[hi] - c0[lo]
    st, stt = c1[hi] - c1[lo], c2[hi] - c2[lo]
    sp, stp = cp[hi] - cp[lo], ctp[hi] - ctp[lo]
    den = n * stt - st * st
    with np.errstate(invalid="ignore", divide="ignore"):
        slope = (n[:, None] * stp - st[:, None] * sp) / den[:, None]
    slope[~(np.abs(den) > 1e-12) | (n < 3)] = 0.0
    return slope
