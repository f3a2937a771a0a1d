"""What both smoother forms build their graphs from: input checks, IMU integration, the factors
(:class:`Factors`) and the conversion of a solution to a :class:`SmootherEstimate`.

Factors:

* IMU between consecutive keyframes: preintegrated ``CombinedImuFactor`` (``imu_factor=
  "combined"``, the default) or ``ImuFactor`` + ``BetweenFactorConstantBias`` (``"imu+between"``).
  The preintegration params (the rig's gravity ``rig.imu.gravity_L``: ``[0, 0, -g]`` for a level
  rover, as ``MakeSharedU`` builds it; the rig's noise densities and bias random walks) are built
  once.
* Gravity's direction in L as a variable: when the calibration is online (``SmootherConfig.
  calibration``) and the rig declares ``[uncertainty] gravity_tilt_deg``, the IMU factors are
  GTSAM's ``CombinedImuFactorWithGravityDirection`` / ``ImuFactorWithGravityDirection`` on one
  ``Unit3`` variable :data:`GRAVITY_KEY` (the gravity vector is ``g`` times it; the preintegrated
  deltas do not depend on gravity, so the same params serve), under a ``PriorFactorUnit3`` at the
  rig's direction with sigma ``gravity_tilt_deg`` on each of its two tangent axes. A rover on a
  slope the rig does not know of otherwise makes every IMU factor pull the attitude and the
  velocity towards the wrong vertical (a 5 deg tilt is 0.85 m/s² of unmodelled acceleration).
* ``GenericProjectionFactorCal3_S2`` of every landmark centroid of the NVBM (undistorted pinhole
  pixels), camera-IMU extrinsic as ``body_P_sensor = T_BC``, isotropic ``sigma_px`` under a robust
  m-estimator (Cauchy by default, or Huber) applied to the whitened 2-D residual norm.
* ``PriorFactorPoint3`` on every landmark variable ``L(id)`` of a landmark-memory segment, with the
  rig's ``position_sigma_m`` (DESIGN: tight priors, not ``NonlinearEquality``, which makes Cholesky
  fail).

IMU integration: sample values are linearly interpolated between samples and each segment
integrated with its midpoint value; past the newest sample the value is held (also across an IMU
dropout). The keyframe at ``t_k`` therefore splits the IMU interval exactly at ``t_k``.
"""

from __future__ import annotations

import bisect
import math
from typing import TYPE_CHECKING, Sequence

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, G, L, V, X

from nvbm.messages.rig import Rig

from ..pnp import PnpSolver
from .calibration import OBSERVED_RATIO, calibration_online
from .config import SmootherConfig, SmootherEstimate

if TYPE_CHECKING:
    from nvbm.messages.calibration import Calibration

#: Slack on ``keyframe_min_dt_s`` so that NVBM windows exactly 10 ms apart are never skipped.
KEYFRAME_DT_SLACK_S = 1e-4
#: The gravity-direction variable (``Unit3``, in L), when it is estimated (:attr:`Factors.estimate_gravity`).
GRAVITY_KEY = G(0)
#: Exceptions GTSAM raises from a failed update (IndeterminantLinearSystemException,
#: CheiralityException, marginalisation of a missing key, ValuesKeyDoesNotExist ...).
GTSAM_ERRORS = (RuntimeError, ValueError, IndexError, KeyError)


def check_imu(t_s, accel_B, gyro_B) -> tuple[float, np.ndarray, np.ndarray] | None:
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


def check_nvbm(t_s, landmark_ids, uv_undist) -> tuple[float, np.ndarray, np.ndarray]:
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


def insert_state(values: gtsam.Values, k: int, pose: gtsam.Pose3, v, bias: gtsam.imuBias.ConstantBias) -> None:
    """Insert keyframe ``k``'s ``X``, ``V``, ``B``. The pose and bias by overload name: pybind tries
    ``Values.insert``'s ~46 overloads in order, so by position a ``ConstantBias`` (the 44th) costs
    several times what it does by name (a vector, the 2nd, is as cheap either way)."""
    if _NAMED_INSERT:
        values.insert(j=X(k), pose3=pose)
        values.insert(V(k), v)
        values.insert(j=B(k), constant_bias=bias)
    else:
        values.insert(X(k), pose)
        values.insert(V(k), v)
        values.insert(B(k), bias)


