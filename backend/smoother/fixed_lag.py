"""The real-time smoother: GTSAM ``IncrementalFixedLagSmoother`` (iSAM2) over ``lag_s``.

Every new key is stamped; the current landmark keys (and the calibration keys: gravity's
direction, ``factors.py``) are *re-stamped at every update* so that they are never marginalised
while in use (DESIGN: otherwise the next projection factor refers to a
marginalised key and the update fails); those of a finished landmark-memory segment are no longer
used and leave the window with the keyframes that observed them. Keyframe keys are stamped on a
``marginalise_every_s`` grid so that old keyframes are marginalised in blocks, and the
marginalisation is deferred to :meth:`FixedLagSmoother.maintain`, which keeps the Bayes tree in
time order (``ordering.py``). The first ``warmup_keyframes`` are solved by Levenberg-Marquardt and
then handed to iSAM2 (``warmup.py``). A GTSAM failure re-seeds a fresh smoother from the last
estimate and its marginal covariances (``stats["reseeds"]``); if even that fails the smoother
re-initialises from PnP (``stats["resets"]``). Cost per update is bounded: no Python work grows
with history (``bench/smoother.py``).

Online calibration (``SmootherConfig.calibration``; ``calibration.py``): the calibration variables
-- the camera mount, gravity's direction (``factors.py``), and optionally the intrinsics
(``ESTIMATE_INTRINSICS``) and one persistent landmark map (``PERSISTENT_MAP``) -- are variables
of the iSAM2 window itself, re-stamped at every update like the current landmarks, so never
marginalised; what leaves the window as old keyframes are marginalised is kept in the marginal
factor on them, so their posterior accumulates over the whole flight at no growing cost. Why
not a low-rate estimator (a sliding-window batch every second whose values the fixed-lag uses as
constants): its solve (hundreds of keyframes by Levenberg-Marquardt) would run in the same
thread as the 100 Hz updates, one blocked update a second, and its posterior would reach the
poses only after it; in the window the calibration corrects the current pose at once and costs
a few more dense columns in the top of the Bayes tree. The intrinsics relinearise only past
0.5 px (``_thresholds``): a projection is linear in them, and relinearising them relinearises
every projection of the window. Not estimated here: the intrinsics (``ESTIMATE_INTRINSICS``):
at 4-7 m the focal length trades with range and map scale, and on the simulated pipeline's
centroids (errors correlated over seconds) the window's estimate drifted -- on an exact rig with
the table declared it moved 0.13 % and the fixed-lag's error grew from 0.84 to 4.6 mm; the clock offset -- on a subset of the
projections the clock factor is pinned to its prior by the unshifted others (the batch form
estimates it by profile likelihood instead), and on all of them the Python ``CustomFactor`` is
most of an update's cost -- and the lever arm (held by the calibration module). The first
estimate is the warm-up's (LM with the calibration variables), so ``calibration()`` is the rig's
until iSAM2 takes over.

IMU samples that arrive before the NVBM they precede (the normal live case, since an NVBM is
published after its window) are kept in a small buffer and integrated into the right interval.
The pose marginal is iSAM2's Bayes-tree marginal (``getISAM2().marginalCovariance``): the
fixed-lag smoother's own ``marginalCovariance`` builds ``Marginals`` on the whole window.
"""

from __future__ import annotations

import math
from collections import deque

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from nvbm.messages.calibration import Calibration
from nvbm.messages.profiling import Profiler, no_profile
from nvbm.messages.rig import Rig

from .calibration import calibration_variables
from .relative import relative_imu
from .config import SmootherConfig, SmootherEstimate
from .factors import (
    GRAVITY_KEY, GTSAM_ERRORS, KEYFRAME_DT_SLACK_S, check_imu, check_nvbm, common_parts, finite, gravity_posterior,
    insert_state, to_estimate,
)
from .ordering import block_stamp, order_all, order_recent
from .timing import Timed
from .warmup import Warmup


