"""The rover's own motion from its IMU, for the filter path's relative kinematics (issue 17).

L (the rover's landmark frame) is not inertial when the rover drives. With the rover IMU's
samples (``ROVER_IMU_DTYPE``: specific force ``f_R`` and rate ``w_R`` in R, rover IMU clock) and the
rig's ``[rover_imu]`` (``p_L = R_LR p_R + t_LR``, ``t_camera = t_rover + time_offset_s``),
:class:`RoverMotion` gives, on the camera clock and interpolated linearly at any time (the UAV
IMU's samples):

- ``w_L = R_LR w_R``: L's angular velocity relative to the world, in L;
- ``alpha_L = d w_L / dt``: its angular acceleration (a centred Savitzky-Golay derivative over
  ``alpha_window_s``: a raw difference of the gyro at 200 Hz would multiply its noise by the
  lever arm of several metres; centred, so it reads ``alpha_window_s / 2`` of rover IMU data ahead
  of the time asked -- fine offline, a latency for a live filter);
- ``f_L = R_LR f_R``: the rover IMU's specific force, in L;
- ``g_L(t)``: gravity in L, which turns as the rover rolls and pitches: ``dg_L/dt = -w_L x g_L``
  (gravity is fixed in the world), integrated from the rover gyro from an initial direction, the
  mean rover accelerometer reading over the first ``tilt_init_s`` (a rover that accelerates then
  tilts it by ``a / g`` rad).

Relative kinematics (what the estimators use):

- rate (:func:`relative_rate_B`): ``w_LB_B = w_B - R_BL w_L``, since ``R_LB = R_WL^T R_WB`` gives
  ``R_LB^T dR_LB/dt = [w_B]x - R_BL [w_L]x R_LB``.
- acceleration (:func:`relative_accel_L`). Write ``p = t_LB`` (B in L's coordinates) and ``x_B =
  x_L + R_WL p`` in the world. Differentiating twice with ``dR_WL/dt = R_WL [w_L]x``::

      R_LW a_B = R_LW a_L + p'' + 2 w_L x p' + alpha_L x p + w_L x (w_L x p)

  (translation, Coriolis, Euler, centripetal; ``'`` the derivative of L-coordinates). The UAV's
  accelerometer reads ``f_B = R_BW (a_B - g_W)``, so ``R_LW a_B = R_LB f_B + g_L``. The rover IMU
  sits at ``x_R = x_L + R_WL t_LR`` (``t_LR`` fixed), so ``R_LW a_R = R_LW a_L + alpha_L x t_LR +
  w_L x (w_L x t_LR)`` and its accelerometer reads ``R_LR f_R = R_LW a_R - g_L``. Eliminating
  ``R_LW a_L``, with ``r = p - t_LR`` (B seen from the rover IMU)::

      p'' = R_LB f_B + g_L - [(R_LR f_R + g_L) - alpha_L x t_LR - w_L x (w_L x t_LR)]
                             - alpha_L x p - w_L x (w_L x p) - 2 w_L x p'
          = R_LB f_B - R_LR f_R - alpha_L x r - w_L x (w_L x r) - 2 w_L x p'

  Gravity cancels exactly: the two accelerometers both measure it, so the TDKF needs no gravity
  vector on a moving rover (a static rover, ``f_R = -g_L`` and ``w_L = 0``, gives today's
  ``R_LB f_B + g_L``). The rover accelerometer's bias enters as a constant in L, which the TDKF's
  acceleration-bias state absorbs; the rover gyro's bias is not estimated.

:data:`ROVER_MODELS` are ``nvbm run --rover-model``'s values: ``static`` (the paper's: L inertial,
the code path of a recording without a rover IMU), ``imu`` (this module), ``constant-velocity``
(:class:`ConstantRateRover`: no rover IMU; the rover's rate from the PnP attitudes and the UAV
gyro, held constant between fixes, its linear acceleration left to the TDKF's bias state).
"""

from __future__ import annotations

import math

import numpy as np

from nvbm.messages.errors import NvbmError
from nvbm.messages.rig import RoverImu

__all__ = ["ROVER_MODELS", "RoverMotion", "RoverModelError", "relative_rate_B", "relative_accel_L",
           "rover_model_for"]

#: ``--rover-model`` values.
ROVER_MODELS = ("static", "constant-velocity", "imu")

#: The TDKF's acceleration-bias random walk under ``constant-velocity``, m/s³/√Hz: the state follows
#: the rover's unmodelled linear acceleration (a weaving UGV's changes by ~1 m/s² over seconds).
CV_ACCEL_BIAS_RANDOM_WALK = 0.5


class RoverModelError(NvbmError):
    """``--rover-model`` cannot be used with this recording and rig."""


