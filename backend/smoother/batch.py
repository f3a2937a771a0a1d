"""The offline smoother: the fixed-lag smoother's factors over a whole recording, solved by
Levenberg-Marquardt, initialised from PnP per keyframe (DESIGN: not from dead reckoning) or from a
caller's trajectory."""

from __future__ import annotations

import bisect
import math
from dataclasses import replace
from typing import Callable

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from nvbm.messages.calibration import Calibration
from nvbm.messages.profiling import Profiler, no_profile
from nvbm.messages.camera import undistort_pixels
from nvbm.messages.rig import Rig, Uncertainty

from .calibration import MAP_CORRELATION_S, MAP_STRIDE_S, MAP_TWO_STAGE, calibration_variables, scaled_px_noise
from .config import SmootherConfig, SmootherError, SmootherEstimate
from .relative import BATCH_RELINEARISE, relative_imu
from .factors import (
    GRAVITY_KEY, GTSAM_ERRORS, KEYFRAME_DT_SLACK_S, Factors, check_imu, check_nvbm, common_parts, gravity_posterior,
    insert_state, to_estimate,
)
from .timing import Timed

#: The pose stage's landmark priors (two-stage solve): the survey's (False) or the map the
#: calibration stage learned, at its posterior sigmas (True). The learned map's shape is better
#: than a 2 mm survey's, but the pose stage placed on it was worse on an exact survey (its shape
#: is then only the centroids' correlated errors) and on one of two miscalibrated draws
#: (simulated 10 s paper-square flights, docs/measurements.md); the refined intrinsics, mount and
#: clock are used either way, and :meth:`BatchSmoother.calibration` reports the learned map.
POSE_STAGE_LEARNED_MAP = False


