"""The rover's motion for the live back end: its IMU as it arrives, and what happens when it stops.

:class:`LiveRoverMotion` is :class:`~nvbm.backend.rover.RoverMotion` fed sample by sample (the same
``w_L``, ``f_L``, ``alpha_L`` and ``g_L``, the same relative kinematics in
:class:`~nvbm.backend.pipeline.BackEnd`): ``g_L`` starts, as offline, from the mean rover
accelerometer over the first ``tilt_init_s`` and is then integrated from the rover gyro a sample
at a time; ``alpha_L`` is the same Savitzky-Golay derivative, recomputed over the newest two
windows at each sample (a sample half a window old has the offline value; the newest ones the end
fit, as at the end of a recording). The table is kept on the rover IMU's clock and read at
``t_camera - offset_s``, where ``offset_s`` = the rig's ``[rover_imu] time_offset_s`` plus the live
clock-sync estimate (:mod:`nvbm.messages.clocksync`), so a new estimate never reorders samples.

:class:`LiveRover` is the object the back end's :class:`BackEnd` holds as its ``rover`` and the
state machine of the rover IMU stream:

- ``absent``: nothing heard yet; ``ok``: a sample within ``stale_s`` (wall time of arrival);
  ``stale``: nothing for longer than that.
- the model in use: ``--rover-model static`` and ``constant-velocity`` stay as asked. ``imu`` runs
  :class:`LiveRoverMotion` while the stream is ``ok`` and falls back to the constant-velocity model
  (:class:`~nvbm.backend.rover.ConstantRateRover`) while it is ``absent`` or ``stale``. The default
  (``None``: auto) is ``static`` (the paper's model, as offline without a rover IMU) until the rover
  IMU model can first run (a rover IMU heard and its first ``tilt_init_s`` in), then as ``imu``;
  ``imu`` asked for runs the constant-velocity model until then.
- a stream that stops while the UAV's data lags it (a loaded host; a rover player that ended first):
  its samples still reach the filter's time, so the model stays ``imu`` (state ``stale``) until the
  UAV's data passes the last one.
- fallback: the constant-velocity model runs in the background all along (its rate estimate from
  the PnP attitudes and the UAV gyro stays warm); at the switch it takes the rover IMU's last rate
  and gravity direction (the state carried over), the TDKF's bias state takes the step of its input
  (the rover's linear acceleration and lever-arm terms the IMU model had, :meth:`model_input`, so the
  filter's acceleration carries on), its random walk goes to
  :data:`~nvbm.backend.rover.CV_ACCEL_BIAS_RANDOM_WALK`; when the stream resumes, the IMU model
  restarts from the constant-velocity model's gravity direction (no ``tilt_init_s`` wait) and the
  random walk goes back.
- a smoother without a TDKF in its process (``fallback="static"``, :mod:`nvbm.backend.rover_node`)
  falls back to ``static`` instead, with the rover IMU's last gravity direction carried over: no
  PnP fix and no filter would update a held rate there.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from nvbm.messages.feedback import ROVER_IMU_STATES, ROVER_MODEL_CODES
from nvbm.messages.rig import RoverImu

from .rover import CV_ACCEL_BIAS_RANDOM_WALK, ROVER_MODELS, ConstantRateRover, RoverModelError, RoverMotion

log = logging.getLogger(__name__)

__all__ = ["LiveRoverMotion", "LiveRover", "live_rover_model"]


def live_rover_model(value: str | None, rig) -> str | None:
    """``nvbm backend --rover-model value`` checked against the rig: ``None`` (auto), or the model."""
    if value is None:
        return None
    if value not in ROVER_MODELS:
        raise RoverModelError(f"--rover-model {value!r}: expected static, constant-velocity or imu (default: imu "
                              "once the rover IMU is heard on nvbm/<rover>/rover_imu and the rig has [rover_imu], "
                              "static until then)")
    if value == "imu" and getattr(rig, "rover_imu", None) is None:
        raise RoverModelError(f"--rover-model imu: the rig {getattr(rig, 'source', '')} has no [rover_imu] table; "
                              "expected one (or --rover-model static)")
    return value


def savgol_derivative_coefficients(n_win: int, pos: int, delta: float) -> np.ndarray:
    """``scipy.signal.savgol_coeffs(n_win, 2, deriv=1, delta=delta, pos=pos, use="dot")`` (to ~1e-13): the
    first derivative at ``pos`` of the quadratic least-squares fit over the window, by numpy (importing
    ``scipy.signal`` takes seconds: a back-end process would join its streams that much later)."""
    x = np.arange(n_win, dtype=np.float64) - pos
    return np.linalg.pinv(np.vander(x, 3, increasing=True))[1] / delta


class LiveRoverMotion(RoverMotion):
    """:class:`RoverMotion` built sample by sample (module docstring); ``at(t)`` on the camera clock."""

    def __init__(self, cfg: RoverImu, *, gravity: float, alpha_window_s: float = 0.1, tilt_init_s: float = 0.5,
                 keep_s: float = 30.0, g_L0: np.ndarray | None = None):
        self.cfg = cfg
        self.gravity = float(gravity)
        self.alpha_window_s = float(alpha_window_s)
        self.tilt_init_s = float(tilt_init_s)
        self.keep_s = float(keep_s)
        self.offset_s = float(cfg.time_offset_s)  # rover IMU clock -> camera clock (nominal + clock sync)
        # the rows in a buffer that grows by doubling, [self._i0, self._n) in use: an append costs no copy
        self._bt = np.empty(1024)  # rover IMU clock
        self._btab = np.empty((1024, 12))
        self._i0 = self._n = 0
        self._coef = None  # (window, half, centred coefficients, end-fit coefficients) of alpha_L
        self._g_seed = None if g_L0 is None else np.asarray(g_L0, dtype=np.float64).copy()
        self.ready = False  # gravity's direction known (tilt_init_s of samples, or a seed)
        self.n = 0

    def add(self, t_rover: float, f_R, w_R) -> bool:
        """One sample (rover IMU clock, frame R); False for a non-finite or repeated one."""
        t_rover = float(t_rover)
        f_R = np.asarray(f_R, dtype=np.float64)
        w_R = np.asarray(w_R, dtype=np.float64)
        if not (math.isfinite(t_rover) and np.isfinite(f_R).all() and np.isfinite(w_R).all()):
            return False
        if self.t.shape[0] and t_rover <= self.t[-1]:
            return False
        R = self.cfg.R_LR
        w_L, f_L = R @ w_R, R @ f_R
        if self._n == self._bt.shape[0]:
            self._grow()
        self._bt[self._n] = t_rover
        self._btab[self._n] = np.concatenate([w_L, np.zeros(3), f_L, np.full(3, np.nan)])
        self._n += 1
        self.n += 1
        if self.ready:
            self._integrate_gravity(self.t.shape[0] - 1)
        elif self._g_seed is not None:
            self._table[-1, 9:12] = self._g_seed
            self.ready = True
        elif t_rover - self.t[0] >= self.tilt_init_s:
            # as offline: the mean rover accelerometer over the first tilt_init_s, then the gyro
            n0 = max(1, int(np.searchsorted(self.t, self.t[0] + self.tilt_init_s)))
            f0 = self._table[:n0, 6:9].mean(axis=0)
            nf = float(np.linalg.norm(f0))
            self._table[0, 9:12] = (-f0 / nf if nf > 0 else np.array([0.0, 0.0, -1.0])) * self.gravity
            for k in range(1, self.t.shape[0]):
                self._integrate_gravity(k)
            self.ready = True
        self._alpha_tail()
        self._trim()
        return True

    def _integrate_gravity(self, k: int) -> None:
        """``g_L(k) = Exp(phi)^T g_L(k-1)``, ``phi`` the mid-step rate times the step (RoverMotion's, by
        Rodrigues' formula: a sample's worth, without building a rotation object)."""
        tab, dt = self._table, self.t[k] - self.t[k - 1]
        phi = 0.5 * (tab[k, 0:3] + tab[k - 1, 0:3]) * dt
        g = tab[k - 1, 9:12]
        th = math.sqrt(float(phi @ phi))
        if th < 1e-12:
            tab[k, 9:12] = g
            return
        u = phi / th
        c, s = math.cos(th), math.sin(th)
        ux, uy, uz = u.tolist()
        gx, gy, gz = g.tolist()
        cross = np.array((uy * gz - uz * gy, uz * gx - ux * gz, ux * gy - uy * gx))
        tab[k, 9:12] = g * c - s * cross + (1.0 - c) * (ux * gx + uy * gy + uz * gz) * u

    def _alpha_tail(self) -> None:
        """``alpha_L`` of the newest rows: ``savgol_filter(..., mode="interp")``'s values as offline, by its
        coefficients (a 21x3 product a sample, not a refit): the row half a window old gets the centred
        derivative (its final value), the newer ones the fit of the last window at their positions (and,
        once, the first rows the fit of the first window)."""
        n = self.t.shape[0]
        if self._coef is None:
            if n < 5:
                return
            self._set_coefficients()
        n_win, half, centre, edge = self._coef
        if n < n_win:
            return
        tab = self._table
        w = tab[n - n_win :, 0:3]
        if n == n_win and self.n == n_win:  # the stream's first window: its start fit, as offline
            tab[:half, 3:6] = self._coef_start @ w
        tab[n - 1 - half, 3:6] = centre @ w
        tab[n - half :, 3:6] = edge @ w

    def _set_coefficients(self) -> None:
        dt = float(np.median(np.diff(self.t[: min(self.t.shape[0], 50)])))
        n_win = max(5, int(round(self.alpha_window_s / dt)) | 1)
        half = n_win // 2
        c = [savgol_derivative_coefficients(n_win, p, dt) for p in range(n_win)]
        self._coef = (n_win, half, c[half], np.array(c[n_win - half :]))
        self._coef_start = np.array(c[:half])

    @property
    def t(self) -> np.ndarray:
        return self._bt[self._i0 : self._n]

    @property
    def _table(self) -> np.ndarray:
        return self._btab[self._i0 : self._n]

    def _grow(self) -> None:
        """Room for more rows: the rows in use moved to the front, the buffer doubled if they fill half."""
        m = self._n - self._i0
        cap = self._bt.shape[0] * (2 if m > self._bt.shape[0] // 2 else 1)
        bt, btab = np.empty(cap), np.empty((cap, 12))
        bt[:m], btab[:m] = self._bt[self._i0 : self._n], self._btab[self._i0 : self._n]
        self._bt, self._btab, self._i0, self._n = bt, btab, 0, m

    def _trim(self) -> None:
        """Forget rows older than ``keep_s`` (the back end may read that far behind the newest: a UAV
        stream that lags the rover's)."""
        k = int(np.searchsorted(self.t, self.t[-1] - self.keep_s))
        self._i0 += k

    def at(self, t: float):
        return RoverMotion.at(self, float(t) - self.offset_s)

    @property
    def t_cam_last(self) -> float | None:
        return float(self.t[-1]) + self.offset_s if self.t.shape[0] else None


class LiveRover:
    """The back end's rover model and the rover IMU stream's state (module docstring).

    Args:
        rig: the rig (its ``[rover_imu]``, when any, and gravity).
        requested: ``--rover-model``: ``None`` (auto), ``static``, ``constant-velocity`` or ``imu``.
        stale_s: the stream is ``stale`` after this long without a sample (wall time of arrival).
        accel_bias_random_walk: the TDKF's own value, restored when the IMU model takes over again.
        fallback: the model while the IMU model cannot run: ``constant-velocity`` (the TDKF's, whose
            PnP fixes and gyro drive it) or ``static`` (a smoother without a TDKF beside it, which
            nothing would drive: :mod:`nvbm.backend.rover_node`); ``--rover-model
            constant-velocity`` then also runs ``static``.
        who: the estimator the log lines name (``filter``, ``smoother``).
    """

    def __init__(self, rig, requested: str | None = None, *, stale_s: float = 0.3,
                 accel_bias_random_walk: float = 0.02, fallback: str = "constant-velocity", who: str = "filter"):
        if fallback not in ("constant-velocity", "static"):
            raise ValueError(f"LiveRover.fallback: expected constant-velocity or static, got {fallback!r}")
        self.rig = rig
        self.fallback = fallback
        self.who = who
        self.cfg: RoverImu | None = getattr(rig, "rover_imu", None)
        self.requested = live_rover_model(requested, rig)
        self.stale_s = float(stale_s)
        self.rw_default = float(accel_bias_random_walk)
        self.state = "absent"
        self.heard = False
        self.was_ready = False  # the IMU model has run (auto: static before)
        self.cv = ConstantRateRover(rig.imu.gravity_L)
        self.imu: LiveRoverMotion | None = None
        self.offset_s = 0.0  # the clock-sync correction (clock_UAV - clock_rover), on top of the rig's
        self.t_uav: float | None = None  # the filter's newest time (camera clock)
        self.last_model = "static"  # the model before the newest change
        self.last_rx_s: float | None = None  # monotonic s of the newest sample
        self.last_rx_wall_s: float | None = None  # wall s (time.time()) of the newest sample
        self.samples = 0
        self.rejected = 0
        self.changes = 0
        self.model = self._model()

    # ------------------------------------------------------------ the model in use
    def _model(self) -> str:
        req = self.requested
        if req in ("static", "constant-velocity"):
            return req if req == "static" or self.fallback == "constant-velocity" else "static"
        if req is None and not self.was_ready:  # auto: the paper's model until the IMU model can run
            return "static"
        if self.cfg is None:  # heard, but no [rover_imu] to use it with (auto): the paper's model
            return "static"
        ok = self.state == "ok" or (self.state == "stale" and self.covered())
        return "imu" if ok and self.imu is not None and self.imu.ready else self.fallback

    @property
    def active(self):
        """What the filter reads: the IMU model or the constant-velocity one (``None``: static)."""
        if self.model == "static":
            return None
        return self.imu if self.model == "imu" else self.cv

    # ------------------------------------------------------------ BackEnd's rover interface
    def at(self, t: float):
        self.t_uav = t  # the filter's newest time (camera clock): how far the rover IMU's samples still reach
        return self.active.at(t)

    def covered(self) -> bool:
        """The rover IMU's samples still reach the filter's time (a stream that stopped while the UAV's data
        lags it: its samples serve until the UAV's data passes the last one)."""
        last = None if self.imu is None else self.imu.t_cam_last
        return last is not None and self.t_uav is not None and self.t_uav <= last + 0.02

    def model_input(self, model: str, t: float, p_L, v_L) -> np.ndarray:
        """The TDKF input of ``model`` at ``t`` without the UAV's own term ``R_LB f_B`` (the same in every
        model): the difference of two is the input's step at a switch (:meth:`Tdkf.shift_input`)."""
        from .rover import relative_accel_L

        if model == "static":
            return np.asarray(self.rig.imu.gravity_L, dtype=np.float64)
        obj = self.imu if model == "imu" else self.cv
        w, alpha, f, _g = obj.at(t)
        t_LR = self.cfg.t_LR if model == "imu" else self.cv.t_LR
        return relative_accel_L(np.eye(3), np.zeros(3), f, w, alpha, p_L, v_L, t_LR)

    def propagate(self, dt: float, gyro_B) -> None:
        self.cv.propagate(dt, gyro_B)  # in the background too: a warm rate estimate for a fallback

    def fix(self, t: float, R_LB) -> None:
        self.cv.fix(t, R_LB)

    def reset(self) -> None:
        self.cv.reset()

    @property
    def t_LR(self) -> np.ndarray:
        return self.cfg.t_LR if self.model == "imu" else self.cv.t_LR

    # ------------------------------------------------------------ the stream
    def set_clock_offset(self, offset_s: float) -> None:
        """The clock-sync estimate ``clock_UAV - clock_rover`` (s), added to the rig's nominal offset."""
        self.offset_s = float(offset_s)
        if self.imu is not None:
            self.imu.offset_s = float(self.cfg.time_offset_s) + self.offset_s

    def add(self, samples: np.ndarray, now_s: float, wall_s: float) -> str | None:
        """Rover IMU rows (``ROVER_IMU_DTYPE``/``IMU_DTYPE``: rover IMU clock) arrived at monotonic ``now_s``.
        Returns a description of a change of state or model (``None``: none)."""
        self.heard = True
        if self.cfg is None:
            self.state = "ok"
            self.last_rx_s, self.last_rx_wall_s = now_s, wall_s
            return self._update(None)
        resumed = self.state == "stale"
        if self.imu is None or resumed:
            # (a resumed stream: the constant-velocity model's gravity direction carried over)
            seed = self.cv.g_L.copy() if resumed else None
            self.imu = LiveRoverMotion(self.cfg, gravity=self.rig.imu.gravity, g_L0=seed)
            self.set_clock_offset(self.offset_s)
        for t, ax, ay, az, gx, gy, gz in samples.tolist():
            if self.imu.add(t, (ax, ay, az), (gx, gy, gz)):
                self.samples += 1
            else:
                self.rejected += 1
        self.last_rx_s, self.last_rx_wall_s = now_s, wall_s
        self.state = "ok"
        self.was_ready = self.was_ready or self.imu.ready
        return self._update("the rover IMU is back" if resumed else None)

    def check(self, now_s: float) -> str | None:
        """The staleness check (monotonic ``now_s``); a description of the change, or ``None``."""
        if self.state == "ok" and self.last_rx_s is not None and now_s - self.last_rx_s > self.stale_s:
            self.state = "stale"
            why = f"no rover IMU sample for {now_s - self.last_rx_s:.2f} s (> {self.stale_s:g} s)"
            if self.model == "imu" and self.covered():
                why += (f"; its samples reach t = {self.imu.t_cam_last:.3f} s, {self.imu.t_cam_last - self.t_uav:.2f} s "
                        "past the UAV's data: the IMU model goes on until then")
            return self._update(why)
        if self.state == "stale" and self.model == "imu" and not self.covered():
            return self._update("the UAV's data passed the rover IMU's last sample")
        return None

    def _update(self, why: str | None) -> str | None:
        old = self.model
        self.model = self._model()
        if self.model == old and why is None:
            return None
        self.changes += 1
        self.last_model = old
        if old == "imu" and self.model == self.fallback and self.imu is not None:
            w_L, _a, _f, g_L = self.imu.at(self.imu.t_cam_last)
            self.cv.w_L, self.cv.g_L = np.array(w_L), np.array(g_L)  # the state carried over
            if self.fallback == "static":  # (the rate is not held: nothing would correct it)
                return (f"{why}: the {self.who} falls back to the static rover model (the rover's last gravity "
                        "direction carried over)")
            return (f"{why}: the {self.who} falls back to the constant-velocity rover model (the rover's last rate "
                    f"{np.degrees(np.linalg.norm(w_L)):.1f} deg/s and gravity direction carried over)")
        if self.model == "imu" and old != "imu":
            how = ("gravity direction carried over from the constant-velocity model" if old == "constant-velocity"
                   and self.imu is not None and self.imu._g_seed is not None else
                   "gravity direction carried over" if self.imu is not None and self.imu._g_seed is not None else
                   f"gravity direction from its first {self.imu.tilt_init_s:g} s")
            return f"{why or 'rover IMU heard'}: the {self.who} uses the rover IMU model ({how})"
        return f"{why or 'rover IMU'}: rover model {self.model}" + ("" if old == self.model else f" (was {old})")

    def tdkf_random_walk(self) -> float:
        """The TDKF's acceleration-bias random walk for the model in use."""
        return CV_ACCEL_BIAS_RANDOM_WALK if self.model == "constant-velocity" else self.rw_default

    def counters(self) -> dict[str, float]:
        return {"rover_imu.state": ROVER_IMU_STATES.index(self.state),
                "rover_model": ROVER_MODEL_CODES.index(self.model),
                "rover_imu.samples": self.samples, "rover_imu.rejected": self.rejected,
                "rover_imu.changes": self.changes,
                "rover_imu.last_rx_wall_s": float("nan") if self.last_rx_wall_s is None else self.last_rx_wall_s,
                "rover_imu.clock_offset_ms": self.offset_s * 1e3}
