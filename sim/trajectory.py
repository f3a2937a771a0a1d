"""Quadrotor trajectories: smooth waypoint flight, thrust-consistent attitude, real vibration.

Position is piecewise polynomial: rest-to-rest straight legs with the septic profile
``s(tau) = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7`` (zero velocity, acceleration and jerk at
both ends, so the attitude and the angular rate are continuous; C3), plus a slow hover wander
(sums of sines, faded in by the take-off) and a small linear motor vibration. Every term is
differentiated analytically, so velocity and acceleration are exact.

Attitude (frame B: x forward toward the rover, y left, z up along the thrust):
``z_B = (a_nom - g_L) / |.|`` with ``a_nom`` the flight acceleration (without the vibration,
which shakes the frame, not the thrust vector) and ``g_L`` true gravity in L (``[0, 0, -g]`` for a
level rover, tilted on a slope: ``Physics.rover_tilt_deg``); the heading ``x_c`` is the direction
to the look-at point in L's x-y plane, turned by a small yaw wander; ``y_B = z_B x x_c / |.|``,
``x_B = y_B x z_B``; then the motor wobble ``R_LB = R_nom Exp(w(t))`` with ``w`` sines in B.
The body rate ``omega_B`` (``R^T dR/dt = [omega_B]x``) is the 5-point, 4th-order central
difference of ``Log(R(t)^T R(t + j h))`` at h = 0.1 ms, exact to ~1e-9 rad/s.

All times are the camera clock, seconds; positions in L, metres. Way-points, the ground idle and
the vertical take-off are in L's coordinates also when the rover is tilted (the UAV flies relative
to the sloped rover; only the thrust direction follows true gravity).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from nvbm.messages.events import make_poses

from .errors import SimError
from .physics import Physics

#: Max of s''(tau) for the septic rest-to-rest profile: peak acceleration = 7.51 * dist / T^2.
_SEPTIC_PEAK_ACC = 7.5132
_OMEGA_STEP_S = 1e-4


@dataclass(frozen=True)
class TrajectorySpec:
    """What the UAV flies: idle on the ground, take off vertically, then hover or loop waypoints.

    Attributes:
        start_xy: take-off point (x, y) in L, metres.
        ground_z_m: IMU height while landed, metres.
        ground_idle_s: time idling on the ground before take-off, seconds.
        takeoff_alt_m: hover altitude after take-off (IMU z in L), metres.
        takeoff_s: take-off (climb) duration, seconds.
        loop: waypoints (x, y, z) in L flown after the take-off in a closed loop, repeated until the
            end; empty = hover at the take-off point.
        max_accel_mps2: peak acceleration of each leg (sets its duration), m/s^2.
        hold_s: hover time at each waypoint, seconds.
        look_at: point in L the camera is yawed toward (the rover), metres.
        wander_m: amplitude of the slow hover wander per horizontal axis (half on z), metres.
        wander_hz: frequency range of the wander sines, Hz.
        yaw_wander_deg: amplitude of the slow yaw wander, degrees.
    """

    start_xy: tuple[float, float] = (-5.0, 0.0)
    ground_z_m: float = 0.15
    ground_idle_s: float = 1.0
    takeoff_alt_m: float = 1.5
    takeoff_s: float = 3.0
    loop: tuple[tuple[float, float, float], ...] = ()
    max_accel_mps2: float = 0.8
    hold_s: float = 1.0
    look_at: tuple[float, float, float] = (0.0, 0.0, 1.5)
    wander_m: float = 0.03
    wander_hz: tuple[float, float] = (0.15, 0.6)
    yaw_wander_deg: float = 1.0


# ---------------------------------------------------------------------------------------------
# Septic rest-to-rest profile and its derivatives


def _septic(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """s, s', s'' of the septic profile at tau in [0, 1] (derivatives w.r.t. tau)."""
    t2 = tau * tau
    t3 = t2 * tau
    t4 = t3 * tau
    s = t4 * (35.0 - 84.0 * tau + 70.0 * t2 - 20.0 * t3)
    ds = t3 * (140.0 - 420.0 * tau + 420.0 * t2 - 140.0 * t3)
    dds = t2 * (420.0 - 1680.0 * tau + 2100.0 * t2 - 840.0 * t3)
    return s, ds, dds