def rover_model_for(value: str | None, rig, has_rover_imu: bool) -> str:
    """The rover model ``--rover-model value`` means: as given (checked), else ``imu`` when the
    recording has a rover IMU and the rig a ``[rover_imu]`` table, ``static`` otherwise."""
    if value is not None and value not in ROVER_MODELS:
        raise RoverModelError(f"--rover-model {value!r}: expected static, constant-velocity or imu (default: imu "
                              "when the recording has rover_imu and the rig [rover_imu], static otherwise)")
    usable = has_rover_imu and getattr(rig, "rover_imu", None) is not None
    if value is None:
        return "imu" if usable else "static"
    if value == "imu" and not usable:
        what = "the recording has no rover IMU (rover_imu.txt)" if not has_rover_imu else \
            f"the rig {getattr(rig, 'source', '')} has no [rover_imu] table"
        raise RoverModelError(f"--rover-model imu: {what}; expected both (or --rover-model static)")
    return value


def relative_rate_B(gyro_B: np.ndarray, R_LB: np.ndarray, w_L: np.ndarray) -> np.ndarray:
    """B's angular rate relative to L, in B: ``w_B - R_BL w_L`` (module docstring)."""
    return np.asarray(gyro_B, dtype=np.float64) - np.asarray(R_LB).T @ np.asarray(w_L, dtype=np.float64)


def relative_accel_L(R_LB, f_B, f_L, w_L, alpha_L, p_L, v_L, t_LR) -> np.ndarray:
    """``p''`` of B in L: ``R_LB f_B - f_L - alpha x r - w x (w x r) - 2 w x v`` with ``r = p - t_LR``
    (``f_L = R_LR f_R``; the derivation is in the module docstring)."""
    w = np.asarray(w_L, dtype=np.float64)
    r = np.asarray(p_L, dtype=np.float64) - np.asarray(t_LR, dtype=np.float64)
    return (np.asarray(R_LB) @ np.asarray(f_B, dtype=np.float64) - np.asarray(f_L, dtype=np.float64)
            - np.cross(alpha_L, r) - np.cross(w, np.cross(w, r)) - 2.0 * np.cross(w, v_L))


class RoverMotion:
    """The rover's ``w_L``, ``alpha_L``, ``f_L`` and ``g_L`` on the camera clock (module docstring).

    Args:
        samples: ``ROVER_IMU_DTYPE`` rows (rover IMU clock, frame R), at least 3, times increasing.
        cfg: the rig's ``[rover_imu]``.
        gravity: g, m/s² (``rig.imu.gravity``).
        alpha_window_s: span of the angular acceleration's local quadratic fit, s.
        tilt_init_s: the initial gravity direction is the mean rover accelerometer over this, s.
    """

    def __init__(self, samples: np.ndarray, cfg: RoverImu, *, gravity: float, alpha_window_s: float = 0.1,
                 tilt_init_s: float = 0.5):
        from scipy.signal import savgol_filter
        from scipy.spatial.transform import Rotation

        s = np.asarray(samples)
        t = s["t"].astype(np.float64) + float(cfg.time_offset_s)
        ok = np.isfinite(t)
        for k in ("ax", "ay", "az", "gx", "gy", "gz"):
            ok &= np.isfinite(s[k])
        s, t = s[ok], t[ok]
        if t.shape[0] < 3 or np.any(np.diff(t) <= 0):
            raise RoverModelError(f"rover IMU: expected at least 3 finite samples with increasing times, got "
                                  f"{t.shape[0]} (rover_imu.txt)")
        self.cfg = cfg
        self.t = t
        w_R = np.stack([s["gx"], s["gy"], s["gz"]], -1).astype(np.float64)
        f_R = np.stack([s["ax"], s["ay"], s["az"]], -1).astype(np.float64)
        self.w_L = w_R @ cfg.R_LR.T
        self.f_L = f_R @ cfg.R_LR.T
        dt = float(np.median(np.diff(t)))
        n_win = max(5, int(round(alpha_window_s / dt)) | 1)
        if n_win > t.shape[0]:
            n_win = t.shape[0] if t.shape[0] % 2 else t.shape[0] - 1
        self.alpha_L = (savgol_filter(self.w_L, n_win, 2, deriv=1, delta=dt, axis=0, mode="interp")
                        if n_win >= 3 else np.zeros_like(self.w_L))
        n0 = max(1, int(np.searchsorted(t, t[0] + tilt_init_s)))
        f0 = self.f_L[:n0].mean(axis=0)
        nf = float(np.linalg.norm(f0))
        g_dir = -f0 / nf if nf > 0 else np.array([0.0, 0.0, -1.0])
        # g_L(k+1) = R_{L_k L_k+1}^T g_L(k): the rover's rotation over the step from its mid-step rate
        steps = Rotation.from_rotvec(0.5 * (self.w_L[1:] + self.w_L[:-1]) * np.diff(t)[:, None]).as_matrix()
        g = np.empty_like(self.w_L)
        g[0] = g_dir * float(gravity)
        for k in range(steps.shape[0]):
            g[k + 1] = steps[k].T @ g[k]
        self.g_L = g
        self._table = np.hstack([self.w_L, self.alpha_L, self.f_L, self.g_L])

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(w_L, alpha_L, f_L, g_L)`` at camera time ``t`` (linear interpolation; held at the ends)."""
        tt = self.t
        if t <= tt[0]:
            row = self._table[0]
        elif t >= tt[-1]:
            row = self._table[-1]
        else:
            j = int(np.searchsorted(tt, t, side="right"))
            a = (t - tt[j - 1]) / (tt[j] - tt[j - 1])
            row = self._table[j - 1] + a * (self._table[j] - self._table[j - 1])
        return row[0:3], row[3:6], row[6:9], row[9:12]

    def gravity_direction_L(self, t: float) -> tuple[float, float, float]:
        """Gravity's unit direction in L at camera time ``t``."""
        g = self.at(t)[3]
        n = math.sqrt(float(g @ g))
        return (float(g[0] / n), float(g[1] / n), float(g[2] / n))