def finite(*arrays: np.ndarray) -> bool:
    """Every element of the arrays finite: one sum each (a NaN or inf anywhere makes it non-finite;
    only sums past ~1e308 of finite values would be refused) instead of an array of flags each."""
    return all(math.isfinite(float(np.add.reduce(a, axis=None))) for a in arrays)


def imu_segments(ts: Sequence[float], acc: Sequence[np.ndarray], gyro: Sequence[np.ndarray],
                 t0: float, t1: float) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """Piecewise-constant IMU values to integrate over ``[t0, t1]``.

    Args:
        ts: (M,) sorted sample times, s, as a list of floats; acc, gyro: the M samples, (3,)
            arrays (m/s², rad/s).
    Returns:
        ``[(dt, acc, gyro), ...]``: the interval split at the samples inside it, each segment with
        the linearly interpolated value at its midpoint (held beyond the samples). The values are
        ``np.interp``'s bit for bit (its formula ``(f1 - f0) / (x1 - x0) * (x - x0) + f0``; tested):
        per keyframe there are only a few samples, which plain Python on lists handles faster than
        numpy's per-call overhead.
    """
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


def common_parts(who: str, rig: Rig, config: SmootherConfig):
    """What both forms are built on: the checked config, the factors and the PnP initialiser."""
    if not isinstance(config, SmootherConfig):
        raise ValueError(f"{who}: config must be a SmootherConfig, got {type(config).__name__}")
    pnp = PnpSolver(rig, sigma_px=max(config.sigma_px, 0.5), min_points=config.min_landmarks_init)
    return rig, config, Factors(rig, config), pnp