def _skew(v: np.ndarray) -> np.ndarray:
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def _exp_so3(w: np.ndarray) -> np.ndarray:
    """Rodrigues: (N, 3) rotation vectors -> (N, 3, 3)."""
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = _skew(w)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    return np.eye(3) + a * K + b * (K @ K)


@dataclass(frozen=True)
class _Sines:
    """Sum of sines per axis: x(t) = sum_i A_i sin(2 pi f_i t + phi_i), shapes (M, 3)."""

    amp: np.ndarray
    freq_hz: np.ndarray
    phase: np.ndarray

    def eval(self, t: np.ndarray, order: int = 0) -> np.ndarray:
        w = 2.0 * np.pi * self.freq_hz  # (M, 3)
        arg = w[None] * t[:, None, None] + self.phase[None]
        # d^n/dt^n sin(wt + phi) = w^n sin(wt + phi + n pi/2)
        return np.sum(self.amp[None] * w[None] ** order * np.sin(arg + order * np.pi / 2.0), axis=1)

    @staticmethod
    def zero() -> "_Sines":
        z = np.zeros((1, 3))
        return _Sines(z, np.ones((1, 3)), z)

    @staticmethod
    def draw(rng: np.random.Generator, n: int, amp: np.ndarray, f_range: tuple[float, float]) -> "_Sines":
        lo, hi = f_range
        freq = rng.uniform(lo, hi, size=(n, 3))
        phase = rng.uniform(0.0, 2.0 * np.pi, size=(n, 3))
        return _Sines(np.broadcast_to(np.asarray(amp, dtype=float), (n, 3)).copy(), freq, phase)


def body_rate(rotation, t: np.ndarray) -> np.ndarray:
    """Body rate ``R^T dR/dt`` of a rotation function: 5-point central difference of the log map."""
    h = _OMEGA_STEP_S
    R0T = np.swapaxes(rotation(t), 1, 2)
    phi = {j: Rotation.from_matrix(R0T @ rotation(t + j * h)).as_rotvec() for j in (-2, -1, 1, 2)}
    return (-phi[2] + 8.0 * phi[1] - 8.0 * phi[-1] + phi[-2]) / (12.0 * h)


def continuous_quat(R: np.ndarray) -> np.ndarray:
    """(N, 4) xyzw quaternions of rotations R, the sign kept continuous and the first with w >= 0."""
    q = Rotation.from_matrix(R).as_quat()
    if len(q) > 1:
        flip = np.sum(q[1:] * q[:-1], axis=1) < 0.0
        q = q * np.cumprod(np.concatenate([[1.0], np.where(flip, -1.0, 1.0)]))[:, None]
    return -q if q[0, 3] < 0 else q