#: Whether the fixed-lag form estimates the intrinsics (see the module docstring: on the
#: simulated pipeline they drift, and the position error with them; the batch form and ``nvbm
#: calibrate`` estimate them, and a refined rig carries them here).
ESTIMATE_INTRINSICS = False
#: Online, one landmark map for the whole run (the calibration module's), or (False, the
#: default) the ``landmark_memory_s`` segments as with calibration fixed: in the window the
#: persistent map learns the centroids' seconds-correlated errors for ever -- on an exact rig
#: with the table declared (simulated pipeline, paper-square 10 s) the fixed-lag's error went
#: 0.84 -> 1.60 mm with it and stayed 0.84 mm with segments; the batch form keeps one map.
PERSISTENT_MAP = False


def _held_here(rig: Rig) -> Rig:
    """``rig`` without the ``[uncertainty]`` entries this form does not estimate (the intrinsics
    unless :data:`ESTIMATE_INTRINSICS`): the calibration module then makes no variable of them
    (a rig that declares nothing else runs as with calibration fixed)."""
    u = rig.uncertainty
    if ESTIMATE_INTRINSICS or not u.declared:
        return rig
    from dataclasses import replace

    return replace(rig, uncertainty=replace(u, focal_rel=None, principal_px=None, distortion=None))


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
        profiler: ``profiler(name)`` context around each named block (``timing.py``); default none.

    Attributes:
        stats: counters -- ``keyframes``, ``reseeds`` (fresh smoother from the last estimate after
            a GTSAM failure), ``resets`` (back to PnP initialisation), ``nvbm_skipped`` (closer
            than ``keyframe_min_dt_s``, or older than the last keyframe), ``rows_rejected``
            (non-finite centroid or unknown landmark id), ``imu_rejected`` (non-finite or
            non-increasing time), ``imu_late``, ``landmark_segments``, ``reorders`` (whole-window
            re-orderings, ``ordering.py``), ``last_error`` (message of the last GTSAM failure),
            ``update_ms`` (deque of the last 10 000 keyframe update times, ms), ``update_ms_max``,
            ``maintain_ms_max``.
    """

    def __init__(self, rig: Rig, config: SmootherConfig = SmootherConfig(), *, profiler: Profiler | None = None,
                 rover=None):
        self.rig, self.config, self._f, self._pnp = common_parts("FixedLagSmoother", rig, config)
        self._profile = profiler or no_profile
        # a moving rover (``relative.py``; None: a static rover, L inertial, the factors as they are)
        self._rel = relative_imu(self._f, rover)
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(config.relinearize_threshold)
        p.relinearizeSkip = config.relinearize_skip
        p.findUnusedFactorSlots = True  # removed (marginalised) factor slots are reused: bounded memory
        # None: the rig's values as constants. Neither the clock offset nor (by default) the
        # intrinsics are variables here (see the module docstring).
        self._cal = calibration_variables(_held_here(rig), config.calibration, clock_variable=False)
        if self._cal is not None and not PERSISTENT_MAP:
            self._cal.persistent_map = False
        if self._cal is not None:
            p.setRelinearizeThreshold(_thresholds(config.relinearize_threshold, self._cal))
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
        self._cal_stamp = 0  # the calibration's version: keyframes solved with it online (calibration())
        self._cal_out = None  # (version, Calibration) last computed
        self._cal_prior = None  # ({key: value}, {key: covariance}): calibration re-seed priors
        self._reset_state()

    # ------------------------------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        return self._k >= 0

    def estimate(self) -> SmootherEstimate | None:
        """The latest estimate: the last keyframe, or the IMU prediction made after it."""
        return self._last

    def calibration(self) -> Calibration:
        """The current calibration: with calibration fixed, the rig's (version 0,
        :meth:`Calibration.from_rig`); online, the posterior of the window's calibration variables,
        landmark map and gravity direction (values and marginal sigmas from iSAM2's Bayes tree,
        ``calibration.py``'s :meth:`~CalibrationVariables.calibration`), version = the keyframes
        solved by iSAM2 so far (it increases at every keyframe; the rig's, version 0, during the
        warm-up). Computed on demand (a few marginals: call it at a low rate), cached per version."""
        from dataclasses import replace

        if self._cal is None:
            return Calibration.from_rig(self.rig)
        if self._cal_out is not None and self._cal_out[0] == self._cal_stamp:
            return self._cal_out[1]
        if self._smoother is None or self._cal_stamp == 0:
            cal = Calibration.from_rig(self.rig) if self._cal_out is None else self._cal_out[1]
        else:
            isam = self._smoother.getISAM2()
            keys = self._cal.keys + self._f.lm_keys(self._seg)
            try:
                values = isam.calculateEstimate(keys)
                marginals = _IsamMarginals(isam)
                cal = self._cal.calibration(values, marginals, self._f.lm_keys(self._seg),
                                            version=self._cal_stamp, t_s=self._t_kf)
                if self._f.estimate_gravity:
                    cal = gravity_posterior(cal, self._f, isam.calculateEstimate([GRAVITY_KEY]), marginals)
            except GTSAM_ERRORS:
                cal = Calibration.from_rig(self.rig) if self._cal_out is None else self._cal_out[1]
        u = self.rig.uncertainty
        if not ESTIMATE_INTRINSICS and (u.focal_rel, u.principal_px, u.distortion) != (None, None, None):
            # held at the rig's values: their sigma is the declared one (not "observed")
            cal = replace(cal, camera=self.rig.camera,
                          sigma=replace(cal.sigma, focal_rel=u.focal_rel, principal_px=u.principal_px,
                                        distortion=u.distortion))
        if not PERSISTENT_MAP:
            # The landmark variables are the current landmark-memory segment's (0.5 s of views): not a
            # map estimate, and a filter that took them would solve against a map that jumps at every
            # version. The published map stays the survey.
            survey = Calibration.from_rig(self.rig)
            cal = replace(cal, landmark_ids=survey.landmark_ids, landmark_positions=survey.landmark_positions,
                          landmark_sigma_m=survey.landmark_sigma_m,
                          observed=tuple(o for o in cal.observed if o != "landmarks"))
        cal = replace(cal, version=self._cal_stamp)
        self._cal_out = (self._cal_stamp, cal)
        return cal

    def add_imu(self, t_s: float, accel_B: np.ndarray, gyro_B: np.ndarray,
                predict: bool = True) -> SmootherEstimate | None:
        """Add one IMU sample (specific force m/s² and angular rate rad/s in B, camera clock).

        Returns:
            The IMU-rate prediction at ``t_s`` (the last keyframe's state and bias propagated
            through the open preintegration; at the newest sample time for a late sample), or
            ``None`` before initialisation, for a rejected sample and when not ``predict`` (a
            caller that uses only the keyframe estimates saves the prediction's cost). After
            ``max_keyframe_gap_s`` without a keyframe the smoother drops back to waiting for a
            PnP initialisation (``stats["resets"]``).
        """
        with Timed(self._profile("smoother_predict")) as tm:
            est = self._add_imu(t_s, accel_B, gyro_B, predict)
        if est is not None:
            est.update_ms = tm.ms
        return est

    def add_nvbm(self, t_s: float, landmark_ids: np.ndarray, uv_undist: np.ndarray) -> SmootherEstimate | None:
        """Add one NVBM window: landmark ids (N,) int and undistorted centroids (N, 2) pixels at ``t_s``.

        Makes a keyframe at ``t_s`` (initialising from PnP on the first window with enough
        landmarks). Rows with a non-finite centroid or an unknown id are dropped.

        Returns:
            The keyframe estimate, or ``None`` (not initialised yet, or window skipped).
        """
        self.maintain()  # what the previous keyframe left, if the caller did not run it
        with Timed(self._profile("smoother_keyframe")) as tm:
            est = self._add_nvbm(t_s, landmark_ids, uv_undist)
        if est is None:
            return None
        est.update_ms = tm.ms
        self.stats["update_ms"].append(est.update_ms)
        self.stats["update_ms_max"] = max(self.stats["update_ms_max"], est.update_ms)
        self._last = est
        return est

    def maintain(self) -> float:
        """What the newest keyframe's update deferred (see ``SmootherConfig.defer_marginalisation``):
        when it began a new block, the block past the lag is marginalised; then what that and the
        keyframe's update re-eliminated is re-eliminated in time order (``ordering.py``). Call it
        after using an estimate, while waiting for the next NVBM; :meth:`add_nvbm` calls it first
        otherwise. Returns the time it took (ms). A GTSAM failure here re-seeds at the next
        keyframe."""
        due, self._clock_due = self._clock_due, None
        if due is None or self._smoother is None:
            return 0.0
        with Timed(self._profile("smoother_maintain")) as tm:
            self._maintain(*due)
        self.stats["maintain_ms_max"] = max(self.stats["maintain_ms_max"], tm.ms)
        return tm.ms

    # ------------------------------------------------------------------------------------------
    def _add_imu(self, t_s, accel_B, gyro_B, predict: bool) -> SmootherEstimate | None:
        s = check_imu(t_s, accel_B, gyro_B)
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
        if self._rel is not None:  # a moving rover: the prediction from the buffer (relative.py)
            self._cursor = max(self._cursor, t)
            if not predict:
                return None
            pim = self._rel.pim_at(self._bias, self._imu_t, self._imu_a, self._imu_w, self._t_kf, self._cursor,
                                   self._nav)
            nav = pim.predict(self._nav, self._bias)
            est = to_estimate(self._cursor, nav.pose(), nav.velocity(), self._bias, None, math.nan, False)
            self._last = est
            return est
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
        nav = self._f.predict(self._pim_pred, self._nav, self._bias, self._gravity_L())
        est = to_estimate(self._cursor, nav.pose(), nav.velocity(), self._bias, None, math.nan, False)
        self._last = est
        return est

    def _add_nvbm(self, t_s, landmark_ids, uv_undist) -> SmootherEstimate | None:
        t, ids, uv = check_nvbm(t_s, landmark_ids, uv_undist)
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
            return self._initialise(t, ids, uv)
        if t - self._t_kf < self.config.keyframe_min_dt_s - KEYFRAME_DT_SLACK_S or t <= self._t_kf:
            self.stats["nvbm_skipped"] += 1
            return None
        return self._keyframe(t, ids, uv)

    def _reset_state(self) -> None:
        self._smoother = None
        self._warm: Warmup | None = None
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
        self._ordered_seg = 0  # the segment whose landmarks order_recent last re-eliminated
        self._order_all_due = False  # the next maintain() re-eliminates the whole window in time order
        self._reseed_next = False
        self._t_seg0 = math.nan  # start of segment 0
        # gravity's direction in L (estimated when factors.estimate_gravity), its 2x2 marginal, version
        self._gravity_dir = self._f.gravity_direction_L.copy()
        self._cov_g = None

    def _gravity_L(self) -> np.ndarray | None:
        """The current gravity vector in L when it is estimated (``None``: the rig's, the params')."""
        if not self._f.estimate_gravity:
            return None
        return self.rig.imu.gravity * self._gravity_dir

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
        warm = Warmup()
        f.landmark_priors(warm.graph, warm.values)
        f.gravity_prior(warm.graph, warm.values)
        if self._cal is not None:
            self._cal.add_priors(warm.graph, warm.values)
        warm.graph.add(gtsam.PriorFactorPose3(X(0), pose, f.init_pose_noise))
        warm.graph.add(gtsam.PriorFactorVector(V(0), np.zeros(3), f.init_vel_noise))
        warm.graph.add(gtsam.PriorFactorConstantBias(B(0), f.zero_bias, f.init_bias_noise))
        self._projections(warm.graph, 0, ids, uv, 0)
        warm.add_state(0, t, pose, np.zeros(3), f.zero_bias)
        try:
            est = warm.solve(0, t, self.config.compute_covariance)
        except GTSAM_ERRORS as exc:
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
        self._projections(warm.graph, j, ids, uv, 0)
        warm.add_state(j, t, nav.pose(), nav.velocity(), self._bias)
        try:
            est = warm.solve(j, t, self.config.compute_covariance)
        except GTSAM_ERRORS as exc:
            self.stats["last_error"] = str(exc)
            self.stats["resets"] += 1
            self._reset_state()
            return None
        if j + 1 >= self.config.warmup_keyframes or t - warm.t0 >= 0.5 * self.config.lag_s:
            # Hand the warm-up graph, at its LM solution, to the fixed-lag smoother.
            smoother = self._new_smoother()
            try:
                stamps = {key: self._stamp(st) for key, st in warm.stamps.items()}
                for key in self._current_keys(0):
                    stamps[key] = self._stamp(t)
                smoother.update(warm.graph, warm.values, stamps)
                self._clock = self._stamp(t)
                self._order_all_due = True
                est = self._read(smoother, j, t)
                self._smoother, self._warm = smoother, None
            except GTSAM_ERRORS as exc:  # keep warming up (LM) and try again at the next keyframe
                self.stats["last_error"] = str(exc)
                if t - warm.t0 > 0.8 * self.config.lag_s:
                    self.stats["resets"] += 1
                    self._reset_state()
                    return None
        self._k, self._t_kf = j, t
        self._after_keyframe(est, self._smoother, j, t)
        return est

    def _stamp(self, t: float) -> float:
        return block_stamp(t, self.config.marginalise_every_s)

    def _update(self, smoother, graph, values, t: float, new_keys, seg: int | None = None) -> None:
        # Keys are stamped with the start of their ``marginalise_every_s`` block, so that iSAM2
        # marginalises a block of keyframes at a time instead of one at every update. The current
        # landmark variables are re-stamped with the newest keyframe's block at every update: never
        # marginalised while in use (DESIGN), and a finished landmark-memory segment's leave in the
        # block of the last keyframe that saw them, in the same marginalisation (ordering.py).
        seg = self._seg if seg is None else seg
        t_stamp = self._stamp(t)
        stamps = {key: t_stamp for key in new_keys}
        for key in self._current_keys(seg):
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

    def _current_keys(self, seg: int) -> list[int]:
        """The keys re-stamped at every update: segment ``seg``'s landmarks, the calibration's."""
        keys = self._f.lm_keys(seg) + self._f.gravity_keys()
        return keys if self._cal is None else keys + self._cal.keys

    def _projections(self, graph, k: int, ids: np.ndarray, uv: np.ndarray, seg: int) -> None:
        """Keyframe ``k``'s projection factors: today's (``factors.py``), or online those of the
        calibration variables (``calibration.py``)."""
        cal = self._cal
        if cal is None:
            self._f.projections(graph, k, ids, uv, seg)
            return
        noise = self._f.px_noise
        for i, z in zip(ids.tolist(), cal.measurement(uv)):
            graph.add(cal.projection(z, noise, X(k), self._f.lm_key(i, seg)))

    def _maintain(self, t: float, seg: int) -> None:
        """:meth:`maintain`'s work for the keyframe at ``t`` (landmark-memory segment ``seg``)."""
        sm = self._smoother
        f = self._f
        try:
            marked: set = set()
            t_stamp = self._stamp(t)
            stamps = sm.timestamps()
            if self._order_all_due:  # a whole graph was just handed to iSAM2 (warm-up), in CCOLAMD's order
                self._order_all_due = False
                order_all(sm, self._current_keys(seg), stamps)
            if t_stamp > self._clock:  # a new block began: the oldest block leaves the window
                n_before = len(stamps)
                sm.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), {})
                r = sm.getISAM2Result()
                stamps = sm.timestamps()
                if len(stamps) < n_before:  # it marginalised
                    self._marginal_reelim.append((t, r.getVariablesReeliminated()))
                if len(stamps) < n_before and r.getVariablesReeliminated() > 0.5 * len(stamps):  # the order was lost
                    order_all(sm, self._current_keys(seg), stamps)
                    self.stats["reorders"] += 1
                elif r.getVariablesReeliminated():  # what it re-ordered its own way
                    marked |= set(r.getMarkedKeys())
                self._clock = t_stamp
            previous = None
            if self._ordered_seg != seg:  # the previous segment's landmarks, last re-eliminated at its end
                previous = f.lm_keys(self._ordered_seg)
                self._ordered_seg = seg
            order_recent(sm, self._k, self._current_keys(seg), previous, marked, stamps)
        except GTSAM_ERRORS as exc:
            self.stats["last_error"] = str(exc)
            self._reseed_next = True

    def _read(self, smoother, k: int, t: float) -> SmootherEstimate:
        pose = smoother.calculateEstimatePose3(X(k))
        v = smoother.calculateEstimateVector(V(k))
        bias = smoother.calculateEstimateConstantBias(B(k))
        if not finite(pose.matrix(), v, bias.vector()):
            raise RuntimeError("smoother estimate is not finite")
        cov = None
        if self.config.compute_covariance:
            cov = smoother.getISAM2().marginalCovariance(X(k))  # (the smoother's own builds Marginals)
            if not finite(cov):
                raise RuntimeError("pose marginal covariance is not finite")
        return to_estimate(t, pose, v, bias, cov, 0.0, True)

    def _after_keyframe(self, est: SmootherEstimate, smoother, k: int, t: float) -> None:
        """Store the new keyframe state; re-open the prediction preintegration at ``t``."""
        self._nav = gtsam.NavState(gtsam.Rot3(est.R_LB), est.p_LB, est.v_L)
        self._bias = gtsam.imuBias.ConstantBias(est.bias_acc, est.bias_gyro)
        if est.cov_pose is not None:
            R = est.R_LB  # back to GTSAM's body-frame tangent for a re-seed prior
            J = np.zeros((6, 6))
            J[:3, :3], J[3:, 3:] = R.T, R.T
            self._cov_x = J @ est.cov_pose @ J.T
        if self._f.estimate_gravity:
            self._read_gravity(smoother)
        if smoother is not None and (k % self.config.cov_refresh_keyframes == 0 or self._cov_v is None):
            try:
                isam = smoother.getISAM2()
                if est.cov_pose is None:
                    self._cov_x = isam.marginalCovariance(X(k))
                self._cov_v = isam.marginalCovariance(V(k))
                self._cov_b = isam.marginalCovariance(B(k))
                if self._f.estimate_gravity:
                    self._cov_g = isam.marginalCovariance(GRAVITY_KEY)
                if self._cal is not None:
                    keys = self._cal.keys + (self._f.lm_keys(0) if self._cal.persistent_map else [])
                    values = isam.calculateEstimate(keys)
                    self._cal_prior = (values, {key: isam.marginalCovariance(key) for key in keys})
            except GTSAM_ERRORS:
                pass
        if self._cal is not None and smoother is not None:
            self._cal_stamp += 1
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

    def _read_gravity(self, smoother) -> None:
        """The gravity direction's current estimate (from iSAM2, or the warm-up's LM solution)."""
        try:
            if smoother is None:
                d = self._warm.values.atUnit3(GRAVITY_KEY) if self._warm is not None else None
            else:
                d = smoother.getISAM2().calculateEstimate([GRAVITY_KEY]).atUnit3(GRAVITY_KEY)
        except GTSAM_ERRORS:
            return
        if d is None:
            return
        g = np.asarray(d.point3(), dtype=np.float64)
        if finite(g):
            self._gravity_dir = g

    def _factor_pim(self, t: float):
        """Preintegration over ``[t_kf, t]`` for the IMU factor of the new keyframe."""
        f = self._f
        pim = f.new_pim(self._bias)
        if self._imu_t:
            ts, acc, gyro = self._imu_t, self._imu_a, self._imu_w
        else:  # no IMU sample at all since start-up: bridge with a body at rest
            a, w = f.hover_sample(self._nav.attitude().matrix(), self._gravity_L())
            ts, acc, gyro = [self._t_kf], [a], [w]
        if self._rel is not None:  # a moving rover (relative.py), linearised at the last keyframe
            return self._rel.pim_at(self._bias, ts, acc, gyro, self._t_kf, t, self._nav)
        f.integrate(pim, ts, acc, gyro, self._t_kf, t)
        return pim

    def _keyframe(self, t: float, ids: np.ndarray, uv: np.ndarray) -> SmootherEstimate | None:
        f = self._f
        i, j = self._k, self._k + 1
        pim = self._factor_pim(t)
        nav = f.predict(pim, self._nav, self._bias, self._gravity_L())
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
        persistent = self._cal is not None and self._cal.persistent_map  # online: one persistent map
        seg = int((t - self._t_seg0) // mem) if mem > 0 and not persistent else 0
        new_seg = seg != self._seg  # the landmarks' memory is full: new variables from the survey
        if self._reseed_next:  # the deferred marginalisation failed
            self._reseed_next = False
            attempts = attempts[1:]
        for reseed, ids_k, uv_k in attempts:
            graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
            f.imu(graph, i, j, pim)
            if new_seg and not reseed:
                f.landmark_priors(graph, values, seg)
            self._projections(graph, j, ids_k, uv_k, seg)
            insert_state(values, j, nav.pose(), nav.velocity(), self._bias)
            smoother = self._smoother
            try:
                if reseed:
                    smoother = self._reseeded(i, seg)
                self._update(smoother, graph, values, t, (X(j), V(j), B(j)), seg)
                est = self._read(smoother, j, t)
            except GTSAM_ERRORS as exc:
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
        if self._cal is None or self._cal_prior is None:
            f.landmark_priors(graph, values, seg)
            if self._cal is not None:
                self._cal.add_priors(graph, values)
        else:
            if not self._cal.persistent_map:
                f.landmark_priors(graph, values, seg)
            _add_priors(graph, values, *self._cal_prior)
        f.gravity_prior(graph, values, self._gravity_dir, _gaussian(self._cov_g, f.gravity_noise, floor=np.full(2, 1e-5)))
        pose = self._nav.pose()
        noise_x = _gaussian(self._cov_x, f.init_pose_noise, floor=np.r_[np.full(3, 1e-4), np.full(3, 1e-3)])
        noise_v = _gaussian(self._cov_v, f.init_vel_noise, floor=np.full(3, 1e-3))
        noise_b = _gaussian(self._cov_b, f.init_bias_noise, floor=np.r_[np.full(3, 1e-4), np.full(3, 1e-5)])
        graph.add(gtsam.PriorFactorPose3(X(k), pose, noise_x))
        graph.add(gtsam.PriorFactorVector(V(k), self._nav.velocity(), noise_v))
        graph.add(gtsam.PriorFactorConstantBias(B(k), self._bias, noise_b))
        insert_state(values, k, pose, self._nav.velocity(), self._bias)
        smoother = self._new_smoother()
        self._update(smoother, graph, values, self._t_kf, (X(k), V(k), B(k)), seg)  # (sets the clock)
        return smoother


class _IsamMarginals:
    """``Marginals``' ``marginalCovariance`` from iSAM2's Bayes tree (the calibration's sigmas)."""

    def __init__(self, isam: gtsam.ISAM2):
        self._isam = isam

    def marginalCovariance(self, key: int) -> np.ndarray:
        return self._isam.marginalCovariance(key)


def _thresholds(threshold: float, cal) -> gtsam.ISAM2ThresholdMap:
    """Per-variable-type relinearisation thresholds, online: ``relinearize_threshold`` for the
    states, landmarks, gravity, extrinsic and clock; the intrinsics (when estimated) relinearise only past 0.5 px
    (fx fy s cx cy) and 1e-3 (distortion). A projection is linear in ``fx fy cx cy`` and nearly so
    in the distortion, and relinearising K relinearises every projection of the window (and
    re-eliminates the whole tree): at the states' 0.01 it would happen at most keyframes."""
    m = gtsam.ISAM2ThresholdMap()
    for c, dim in (("x", 6), ("v", 3), ("b", 6), ("l", 3), ("g", 2), ("e", 6), ("d", 1)):
        m.insert((c, np.full(dim, threshold)))
    m.insert(("k", np.r_[np.full(5, 0.5), np.full(4, 1e-3)][: cal.K0_var.dim()]))
    return m


def _add_priors(graph, values: gtsam.Values, estimate: gtsam.Values, covs: dict) -> None:
    """Re-seed priors on the calibration variables and the landmarks: their last estimate and
    marginal (per variable: the correlations between them are lost)."""
    for key, cov in covs.items():
        noise = _gaussian(cov, None, floor=np.full(cov.shape[0], 1e-9))
        if noise is None:
            noise = gtsam.noiseModel.Isotropic.Sigma(cov.shape[0], 1e-3)
        chr_ = chr(key >> 56)
        if chr_ == "l":
            v = estimate.atPoint3(key)
            graph.add(gtsam.PriorFactorPoint3(key, v, noise))
        elif chr_ == "e":
            v = estimate.atPose3(key)
            graph.add(gtsam.PriorFactorPose3(key, v, noise))
        elif chr_ == "d":
            v = estimate.atVector(key)
            graph.add(gtsam.PriorFactorVector(key, v, noise))
        elif cov.shape[0] == 5:
            v = estimate.atCal3_S2(key)
            graph.add(gtsam.PriorFactorCal3_S2(key, v, noise))
        else:
            v = estimate.atCal3DS2(key)
            graph.add(gtsam.PriorFactorCal3DS2(key, v, noise))
        values.insert(key, v)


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