class BatchSmoother:
    """Offline smoother: the fixed-lag factors over a whole recording, solved by Levenberg-Marquardt.

    :meth:`add_imu` / :meth:`add_nvbm` take the same inputs as :class:`FixedLagSmoother` and only
    accumulate (they return ``None``); :meth:`solve` builds and optimises the graph. ``profiler``:
    as for :class:`FixedLagSmoother` (block ``smoother_batch``).

    With calibration variables (``config.calibration``, ``backend/smoother/calibration.py``) the
    solve has two stages (``MAP_TWO_STAGE``): a calibration solve -- the declared intrinsics,
    camera-IMU pose and one persistent landmark map with a trajectory on keyframes
    ``MAP_STRIDE_S`` apart, each projection counted as ``1 / MAP_CORRELATION_S`` independent views
    per second (the centroid errors' correlation), the clock offset by its profile -- then the
    pose solve, the fixed form's graph on the rig the first stage refined (its trajectory the
    initial one; the survey's landmarks unless ``POSE_STAGE_LEARNED_MAP``). :meth:`calibration` reads the calibration solve's posterior; the estimates are
    the pose solve's. With ``MAP_TWO_STAGE`` off, one graph holds everything at the full rate.
    """

    def __init__(self, rig: Rig, config: SmootherConfig = SmootherConfig(), *, profiler: Profiler | None = None,
                 rover=None):
        self.rig, self.config, self._f, self._pnp = common_parts("BatchSmoother", rig, config)
        self._profile = profiler or no_profile
        # a moving rover (``relative.py``; None: a static rover, L inertial, the factors as they are)
        self._rel = relative_imu(self._f, rover)
        self._cal = calibration_variables(self.rig, self.config.calibration, clock_variable=False)
        self._clock: tuple[float, float] | None = None  # (delta, sigma) of the clock profile
        self._posterior: tuple | None = None  # (graph, values) of the last solve, for calibration()
        self._gravity_stage: tuple | None = None  # two-stage solves: (factors, graph, values, marginals) of the pose stage
        self._imu: list[tuple[float, np.ndarray, np.ndarray]] = []
        self._nvbm: list[tuple[float, np.ndarray, np.ndarray]] = []
        self.stats: dict = {"keyframes": 0, "rows_rejected": 0, "imu_rejected": 0, "iterations": 0,
                            "error_initial": math.nan, "error_final": math.nan, "solve_ms": math.nan}
        #: gravity's direction in L: the rig's, or the solve's estimate when it is estimated (factors.py)
        self.gravity_direction_L = self._f.gravity_direction_L.copy()

    def add_imu(self, t_s: float, accel_B: np.ndarray, gyro_B: np.ndarray) -> None:
        """Accumulate one IMU sample (m/s², rad/s in B, camera clock)."""
        s = check_imu(t_s, accel_B, gyro_B)
        if s is None:
            self.stats["imu_rejected"] += 1
            return None
        self._imu.append(s)
        return None

    def add_nvbm(self, t_s: float, landmark_ids: np.ndarray, uv_undist: np.ndarray) -> None:
        """Accumulate one NVBM window (ids (N,), undistorted centroids (N, 2) px at ``t_s``)."""
        t, ids, uv = check_nvbm(t_s, landmark_ids, uv_undist)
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
        with Timed(self._profile("smoother_batch")) as tm:
            kf, result, marg = self._solve(initial, progress)
        ms = tm.ms
        self.stats["solve_ms"] = ms
        n = len(kf)
        out = []
        for k, (t, _, _) in enumerate(kf):
            cov = marg.marginalCovariance(X(k)) if marg is not None else None
            out.append(
                to_estimate(
                    t, result.atPose3(X(k)), result.atVector(V(k)), result.atConstantBias(B(k)), cov, ms / n, True
                )
            )
        return out

    # ------------------------------------------------------------------------------------------
    def _solve(self, initial, progress) -> tuple[list, gtsam.Values, gtsam.Marginals | None]:
        """:meth:`solve` up to the optimised values: (keyframes, values, marginals or ``None``)."""
        cfg, f = self.config, self._f
        self._gravity_stage = None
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
            imu_t = imu_t.tolist()  # lists: a keyframe's few samples are cheaper in Python (imu_segments)
            imu_a = [self._imu[i][1] for i in order]
            imu_w = [self._imu[i][2] for i in order]
        else:
            imu_t = None

        cal = self._cal
        zs = [cal.measurement(uv) for _, _, uv in kf] if cal is not None else None

        def build(delta: float, start: gtsam.Values | None, f=f, cal=cal, kf=kf, zs=zs, R0=R0, p0=p0, v0=v0,
                  px_noise=None, lin=None):
            """The graph (and initial values, ``start``'s when given) with the IMU on the rig's
            clock shifted by ``delta`` s (the clock-offset correction); ``f``, ``cal``: the
            factors and calibration variables (default: this smoother's), ``kf``, ``zs``, ``R0``,
            ``p0``, ``v0``: the keyframes, their measurements and initial states, ``px_noise``:
            the projections' noise with calibration variables (default ``f.px_noise``), ``lin``:
            the trajectory ``(R, p, v)`` a moving rover's IMU factors are linearised at (default
            the initial one)."""
            px_noise = f.px_noise if px_noise is None else px_noise
            graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
            shifted = imu_t if imu_t is None or delta == 0.0 else [x + delta for x in imu_t]
            mem = f.cfg.landmark_memory_s
            segments: set[int] = set()  # landmark-memory segments with their own landmark variables
            if cal is not None:
                cal.add_priors(graph, values)
            graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(gtsam.Rot3(R0[0]), p0[0]), f.init_pose_noise))
            graph.add(gtsam.PriorFactorVector(V(0), v0[0], f.init_vel_noise))
            graph.add(gtsam.PriorFactorConstantBias(B(0), f.zero_bias, f.init_bias_noise))
            f.gravity_prior(graph, values)
            for k, (t, ids, uv) in enumerate(kf):
                insert_state(values, k, gtsam.Pose3(gtsam.Rot3(R0[k]), p0[k]), v0[k], f.zero_bias)
                seg = int((t - kf[0][0]) // mem) if mem > 0 else 0
                if cal is not None:
                    seg = cal.landmark_segment(seg)
                if seg not in segments:
                    segments.add(seg)
                    f.landmark_priors(graph, values, seg)
                if cal is None:
                    f.projections(graph, k, ids, uv, seg)
                else:
                    for i, z in zip(ids.tolist(), zs[k]):
                        graph.add(cal.projection(z, px_noise, X(k), f.lm_key(i, seg)))
                if k == 0:
                    continue
                pim = f.new_pim(f.zero_bias)
                t_prev = kf[k - 1][0]
                if shifted is None:
                    a, w = f.hover_sample(R0[k - 1])
                    f.integrate(pim, [t_prev], [a], [w], t_prev, t)
                else:
                    lo = max(bisect.bisect_right(shifted, t_prev) - 1, 0)
                    hi = bisect.bisect_left(shifted, t) + 1
                    if self._rel is not None:  # a moving rover (relative.py)
                        Rl, pl, vl = (R0, p0, v0) if lin is None else lin
                        pim = self._rel.pim(f.zero_bias, shifted[lo:hi], imu_a[lo:hi], imu_w[lo:hi], t_prev, t,
                                            Rl[k - 1], pl[k - 1], vl[k - 1])
                    else:
                        f.integrate(pim, shifted[lo:hi], imu_a[lo:hi], imu_w[lo:hi], t_prev, t)
                f.imu(graph, k - 1, k, pim)
            return graph, (values if start is None else start)

        try:
            if cal is not None and MAP_TWO_STAGE:
                return self._solve_two_stage(build, kf, zs, R0, p0, v0, progress)
            graph, values = build(0.0, None)
            result, err, it = self._optimise(graph, values, progress)
            self.stats["error_initial"] = self._error_initial
            if self._rel is not None:  # a moving rover: the IMU factors relinearised at the solution
                for _ in range(BATCH_RELINEARISE):
                    graph, _ = build(0.0, result, lin=_trajectory(result, n))
                    result, err, it = self._optimise(graph, result, progress)
            self._clock = None
            if cal is not None and cal.clock:
                graph, result, err, it = self._clock_profile(build, graph, result, err, progress)
            marg = gtsam.Marginals(graph, result) if cfg.batch_covariance else None
        except GTSAM_ERRORS as exc:
            raise SmootherError(f"BatchSmoother.solve: optimisation failed over {n} keyframes: {exc}") from None
        self._posterior = (graph, result, marg, kf[-1][0])
        self.stats.update(keyframes=n, iterations=it, error_final=err)
        if f.estimate_gravity:
            self.gravity_direction_L = np.asarray(result.atUnit3(GRAVITY_KEY).point3(), dtype=np.float64)
        return kf, result, marg

    def _solve_two_stage(self, build, kf, zs, R0, p0, v0, progress):
        """The calibration solve, then the pose solve (see :data:`MAP_TWO_STAGE`): (keyframes,
        values, marginals or ``None``) of the pose solve; the calibration solve's posterior is
        what :meth:`calibration` reads."""
        cfg, cal = self.config, self._cal
        # Stage 1: keyframes at least MAP_STRIDE_S apart, the projections' information divided by
        # the centroid errors' correlation length in those keyframes.
        ts = np.array([t for t, _, _ in kf])
        pick = [0]
        for k in range(1, len(kf)):
            if ts[k] - ts[pick[-1]] >= MAP_STRIDE_S - KEYFRAME_DT_SLACK_S:
                pick.append(k)
        dt = float(np.median(np.diff(ts[pick]))) if len(pick) > 1 else MAP_CORRELATION_S
        scale = math.sqrt(max(1.0, MAP_CORRELATION_S / dt))
        noise = scaled_px_noise(cfg, scale)
        sub = dict(kf=[kf[k] for k in pick], zs=[zs[k] for k in pick], R0=R0[pick], p0=p0[pick], v0=v0[pick],
                   px_noise=noise)
        build1 = lambda delta, start: build(delta, start, **sub)  # noqa: E731
        graph, values = build1(0.0, None)
        result, err, _ = self._optimise(graph, values, progress)
        self.stats["error_initial"] = self._error_initial
        self._clock = None
        if cal.clock:
            graph, result, err, _ = self._clock_profile(build1, graph, result, err, progress)
        marg1 = gtsam.Marginals(graph, result)
        cal1 = cal.calibration(result, marg1, self._f.lm_keys(0), version=1, t_s=kf[-1][0], clock=self._clock)
        self._posterior = (graph, result, marg1, kf[-1][0])
        # Stage 2: today's fixed graph (landmark-memory segments) on the refined rig, the IMU on
        # the refined clock; initial states from stage 1, interpolated.
        # The pose stage keeps estimating gravity's direction (from the rig's prior, on every keyframe:
        # the calibration stage's 20 Hz subset finds it less well) when the tilt is declared.
        tilt = self.rig.uncertainty.gravity_tilt_deg if self._f.estimate_gravity else None
        rig2 = replace(cal1.apply(self.rig, with_sigmas=True), imu=self.rig.imu,
                       uncertainty=Uncertainty(gravity_tilt_deg=tilt))
        if not POSE_STAGE_LEARNED_MAP:
            rig2 = replace(rig2, landmarks=self.rig.landmarks)
        f2 = Factors(rig2, replace(cfg, calibration="fixed" if tilt is None else "online"))
        if cal.distorted:
            uv2 = [undistort_pixels(rig2.camera, z) for z in zs]
        else:
            uv2 = [np.asarray(uv, np.float64) for _, _, uv in kf]
        kf2 = [(t, ids, uv) for (t, ids, _), uv in zip(kf, uv2)]
        R1 = np.array([result.atPose3(X(j)).rotation().matrix() for j in range(len(pick))])
        P1 = np.array([np.asarray(result.atPose3(X(j)).translation()) for j in range(len(pick))])
        V1 = np.array([np.asarray(result.atVector(V(j))) for j in range(len(pick))])
        from scipy.spatial.transform import Rotation, Slerp

        tp = ts[pick]
        tc = np.clip(ts, tp[0], tp[-1])
        R2 = Slerp(tp, Rotation.from_matrix(R1))(tc).as_matrix() if len(pick) > 1 else np.repeat(R1, len(kf), 0)
        P2 = np.stack([np.interp(ts, tp, P1[:, a]) for a in range(3)], -1)
        V2 = np.stack([np.interp(ts, tp, V1[:, a]) for a in range(3)], -1)
        delta = self._clock[0] if self._clock is not None else 0.0
        graph2, values2 = build(delta, None, f=f2, cal=None, kf=kf2, zs=None, R0=R2, p0=P2, v0=V2)
        result2, err2, it2 = self._optimise(graph2, values2, progress)
        marg2 = gtsam.Marginals(graph2, result2) if cfg.batch_covariance else None
        if f2.estimate_gravity:
            self.gravity_direction_L = np.asarray(result2.atUnit3(GRAVITY_KEY).point3(), dtype=np.float64)
            self._gravity_stage = (f2, graph2, result2, marg2)
        self.stats.update(keyframes=len(kf), iterations=it2, error_final=err2, calibration_error_final=err,
                          calibration_keyframes=len(pick))
        return kf, result2, marg2

    def _optimise(self, graph, values, progress) -> tuple[gtsam.Values, float, int]:
        """Levenberg-Marquardt to convergence: (values, final error, iterations)."""
        cfg = self.config
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(cfg.batch_max_iterations)
        params.setRelativeErrorTol(cfg.batch_relative_tol)
        params.setAbsoluteErrorTol(0.0)
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        err = opt.error()
        self._error_initial = err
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
        return opt.values(), err, it

    def _clock_profile(self, build, graph, result, err, progress):
        """The clock offset by its profile likelihood: the graph re-solved with the IMU clock
        shifted by ``±σ`` (the declared sigma), a parabola through the three minima plus the
        prior ``(δ/σ)²/2`` gives ``δ`` (within ``±3σ``) and its posterior sigma (the curvature),
        and the graph is solved once more at ``δ``. Each solve starts from the previous one."""
        s0 = float(self.rig.uncertainty.time_offset_s)
        errs = {0.0: err}
        for d in (-s0, s0):
            g, v = build(d, result)
            errs[d] = self._optimise(g, v, progress)[1]
        x = np.array(sorted(errs))
        y = np.array([errs[d] for d in x]) + 0.5 * (x / s0) ** 2
        a, b, _ = np.polyfit(x, y, 2)
        if a > 0:
            delta, sigma = float(np.clip(-b / (2.0 * a), -3.0 * s0, 3.0 * s0)), float(1.0 / math.sqrt(2.0 * a))
        else:  # flat or concave: the data say nothing, keep the prior
            delta, sigma = 0.0, s0
        self._clock = (delta, min(sigma, s0))
        if delta == 0.0:
            return graph, result, err, 0
        graph, v = build(delta, result)
        result, err, it = self._optimise(graph, v, progress)
        return graph, result, err, it

    def calibration(self) -> Calibration:
        """The calibration after :meth:`solve`: the posterior values and marginal sigmas of the
        calibration variables and the landmark map (version 1, at the last keyframe's time), or
        the rig's own (:meth:`Calibration.from_rig`) when calibration is fixed.

        Raises:
            SmootherError: calibration is online and :meth:`solve` has not run.
        """
        if self._cal is None:
            return Calibration.from_rig(self.rig)
        if self._posterior is None:
            raise SmootherError("BatchSmoother.calibration: call solve() first")
        graph, result, marg, t_last = self._posterior
        try:
            marg = marg or gtsam.Marginals(graph, result)
        except GTSAM_ERRORS as exc:
            raise SmootherError(f"BatchSmoother.calibration: marginals failed: {exc}") from None
        cal = self._cal.calibration(result, marg, self._f.lm_keys(0), version=1, t_s=t_last, clock=self._clock)
        if self._gravity_stage is not None:  # two stages: gravity's direction from the pose stage
            f2, graph2, result2, marg2 = self._gravity_stage
            try:
                marg2 = marg2 or gtsam.Marginals(graph2, result2)
            except GTSAM_ERRORS as exc:
                raise SmootherError(f"BatchSmoother.calibration: marginals failed: {exc}") from None
            return gravity_posterior(cal, f2, result2, marg2)
        return gravity_posterior(cal, self._f, result, marg)

    # ------------------------------------------------------------------------------------------
    def _keyframes(self) -> list[tuple[float, np.ndarray, np.ndarray]]:
        nv = sorted(self._nvbm, key=lambda m: m[0])
        out: list[tuple[float, np.ndarray, np.ndarray]] = []
        for m in nv:
            if out and (m[0] <= out[-1][0] or m[0] - out[-1][0] < self.config.keyframe_min_dt_s - KEYFRAME_DT_SLACK_S):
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


def _trajectory(values: gtsam.Values, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keyframes ``0..n-1``'s ``(R_LB (n, 3, 3), p (n, 3), v (n, 3))`` in ``values``."""
    poses = [values.atPose3(X(k)) for k in range(n)]
    return (np.array([q.rotation().matrix() for q in poses]), np.array([np.asarray(q.translation()) for q in poses]),
            np.array([np.asarray(values.atVector(V(k))) for k in range(n)]))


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