def thrust_frame(a: np.ndarray, gravity: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """(N, 3, 3) a multirotor's nominal attitude: ``z_B`` along its thrust ``a - g``, heading ``psi``."""
    z = a - gravity[None]
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    xc = np.stack([np.cos(psi), np.sin(psi), np.zeros_like(psi)], axis=1)
    y = np.cross(z, xc)
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    return np.stack([np.cross(y, z), y, z], axis=2)


def draw_disturbances(physics: Physics, seed: int, wander_m: float, wander_hz: tuple[float, float],
                      yaw_wander_deg: float) -> tuple[_Sines, _Sines, _Sines, _Sines]:
    """(wander, yaw wander, linear vibration, attitude vibration) of a hovering UAV, drawn from ``seed``.

    The linear vibration is a position amplitude chosen so that its acceleration amplitude is
    ``physics.vibration_accel_mps2``; each is zero when the physics switches it off.
    """
    rng_w = np.random.default_rng([seed, 101])
    rng_v = np.random.default_rng([seed, 102])
    rng_l = np.random.default_rng([seed, 103])
    if physics.wander:
        amp = np.array([wander_m, wander_m, 0.5 * wander_m]) / np.sqrt(2.0)
        wander = _Sines.draw(rng_w, 2, amp, wander_hz)
        yaw = _Sines.draw(rng_w, 1, np.array([np.deg2rad(yaw_wander_deg), 0.0, 0.0]), wander_hz)
    else:
        wander, yaw = _Sines.zero(), _Sines.zero()
    if physics.vibration_deg > 0:
        vib_att = _Sines.draw(rng_v, 1, np.full(3, np.deg2rad(physics.vibration_deg)), physics.vibration_hz)
    else:
        vib_att = _Sines.zero()
    if physics.vibration_accel_mps2 > 0:
        lin = _Sines.draw(rng_l, 1, np.ones(3), physics.vibration_accel_hz)
        vib_lin = _Sines(physics.vibration_accel_mps2 / (2.0 * np.pi * lin.freq_hz) ** 2, lin.freq_hz, lin.phase)
    else:
        vib_lin = _Sines.zero()
    return wander, yaw, vib_lin, vib_att


class VibratingMotion:
    """Position, velocity and acceleration of a motion: its ``_nominal(t)`` plus the linear vibration ``vib_lin``."""

    vib_lin: _Sines

    def _nominal(self, t: np.ndarray):  # pragma: no cover (abstract)
        raise NotImplementedError

    def position(self, t) -> np.ndarray:
        """(N, 3) position, metres."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        return self._nominal(t)[0] + self.vib_lin.eval(t, 0)

    def velocity(self, t) -> np.ndarray:
        """(N, 3) velocity, m/s."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        return self._nominal(t)[1] + self.vib_lin.eval(t, 1)

    def acceleration(self, t) -> np.ndarray:
        """(N, 3) acceleration (kinematic, without gravity), m/s^2."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        return self._nominal(t)[2] + self.vib_lin.eval(t, 2)


@dataclass(frozen=True)
class Trajectory(VibratingMotion):
    """The UAV's exact motion ``T_LB(t)``: evaluate at any camera-clock times (vectorised).

    Build with :func:`build_trajectory`. ``t`` arguments are (N,) seconds; outside the schedule
    the UAV holds its first/last waypoint (vibration and wander continue).
    """

    seg_t0: np.ndarray  # (S,) segment start times
    seg_T: np.ndarray  # (S,) segment durations
    seg_p0: np.ndarray  # (S, 3) segment start positions
    seg_dp: np.ndarray  # (S, 3) segment displacement
    takeoff_t0: float
    takeoff_s: float
    look_at: np.ndarray
    gravity_L: np.ndarray  # (3,) true gravity in L, m/s^2
    wander: _Sines
    yaw_wander: _Sines  # only column 0 used, radians
    vib_lin: _Sines  # position amplitude, metres
    vib_att: _Sines  # rotation vector amplitude in B, radians
    end_s: float = field(default=np.inf)

    # --- translation ---------------------------------------------------------------------------

    def _segments(self, t: np.ndarray):
        i = np.clip(np.searchsorted(self.seg_t0, t, side="right") - 1, 0, len(self.seg_t0) - 1)
        T = self.seg_T[i]
        tau = np.clip((t - self.seg_t0[i]) / T, 0.0, 1.0)
        s, ds, dds = _septic(tau)
        dp = self.seg_dp[i]
        p = self.seg_p0[i] + s[:, None] * dp
        v = (ds / T)[:, None] * dp
        a = (dds / T**2)[:, None] * dp
        return p, v, a

    def _envelope(self, t: np.ndarray):
        """Wander fade-in e(t) over the take-off and its first two derivatives."""
        tau = np.clip((t - self.takeoff_t0) / self.takeoff_s, 0.0, 1.0)
        s, ds, dds = _septic(tau)
        return s, ds / self.takeoff_s, dds / self.takeoff_s**2

    def _wander(self, t: np.ndarray):
        e, de, dde = self._envelope(t)
        w0, w1, w2 = (self.wander.eval(t, k) for k in range(3))
        p = e[:, None] * w0
        v = de[:, None] * w0 + e[:, None] * w1
        a = dde[:, None] * w0 + 2.0 * de[:, None] * w1 + e[:, None] * w2
        return p, v, a

    def _nominal(self, t: np.ndarray):
        """Flight position/velocity/acceleration without the motor vibration."""
        p, v, a = self._segments(t)
        wp, wv, wa = self._wander(t)
        return p + wp, v + wv, a + wa

    # --- rotation ------------------------------------------------------------------------------

    def rotation(self, t) -> np.ndarray:
        """(N, 3, 3) ``R_LB``: columns are B's axes in L."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        p, _, a = self._nominal(t)
        d = self.look_at[None, :2] - p[:, :2]
        psi = np.arctan2(d[:, 1], d[:, 0])
        e, _, _ = self._envelope(t)
        R_nom = thrust_frame(a, self.gravity_L, psi + e * self.yaw_wander.eval(t, 0)[:, 0])
        return R_nom @ _exp_so3(self.vib_att.eval(t, 0))

    def angular_velocity(self, t) -> np.ndarray:
        """(N, 3) body rate ``omega_B`` in B, rad/s (``R_LB^T dR_LB/dt = [omega_B]x``)."""
        return body_rate(self.rotation, np.atleast_1d(np.asarray(t, dtype=np.float64)))

    def poses(self, t) -> np.ndarray:
        """``POSE_DTYPE`` array of ``T_LB`` at times t (quaternion sign kept continuous)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        return make_poses(t, self.position(t), continuous_quat(self.rotation(t)))


def _schedule(spec: TrajectorySpec, end_s: float):
    """Segments (t0, T, p0, dp) covering [0, end_s]: idle, take-off, legs and holds."""
    sx, sy = spec.start_xy
    ground = np.array([sx, sy, spec.ground_z_m])
    up = np.array([sx, sy, spec.takeoff_alt_m])
    segs = [(0.0, max(spec.ground_idle_s, 1e-3), ground, np.zeros(3))]
    t = segs[0][1]
    segs.append((t, spec.takeoff_s, ground, up - ground))
    t += spec.takeoff_s
    here = up
    loop = [np.asarray(w, dtype=np.float64) for w in spec.loop]
    k = 0
    while t < end_s:
        segs.append((t, max(spec.hold_s, 1e-3) if loop else max(end_s - t, 1.0), here, np.zeros(3)))
        t += segs[-1][1]
        if not loop:
            break
        target = loop[k % len(loop)]
        dist = float(np.linalg.norm(target - here))
        if dist > 1e-9:
            T = float(np.sqrt(_SEPTIC_PEAK_ACC * dist / spec.max_accel_mps2))
            segs.append((t, T, here, target - here))
            t += T
        here = target
        k += 1
    t0 = np.array([s[0] for s in segs])
    T = np.array([s[1] for s in segs])
    p0 = np.array([s[2] for s in segs])
    dp = np.array([s[3] for s in segs])
    return t0, T, p0, dp


def build_trajectory(spec: TrajectorySpec, physics: Physics, gravity, end_s: float, seed: int) -> Trajectory:
    """The exact trajectory for a spec, the physics' vibration and wander, drawn from ``seed``.

    Args:
        end_s: the schedule covers at least [0, end_s] (camera clock, seconds).
        gravity: true gravity in L, a (3,) vector in m/s^2 (the true rig's ``imu.gravity_L``); a
            scalar ``g`` means a level rover, ``[0, 0, -g]``. Sets the thrust direction, hence the
            tilt for a given acceleration.
    """
    g = np.asarray(gravity, dtype=np.float64)
    g_L = np.array([0.0, 0.0, -float(g)]) if g.ndim == 0 else g.reshape(-1)
    if g_L.shape != (3,) or not np.all(np.isfinite(g_L)) or g_L[2] >= 0.0:
        raise SimError(f"build_trajectory: gravity: expected g > 0 or a finite (3,) vector pointing down "
                       f"(z < 0) in L, got {gravity!r}")
    if spec.takeoff_s <= 0 or spec.max_accel_mps2 <= 0:
        raise SimError(
            f"TrajectorySpec: takeoff_s and max_accel_mps2 must be > 0, got {spec.takeoff_s}, {spec.max_accel_mps2}"
        )
    t0, T, p0, dp = _schedule(spec, end_s + 1.0)
    wander, yaw, vib_lin, vib_att = draw_disturbances(physics, seed, spec.wander_m, spec.wander_hz,
                                                      spec.yaw_wander_deg)
    return Trajectory(
        seg_t0=t0,
        seg_T=T,
        seg_p0=p0,
        seg_dp=dp,
        takeoff_t0=float(t0[1]),
        takeoff_s=spec.takeoff_s,
        look_at=np.asarray(spec.look_at, dtype=np.float64),
        gravity_L=g_L.copy(),
        wander=wander,
        yaw_wander=yaw,
        vib_lin=vib_lin,
        vib_att=vib_att,
        end_s=float(end_s),
    )


__all__ = ["TrajectorySpec", "Trajectory", "build_trajectory", "VibratingMotion", "body_rate", "continuous_quat",
           "draw_disturbances", "thrust_frame"]