class ConstantRateRover:
    """``--rover-model constant-velocity`` (no rover IMU): the rover's rate ``w_L`` estimated from the
    PnP attitudes and the UAV's gyro, held constant between fixes (a random walk, low-passed).

    The UAV gyro integrates ``R_WB`` in an inertial frame W (taken as L at the first fix); each PnP
    fix gives ``R_WL = R_WB R_LB^T``, and the rotation of L over the last ``baseline_s``,
    ``Log(R_WL(t - b)^T R_WL(t)) / b``, is a measurement of ``w_L`` that a first-order filter of time
    constant ``tau_s`` smooths (a single fix's attitude noise over 10 ms would be tens of deg/s).
    Gravity in L is turned by ``-w_L`` from the rig's direction. The rover's linear acceleration is
    not modelled here (constant velocity): the TDKF's acceleration-bias state takes it, with the
    larger random walk the runner gives it. :meth:`at` has :class:`RoverMotion`'s interface with the
    terms a constant-velocity rover has: ``alpha_L = 0``, ``f_L = -g_L`` (use it with ``t_LR = 0``).
    """

    def __init__(self, gravity_L: np.ndarray, *, baseline_s: float = 0.3, tau_s: float = 0.5):
        self.g0 = np.asarray(gravity_L, dtype=np.float64).copy()
        self.baseline_s = float(baseline_s)
        self.tau_s = float(tau_s)
        self.t_LR = np.zeros(3)
        self.reset()

    def reset(self) -> None:
        self.R_WB: np.ndarray | None = None
        self.w_L = np.zeros(3)
        self.g_L = self.g0.copy()
        self._hist: list[tuple[float, np.ndarray]] = []
        self._t_last_fix: float | None = None

    def propagate(self, dt: float, gyro_B: np.ndarray) -> None:
        """One UAV IMU step: ``R_WB`` by the (bias-corrected) gyro, ``g_L`` by ``-w_L``."""
        from scipy.spatial.transform import Rotation

        if self.R_WB is not None:
            self.R_WB = self.R_WB @ Rotation.from_rotvec(np.asarray(gyro_B) * dt).as_matrix()
        w = self.w_L
        if w.any():
            self.g_L = Rotation.from_rotvec(w * dt).as_matrix().T @ self.g_L

    def fix(self, t: float, R_LB: np.ndarray) -> None:
        """A PnP attitude ``R_LB`` at camera time ``t``: the rate measurement and its filter."""
        from scipy.spatial.transform import Rotation

        if self.R_WB is None:
            self.R_WB = np.array(R_LB, dtype=np.float64)
        R_WL = self.R_WB @ np.asarray(R_LB).T
        hist = self._hist
        old = None
        while hist and hist[0][0] <= t - self.baseline_s:
            old = hist.pop(0)
        if old is not None:
            hist.insert(0, old)  # keep the newest one at least baseline_s old
            dt_b = t - old[0]
            z = Rotation.from_matrix(old[1].T @ R_WL).as_rotvec() / dt_b
            dt_f = t - self._t_last_fix if self._t_last_fix is not None else 0.0
            k = min(1.0, dt_f / self.tau_s)
            self.w_L = self.w_L + k * (z - self.w_L)
        hist.append((t, R_WL))
        self._t_last_fix = t

    def at(self, t: float):
        return self.w_L, np.zeros(3), -self.g_L, self.g_L
