"""The smoother's parameters (:class:`SmootherConfig`), its output (:class:`SmootherEstimate`) and
its error (:class:`SmootherError`), shared by both forms."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nvbm.messages.checks import require_non_negative, require_positive
from nvbm.messages.errors import NvbmError

from ..geometry import quat_xyzw_from_R

ROBUST_KERNELS = ("huber", "cauchy", "none")
IMU_FACTORS = ("imu+between", "combined")
CALIBRATION_MODES = ("auto", "fixed", "online")


class SmootherError(NvbmError):
    """The smoother cannot produce an estimate (e.g. a batch with no keyframe PnP can initialise)."""


@dataclass(frozen=True)
class SmootherConfig:
    """Parameters of both smoother forms.

    Attributes:
        lag_s: fixed-lag window, seconds.
        marginalise_every_s: keyframes leave the window in blocks of this length (0: one at
            every update), so the lag is between ``lag_s`` and ``lag_s + marginalise_every_s``.
            Blocks are cheaper than one keyframe at every update, at the same accuracy
            (``bench/smoother.py --marginalise-every-s 0``).
        keyframe_min_dt_s: an NVBM closer than this to the last keyframe is skipped (0.01 s: a
            keyframe at every 10 ms NVBM window).
        sigma_px: standard deviation of one centroid coordinate, pixels. Several times the
            centroids' white spread: their errors are correlated from window to window
            (motor-vibration residue, slowly varying pixel quantisation on a calm platform, a weak
            geometry while few landmarks are in view), so 100 windows a second carry far less
            independent information than white noise would, and a smoother that believes them
            lets its biases swing. Chosen with ``imu_noise_scale`` and ``landmark_memory_s`` on
            simulated runs against the TDKF (docs/measurements.md).
        robust: m-estimator on the projection residuals: "cauchy" (default), "huber" or "none".
            Cauchy resists a centroid far off best at the same inlier accuracy
            (tests/backend/test_smoother.py, the outlier test).
        robust_k: kernel width in whitened units (times ``sigma_px`` in pixels). The kernel acts
            on the norm of the 2-D whitened residual (GTSAM's block reweighting), whose inlier
            95 % quantile is 2.45.
        imu_factor: "combined" (CombinedImuFactor, default) or "imu+between" (ImuFactor +
            BetweenFactorConstantBias): same estimates, the combined factor is cheaper
            (``bench/smoother.py --imu-factor imu+between``). DESIGN's warning that the combined
            factor at 100 Hz can make the system indeterminant holds for both forms alike, and
            only at start-up, which the Levenberg-Marquardt warm-up removes.
        imu_noise_scale: multiplies the rig's accelerometer and gyro noise densities in the
            preintegration: what the samples really carry beyond the datasheet. Motor vibration
            at 20-60 Hz is sampled only 3-10 times a period at 200 Hz, and the preintegration's
            piecewise interpolation of it errs by an order of magnitude more than the datasheet
            gyro noise over a 10 ms keyframe interval.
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
            ``backend/smoother/warmup.py``).
        compute_covariance: compute the marginal pose covariance at every keyframe.
        cov_refresh_keyframes: velocity/bias marginals (used only to re-seed after a failure)
            are refreshed every this many keyframes.
        landmark_memory_s: how long a set of landmark variables keeps learning (0: for ever).
            Landmarks are variables held by their surveyed positions (``position_sigma_m``); the
            projections also inform them, and 100 windows a second of centroids whose errors are
            correlated over seconds teach them a map that is confidently wrong and then biases
            every later pose (a weak 4-landmark geometry at take-off leaves a depth bias for the
            rest of the run, which the TDKF, keeping the survey, does not have). So the learning
            is bounded: time is cut into segments of ``landmark_memory_s`` and each segment has
            its own landmark variables, from the survey priors, in both forms. In the fixed-lag
            form the current segment's variables are re-stamped at every update (never
            marginalised while in use); a finished segment's leave the window with the keyframes
            that saw them (``stats["landmark_segments"]``).
        defer_marginalisation: a keyframe's update leaves the marginalisation of old keyframes to
            :meth:`FixedLagSmoother.maintain` (run after the estimate is used, or at the next
            NVBM): for the update the lag is one block longer, so its estimate is out before the
            block leaves. Same estimates (tests). maintain() also keeps the Bayes tree in time
            order (``backend/smoother/ordering.py``), so that the block that leaves is a set of
            leaves and costs next to nothing; the keyframe update plus it then fits within the
            10 ms between windows (``bench/smoother.py``).
        max_keyframe_gap_s: longer than this without a keyframe (no NVBM arrived), the
            fixed-lag smoother re-initialises from PnP instead of bridging the gap with the IMU.
        batch_max_iterations, batch_relative_tol: Levenberg-Marquardt stopping rule (batch).
        batch_covariance: compute per-keyframe pose marginals after the batch solve (costly on
            long recordings).
        calibration: "auto" (default: online iff the rig declares ``[uncertainty]``), "fixed"
            (the rig's values as they are: today's factors bit for bit) or "online" (the declared
            calibration parameters and a persistent landmark map are variables;
            ``backend/smoother/calibration.py``).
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
    calibration: str = "auto"

    def __post_init__(self) -> None:
        positive = (
            "lag_s", "sigma_px", "robust_k", "bias_rw_scale", "imu_noise_scale", "integration_sigma",
            "prior_sigma_bias_acc", "prior_sigma_bias_gyro", "init_sigma_rot_rad",
            "init_sigma_pos_m", "init_sigma_vel_mps", "relinearize_threshold",
            "max_keyframe_gap_s", "batch_relative_tol",
        )
        require_positive("SmootherConfig", **{n: getattr(self, n) for n in positive})
        require_non_negative("SmootherConfig", **{n: getattr(self, n) for n in
                                                  ("keyframe_min_dt_s", "marginalise_every_s", "landmark_memory_s")})
        for name in ("compute_covariance", "batch_covariance", "defer_marginalisation"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"SmootherConfig.{name}: expected True or False, got {getattr(self, name)!r}")
        if self.robust not in ROBUST_KERNELS:
            raise ValueError(f"SmootherConfig.robust: expected one of {ROBUST_KERNELS}, got {self.robust!r}")
        if self.calibration not in CALIBRATION_MODES:
            raise ValueError(
                f"SmootherConfig.calibration: expected one of {CALIBRATION_MODES}, got {self.calibration!r}"
            )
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
