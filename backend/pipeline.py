"""``BackEnd``: LTKF tracks + IMU in, ``T_LB`` estimates out (paper §IV-B): PnP -> Madgwick with
PnP yaw -> TDKF.

A pure object: no I/O, no clocks. Per IMU sample (IMU clock as recorded; the rig's
``time_offset_s`` is applied here, so everything downstream is on the camera clock):

1. :meth:`BackEnd.process_imu` predicts Madgwick (gyro + gravity gradient) and the TDKF (with the
   kinematic acceleration ``R_LB f_B + g_L`` at mid-step) and emits one estimate row;
2. :meth:`BackEnd.process_tracks` with the front end's tracks at that sample runs PnP (at most at
   ``pnp_rate_hz``; the tracks are LTKF outputs, strongly correlated between IMU samples, so
   solving at every sample would feed the TDKF the same information twice), corrects the
   heading (and, by default, gently the tilt) of Madgwick and the TDKF position, and replaces the
   last estimate row.

Status: ``ok`` while PnP fixes arrive, ``degraded`` while coasting on the IMU (fewer than 4
landmarks, PnP refused, fix gated out) for up to ``lost_after_s``, then ``lost``; the first fix
after that re-initialises. :meth:`BackEnd.feedback` is what the front end's LTKF needs.

Gravity: ``g_L`` is the rig's vector (``rig.imu.gravity_L``): a rover on a slope has gravity
off L's -z, and Madgwick's gravity reference and the TDKF's kinematic acceleration use it (a level
rig runs today's level form bit for bit).

Moving rover: with ``rover`` (a :class:`~nvbm.backend.rover.RoverMotion`, the rover's own IMU on
the camera clock) L is not taken as inertial: Madgwick integrates B's rate relative to L,
``w_B - R_BL w_L``, and pulls toward gravity's direction in L at the sample's time (it turns as the
rover rolls and pitches); the TDKF's input is the relative acceleration ``R_LB f_B - R_LR f_R -
alpha x r - w x (w x r) - 2 w x v`` (:func:`~nvbm.backend.rover.relative_accel_L`; gravity
cancels between the two accelerometers). :meth:`BackEnd.relative_gyro` gives the front end the same
relative rate. Without it (``None``, a static rover) the code path is the paper's, unchanged.

Calibration: :meth:`BackEnd.set_calibration` takes a newer
:class:`~nvbm.messages.calibration.Calibration` (the smoother's online estimate): PnP is rebuilt
on ``cal.apply(rig)`` (camera, extrinsic and lever arm, landmark map), and the gravity vector
of Madgwick and the TDKF follows it; the filters' states carry on. The clock offset stays the
rig file's (shifting the data clock of a running filter would reorder its samples).
:attr:`BackEnd.calibration_version` says which one is in use (0: the rig file).

Orientation correction: the paper feeds Madgwick the PnP yaw only (``orientation="yaw"``). A
quadrotor's specific force follows its thrust, so during manoeuvres the gravity gradient pulls
the tilt off by degrees; with ``orientation="full"`` (default) a small complementary gain on
the PnP attitude (good to ~0.1° at 4-8 m) keeps it honest. Measured on the simulated paper
scenarios (README).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from nvbm.messages.checks import require_positive
from nvbm.messages.events import ESTIMATE_DTYPE, IMU_DTYPE, STATUS_DEGRADED, STATUS_LOST, STATUS_OK
from nvbm.messages.feedback import BackendFeedback
from nvbm.messages.profiling import Profiler, no_profile
from nvbm.messages.rig import Rig

from .geometry import quat_xyzw_from_R
from .madgwick import Madgwick
from .pnp import PnpResult, PnpSolver
from .tdkf import Tdkf


@dataclass(frozen=True)
class BackEndConfig:
    pnp_method: str = "sqpnp"
    sigma_px: float = 0.3  # pixel noise of the LTKF tracks for the PnP covariance
    pnp_rate_hz: float = 100.0
    min_landmarks: int = 4
    r_inflation: float = 2.0  # PnP covariance inflation (tracks are correlated in time)
    accel_noise_density: float = 0.05  # m/s^2/sqrt(Hz) of the L-frame acceleration (tilt error, vibration)
    accel_bias_random_walk: float = 0.02  # m/s^3/sqrt(Hz) of the L-frame bias (tilt error drifts)
    orientation: str = "full"  # "yaw" (the paper) or "full"
    yaw_gain: float = 0.05
    tilt_gain: float = 0.1  # bench/madgwick.py: 0.02 -> 0.1 takes the tilt error from 0.33 to 0.07 deg
    tilt_bias_gain: float = 0.002
    madgwick_beta: float = 0.01
    # Madgwick's gravity-gradient gyro-bias term (zeta) learns the quadrotor's thrust
    # accelerations as bias (bench/madgwick.py: it doubles the tilt error); the PnP yaw and tilt
    # integral terms estimate the bias instead.
    madgwick_gyro_bias_gain: float = 0.0
    lost_after_s: float = 1.0
    stale_feedback_s: float = 0.05
    # Feedback to the LTKF only once the filter's velocity is known to this (m/s, largest axis std):
    # a converging velocity steers the tracks worse than the gyro-only prediction does.
    feedback_max_vel_std_mps: float = 0.05

    def __post_init__(self) -> None:
        if self.orientation not in ("yaw", "full"):
            raise ValueError(f"BackEndConfig.orientation must be 'yaw' or 'full', got {self.orientation!r}")
        if self.min_landmarks < 4:
            raise ValueError(f"BackEndConfig.min_landmarks must be >= 4, got {self.min_landmarks}")
        require_positive("BackEndConfig", **{n: getattr(self, n) for n in (
            "sigma_px", "pnp_rate_hz", "r_inflation", "accel_noise_density", "accel_bias_random_walk", "lost_after_s")})


class BackEnd:
    """PnP -> Madgwick (PnP yaw) -> TDKF; see the module docstring for the contract."""

    def __init__(self, rig: Rig, config: BackEndConfig | None = None, *, profiler: Profiler | None = None,
                 rover=None):
        self.rig = rig
        # the rover's own motion (a backend.rover.RoverMotion; None: a static rover, L inertial)
        self.rover = rover
        self.config = config or BackEndConfig()
        self._profile = profiler or no_profile
        c = self.config
        self.pnp = PnpSolver(rig, method=c.pnp_method, sigma_px=c.sigma_px, min_points=c.min_landmarks)
        self.madgwick = Madgwick(beta=c.madgwick_beta, yaw_gain=c.yaw_gain, gyro_bias_gain=c.madgwick_gyro_bias_gain,
                                 gravity_direction_L=rig.imu.gravity_direction_L)
        self._g_L = _gravity_input(rig)
        self.calibration_version = 0
        self.tdkf = Tdkf(accel_noise_density=c.accel_noise_density, accel_bias_random_walk=c.accel_bias_random_walk)
        self.initialised = False
        self.t_s: float | None = None
        self._a_prev: np.ndarray | None = None
        self._gyro_B = np.zeros(3)
        self._last_fix_t: float | None = None
        self._last_pnp_t: float = -np.inf
        self._last_pnp: PnpResult | None = None
        self._n_landmarks = 0
        self.last: np.ndarray | None = None  # the last estimate row
        self.stats = {"imu": 0, "pnp_calls": 0, "pnp_ok": 0, "pnp_none": 0, "fixes_rejected": 0, "reinits": 0}

    # ------------------------------------------------------------------ inputs

    def process_imu(self, imu: np.ndarray) -> np.ndarray:
        """Predict with ``IMU_DTYPE`` samples (IMU clock); one estimate row per sample (empty before the first fix)."""
        rows = []
        offset = self.rig.camera_imu.time_offset_s
        g = self._g_L
        imu = np.atleast_1d(imu)
        # the samples as Python floats, (t, ax, ay, az, gx, gy, gz) (one tolist, not 7 field reads a sample)
        samples = imu.tolist() if imu.dtype == IMU_DTYPE else zip(*(imu[k].tolist() for k in IMU_DTYPE.names))
        isfinite = math.isfinite
        for t, ax, ay, az, gx, gy, gz in samples:
            t = float(t) + offset
            gyro = np.array((gx, gy, gz), dtype=np.float64)
            accel = np.array((ax, ay, az), dtype=np.float64)
            self.stats["imu"] += 1
            if not (isfinite(gx) and isfinite(gy) and isfinite(gz) and isfinite(ax) and isfinite(ay) and isfinite(az)):
                continue  # a bad sample is skipped, never propagated
            self._gyro_B = gyro
            if self.t_s is None:
                self.t_s = t
                continue
            dt = t - self.t_s
            if dt <= 0:
                continue
            self.t_s = t
            if self.rover is None:
                with self._profile("madgwick"):
                    self.madgwick.predict(dt, gyro, accel)
                    a_L = self.madgwick.accel_L(accel, g)
            else:
                with self._profile("rover"):
                    a_L = self._predict_moving_rover(t, dt, gyro, accel)
            if self.initialised:
                a_mid = a_L if self._a_prev is None else 0.5 * (a_L + self._a_prev)
                with self._profile("tdkf_predict"):
                    self.tdkf.predict(dt, a_mid)
            self._a_prev = a_L
            if self.initialised:
                rows.append(self._row())
        if not rows:
            return np.empty(0, ESTIMATE_DTYPE)
        if len(rows) == 1:  # one sample a call (the nodes): a copy, as concatenate gives (~20 us less)
            return rows[0].copy()
        return np.concatenate(rows)

    def _predict_moving_rover(self, t: float, dt: float, gyro: np.ndarray, accel: np.ndarray) -> np.ndarray:
        """Madgwick with the relative rate ``w_B - R_BL w_L`` and gravity's direction in L at ``t``;
        the TDKF's input ``p''`` from both IMUs (:func:`~nvbm.backend.rover.relative_accel_L`)."""
        from .rover import relative_accel_L

        w_L, alpha_L, f_L, g_L = self.rover.at(t)
        md = self.madgwick
        gyro_rel = gyro - md.R_LB.T @ w_L
        md.set_gravity_direction(g_L / np.linalg.norm(g_L))
        md.predict(dt, gyro_rel, accel)
        propagate = getattr(self.rover, "propagate", None)
        if propagate is not None:  # the constant-rate model integrates the UAV gyro itself
            propagate(dt, gyro - md.gyro_bias_B)
        t_LR = self.rover.t_LR if hasattr(self.rover, "t_LR") else self.rover.cfg.t_LR
        return relative_accel_L(md.R_LB, accel, f_L, w_L, alpha_L, self.tdkf.position, self.tdkf.velocity, t_LR)

    def relative_gyro(self, t_cam: float, gyro_B: np.ndarray) -> np.ndarray:
        """The UAV gyro sample ``gyro_B`` at camera time ``t_cam`` as B's rate relative to L (what the
        front end's rotation model needs on a moving rover), with the current ``R_LB``; unchanged
        for a static rover."""
        if self.rover is None or not self.initialised:  # (before the first fix R_LB's heading is unknown)
            return gyro_B
        return gyro_B - self.madgwick.R_LB.T @ self.rover.at(t_cam)[0]

    def process_tracks(self, tracks: np.ndarray) -> np.ndarray:
        """Correct with the LTKF tracks of one IMU sample (``TRACK_DTYPE``, camera clock, undistorted px).

        Returns the corrected estimate row at the tracks' time (empty when nothing changed).
        """
        if tracks.shape[0] == 0 or self.t_s is None:
            self._n_landmarks = 0 if tracks.shape[0] == 0 else self._n_landmarks
            return np.empty(0, ESTIMATE_DTYPE)
        t = float(tracks["t"][0])
        self._n_landmarks = int(tracks.shape[0])
        if t - self._last_pnp_t < 1.0 / self.config.pnp_rate_hz - 1e-6:
            return np.empty(0, ESTIMATE_DTYPE)
        if tracks.shape[0] < self.config.min_landmarks:
            return np.empty(0, ESTIMATE_DTYPE)
        self._last_pnp_t = t
        ids = tracks["landmark_id"].astype(np.int64)
        uv = np.stack([tracks["u_px"], tracks["v_px"]], axis=-1)
        if not np.all(np.isfinite(uv)):
            return np.empty(0, ESTIMATE_DTYPE)
        prior = (self.madgwick.R_LB, self.tdkf.position) if self.initialised and not self._is_lost(t) else None
        self.stats["pnp_calls"] += 1
        with self._profile("pnp"):
            res = self.pnp.solve(ids, uv, prior=prior)
        if res is None:
            self.stats["pnp_none"] += 1
            return np.empty(0, ESTIMATE_DTYPE)
        self.stats["pnp_ok"] += 1
        c = self.config
        fix = getattr(self.rover, "fix", None)
        if not self.initialised or self._is_lost(t):
            if fix is not None:
                self.rover.reset()
                fix(t, res.R_LB)
            self.madgwick.reset(res.q_xyzw, gyro_bias_B=self.madgwick.gyro_bias_B)
            P = Tdkf.default_P0()
            P[:3, :3] = res.cov_t_LB * c.r_inflation
            self.tdkf.reset(res.t_LB, np.zeros(3) if not self.initialised else self.tdkf.velocity, P)
            self.stats["reinits"] += int(self.initialised)
            self.initialised = True
            self._last_fix_t = t
            self._last_pnp = res
            return self._row()
        with self._profile("madgwick_correct"):
            if c.orientation == "full":
                self.madgwick.update_orientation(res.R_LB, c.tilt_gain, c.tilt_bias_gain)
            self.madgwick.update_yaw(res.yaw_rad)
        with self._profile("tdkf_update"):
            ok = self.tdkf.update(res.t_LB, res.cov_t_LB * c.r_inflation)
        if ok:
            self._last_fix_t = t
            self._last_pnp = res
            if fix is not None:
                fix(t, res.R_LB)
        else:
            self.stats["fixes_rejected"] += 1
        return self._row()

    def set_calibration(self, cal) -> bool:
        """Use calibration ``cal`` (a :class:`~nvbm.messages.calibration.Calibration`) if its version
        is newer than the one in use: PnP rebuilt on ``cal.apply(rig)``, gravity from its direction.
        Returns whether it was taken. The filter states carry on; the clock offset stays the rig's."""
        if int(cal.version) <= self.calibration_version:
            return False
        rig = cal.apply(self.rig, with_sigmas=False)
        rig = replace(rig, camera_imu=replace(rig.camera_imu, time_offset_s=self.rig.camera_imu.time_offset_s))
        c = self.config
        self.pnp = PnpSolver(rig, method=c.pnp_method, sigma_px=c.sigma_px, min_points=c.min_landmarks)
        if rig.imu.gravity_direction_L != self.rig.imu.gravity_direction_L:
            self.madgwick.set_gravity_direction(rig.imu.gravity_direction_L)
            if self.initialised:
                # The TDKF's bias has absorbed the old gravity's error (that is what it is for); hand it
                # the difference, or the new vector's first seconds are a step in acceleration.
                self.tdkf.shift_input(rig.imu.gravity_L - self.rig.imu.gravity_L)
        self.rig = rig
        self._g_L = _gravity_input(rig)
        self._last_pnp = None  # a prior from the old camera would rank the candidates of the new one
        self.calibration_version = int(cal.version)
        return True

    # ------------------------------------------------------------------ outputs

    def _is_lost(self, t: float) -> bool:
        return self._last_fix_t is None or t - self._last_fix_t > self.config.lost_after_s

    def status(self, t: float | None = None) -> int:
        t = self.t_s if t is None else t
        if not self.initialised or t is None or self._is_lost(t):
            return STATUS_LOST
        if t - self._last_fix_t > 2.5 / self.config.pnp_rate_hz:
            return STATUS_DEGRADED
        return STATUS_OK

    def _row(self) -> np.ndarray:
        out = np.empty(1, ESTIMATE_DTYPE)
        p, v = self.tdkf.position, self.tdkf.velocity
        q = quat_xyzw_from_R(self.madgwick.R_LB)
        P = self.tdkf.P
        out[0] = (self.t_s, *p, *q, *v, P[0, 0], P[1, 1], P[2, 2], self.status(), min(self._n_landmarks, 255))
        self.last = out
        return out

    def feedback(self) -> BackendFeedback | None:
        """Velocity, pose and gyro bias for the front end's LTKF; ``None`` until initialised or when lost."""
        if not self.initialised or self.t_s is None or self._is_lost(self.t_s):
            return None
        P = self.tdkf.P
        if np.sqrt(np.max(np.diag(P)[3:6])) > self.config.feedback_max_vel_std_mps:
            return None
        return BackendFeedback(self.t_s, self.madgwick.R_LB, self.tdkf.position.copy(), self.tdkf.velocity.copy(),
                               self.madgwick.gyro_bias_B.copy(), self.rover_rate_L())

    def rover_rate_L(self) -> np.ndarray | None:
        """The rover's angular rate in L at the newest sample (what the front end's LTKF needs of the
        rover's motion, :meth:`relative_gyro`); ``None`` for a static rover or before the first fix."""
        if self.rover is None or not self.initialised or self.t_s is None:
            return None
        return np.array(self.rover.at(self.t_s)[0], dtype=np.float64)


def _gravity_input(rig: Rig):
    """What :meth:`Madgwick.accel_L` takes: the magnitude for a level rig (today's operation, bit for
    bit), else the rig's gravity vector in L."""
    return rig.imu.gravity if rig.imu.level else rig.imu.gravity_L