class Factors:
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
        self.gravity_direction_L = np.asarray(rig.imu.gravity_direction_L, dtype=np.float64)
        tilt = rig.uncertainty.gravity_tilt_deg
        self.gravity_tilt_deg = tilt
        #: gravity's direction is the variable GRAVITY_KEY (module docstring)
        self.estimate_gravity = tilt is not None and calibration_online(rig, cfg.calibration)
        self.gravity_noise = (
            gtsam.noiseModel.Isotropic.Sigma(2, math.radians(tilt)) if self.estimate_gravity else None
        )

        imu = rig.imu
        self.combined = cfg.imu_factor == "combined"
        self.acc_rw = imu.accel_random_walk * cfg.bias_rw_scale
        self.gyro_rw = imu.gyro_random_walk * cfg.bias_rw_scale
        if self.combined:
            if imu.level:
                p = gtsam.PreintegrationCombinedParams.MakeSharedU(imu.gravity)  # gravity [0, 0, -g] in L
            else:
                p = gtsam.PreintegrationCombinedParams(self.gravity_L)
            p.setBiasAccCovariance(np.eye(3) * self.acc_rw**2)
            p.setBiasOmegaCovariance(np.eye(3) * self.gyro_rw**2)
        elif imu.level:
            p = gtsam.PreintegrationParams.MakeSharedU(imu.gravity)
        else:
            p = gtsam.PreintegrationParams(self.gravity_L)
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
            if self.estimate_gravity:
                graph.add(gtsam.CombinedImuFactorWithGravityDirection(
                    X(i), V(i), X(j), V(j), B(i), B(j), GRAVITY_KEY, pim))
            else:
                graph.add(gtsam.CombinedImuFactor(X(i), V(i), X(j), V(j), B(i), B(j), pim))
            return
        if self.estimate_gravity:
            graph.add(gtsam.ImuFactorWithGravityDirection(X(i), V(i), X(j), V(j), B(i), GRAVITY_KEY, pim))
        else:
            graph.add(gtsam.ImuFactor(X(i), V(i), X(j), V(j), B(i), pim))
        dt = max(pim.deltaTij(), 1e-6)
        sig = np.r_[np.full(3, self.acc_rw), np.full(3, self.gyro_rw)] * math.sqrt(dt)  # random walk over dt
        graph.add(gtsam.BetweenFactorConstantBias(B(i), B(j), self.zero_bias, gtsam.noiseModel.Diagonal.Sigmas(sig)))

    def integrate(self, pim, ts: Sequence[float], acc: Sequence[np.ndarray], gyro: Sequence[np.ndarray],
                  t0: float, t1: float) -> None:
        """Integrate ``[t0, t1]`` of the samples (lists, see :func:`imu_segments`) into ``pim``."""
        for dt, ai, wi in imu_segments(ts, acc, gyro, t0, t1):
            if dt > 0.0:
                pim.integrateMeasurement(ai, wi, dt)

    def hover_sample(self, R_LB: np.ndarray, gravity_L: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Specific force and rate of a body at rest, for intervals with no IMU sample at all
        (``gravity_L``: the current estimate of gravity in L; default the rig's)."""
        g = self.gravity_L if gravity_L is None else gravity_L
        return R_LB.T @ (-g), np.zeros(3)

    def gravity_prior(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                      direction_L: np.ndarray | None = None, noise=None) -> None:
        """The gravity-direction variable (when estimated) under its prior: the rig's direction
        with sigma ``gravity_tilt_deg`` by default, or ``direction_L`` under ``noise`` (a re-seed)."""
        if not self.estimate_gravity:
            return
        d = gtsam.Unit3(self.gravity_direction_L if direction_L is None else np.asarray(direction_L, dtype=np.float64))
        graph.add(gtsam.PriorFactorUnit3(GRAVITY_KEY, d, self.gravity_noise if noise is None else noise))
        values.insert(GRAVITY_KEY, d)

    def gravity_keys(self) -> list[int]:
        """The calibration keys of gravity: ``[GRAVITY_KEY]`` when estimated, else none."""
        return [GRAVITY_KEY] if self.estimate_gravity else []

    def predict(self, pim, nav: gtsam.NavState, bias: gtsam.imuBias.ConstantBias,
                gravity_L: np.ndarray | None = None) -> gtsam.NavState:
        """``pim.predict`` under gravity ``gravity_L`` (default: the params', the rig's). Gravity
        enters the prediction linearly (``v += g dt``, ``p += g dt²/2``), so a different gravity is
        a correction of the params' prediction."""
        out = pim.predict(nav, bias)
        if gravity_L is None:
            return out
        dg = np.asarray(gravity_L, dtype=np.float64) - self.gravity_L
        dt = pim.deltaTij()
        return gtsam.NavState(out.attitude(), out.position() + 0.5 * dt * dt * dg, out.velocity() + dt * dg)


def gravity_posterior(cal, f: "Factors", values: gtsam.Values, marginals) -> "Calibration":
    """``cal`` with the estimated gravity direction (when :attr:`Factors.estimate_gravity`) from
    ``values`` and its posterior sigma (the larger axis of the ``Unit3`` marginal, degrees) from
    ``marginals`` (anything with ``marginalCovariance(key)``; ``None``: the declared sigma)."""
    if not f.estimate_gravity:
        return cal
    from dataclasses import replace

    d = np.asarray(values.atUnit3(GRAVITY_KEY).point3(), dtype=np.float64)
    sigma = cal.sigma
    if marginals is not None:
        c = np.asarray(marginals.marginalCovariance(GRAVITY_KEY), dtype=np.float64)
        sigma = replace(sigma, gravity_tilt_deg=math.degrees(math.sqrt(max(np.linalg.eigvalsh(0.5 * (c + c.T))))))
    observed = tuple(n for n in cal.observed if n != "gravity_tilt_deg")
    if sigma.gravity_tilt_deg < OBSERVED_RATIO * f.gravity_tilt_deg:
        observed += ("gravity_tilt_deg",)
    return replace(cal, gravity_direction_L=d, sigma=sigma, observed=observed)


def _cov_left_L(R_LB: np.ndarray, cov_body: np.ndarray) -> np.ndarray:
    """GTSAM Pose3 covariance (body ``[ω, ν]``, ``T = T̂ Exp(ξ)``) -> ``[δθ_L, δp_L]``."""
    J = np.zeros((6, 6))
    J[:3, :3] = R_LB  # δθ_L = R ω
    J[3:, 3:] = R_LB  # δp_L = R ν (first order)
    c = J @ cov_body @ J.T
    return 0.5 * (c + c.T)


def to_estimate(t_s, pose: gtsam.Pose3, v, bias: gtsam.imuBias.ConstantBias, cov, ms, keyframe) -> SmootherEstimate:
    """A :class:`SmootherEstimate` from GTSAM's values (``cov``: the pose marginal, body tangent)."""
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
