"""A driving rover and a UAV following it, both in the world frame W; L's view computed from the two.

Frames: W is the world (z up, gravity ``g_W = [0, 0, -g]``); L is the rover's frame (its landmark
frame: the LEDs are fixed in L), ``T_WL(t)``; B is the UAV's IMU frame, ``T_WB(t)``; R is the rover
IMU's frame, mounted ``p_L = R_LR p_R + t_LR`` (the rig's ``[rover_imu]``). Everything the rest of
the simulator sees in L comes from the two world trajectories: ``T_LB = T_WL^-1 T_WB``
(:class:`RelativeTrajectory`, the interface of :class:`sim.trajectory.Trajectory` that the event
camera and the ground truth use).

The rover (:class:`RoverPath`) drives along W's x, weaving: ``x(t)`` a forward speed ramping from
``start_mps`` to ``cruise_mps`` (the septic profile's integral over ``ramp_s``) plus a slow speed
sine (accelerating and braking), ``y(t) = e(t) A sin(2 pi f t)`` with ``e`` a ramp twice as long; its
heading is its velocity's (``psi = atan2(y', x')``, a wheeled vehicle does not crab), and the
ground is uneven: roll and pitch are sums of two sines each (``roll_deg``/``pitch_deg`` the largest
excursion), the height a small heave. ``R_WL = Rz(psi) Ry(pitch) Rx(roll)``. Every term of the
position is differentiated analytically; the rates are the 5-point central difference of
``Log(R(t)^T R(t + j h))`` as for the UAV.

The UAV (:class:`FollowTrajectory`) follows in W: ``d(t)`` (between ``follow_m``) behind the rover
along x, a fraction ``lateral_gain`` of its weave sideways, at ``alt_m`` above the ground, with the
hover wander, the yaw wander and the motor vibration of :func:`sim.trajectory.build_trajectory`
(same seeds and physics switches); its attitude from its thrust (``z_B`` along ``a_W - g_W``) and
a heading toward the rover (``look_z`` above L's origin).

IMUs: the UAV's measures its world motion, ``f_B = R_WB^T (a_WB - g_W)``, ``omega_B``
(:meth:`RelativeTrajectory.uav_specific_force`); the rover's (:func:`simulate_rover_imu`), with its
own clock (``t_camera = t_rover + time_offset_s``), rate, noise densities and random walks from the
rig's ``[rover_imu]``, and initial biases drawn with the spec's sigmas, measures the rover's:
``f_R = R_WR^T (a_WR - g_W)`` at the IMU's own position (lever arm ``t_LR``), ``omega_R = R_LR^T omega_L``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from nvbm.messages.events import make_imu, make_poses
from nvbm.messages.rig import RoverImu

from .errors import SimError
from .physics import Physics
from .trajectory import (VibratingMotion, _exp_so3, _septic, _Sines, body_rate, continuous_quat, draw_disturbances,
                         thrust_frame)

_STREAM_GROUND = 301
_STREAM_FOLLOW = 302
_STREAM_RBIAS0 = 311
_STREAM_RWALK = 312
_STREAM_RNOISE = 313
#: Step of the rover IMU position's second difference (its acceleration with the lever arm), s.
_ACCEL_STEP_S = 2e-3


@dataclass(frozen=True)
class RoverDriveSpec:
    """How the rover drives and the UAV follows it (see the module docstring).

    Attributes:
        start_mps, cruise_mps, ramp_s: forward speed at t = 0, after the ramp, and the ramp's length.
        speed_var_mps, speed_var_hz: the forward speed sine (accelerating, braking).
        weave_m, weave_hz: lateral weave amplitude and frequency (sets the turn rate:
            ``weave_m (2 pi weave_hz)^2 / forward speed`` rad/s at the weave's crests).
        roll_deg, pitch_deg: the largest roll / pitch on the uneven ground (two sines each), degrees.
        bumps_hz: frequency range of the ground's roll, pitch and heave sines, Hz.
        heave_m: the largest height change of L's origin, metres.
        follow_m: (nearest, farthest) horizontal distance of the UAV behind L's origin, metres.
        follow_hz: how fast that distance changes, Hz.
        lateral_gain: fraction of the rover's weave the UAV follows sideways.
        alt_m: UAV height above L's origin's mean height, metres.
        look_z: height above L's origin the UAV heads toward, metres.
        gyro_bias_sigma_rad_s, accel_bias_sigma_mps2: std of the rover IMU's initial biases per axis.
    """

    start_mps: float = 0.3
    cruise_mps: float = 1.2
    ramp_s: float = 3.0
    speed_var_mps: float = 0.1
    speed_var_hz: float = 0.07
    weave_m: float = 0.72
    weave_hz: float = 0.159
    roll_deg: float = 3.0
    pitch_deg: float = 2.5
    bumps_hz: tuple[float, float] = (0.25, 0.7)
    heave_m: float = 0.02
    follow_m: tuple[float, float] = (3.8, 6.6)
    follow_hz: float = 0.04
    lateral_gain: float = 0.5
    alt_m: float = 1.5
    look_z: float = 1.5
    gyro_bias_sigma_rad_s: float = 3.5e-3  # 0.2 deg/s: a rover-grade MEMS IMU
    accel_bias_sigma_mps2: float = 0.05  # 5 mg

    def __post_init__(self) -> None:
        for name in ("start_mps", "cruise_mps", "ramp_s", "weave_hz", "follow_hz", "speed_var_hz"):
            if not getattr(self, name) > 0:
                raise SimError(f"RoverDriveSpec.{name}: expected > 0, got {getattr(self, name)!r}")
        if self.speed_var_mps >= self.start_mps:
            raise SimError(f"RoverDriveSpec.speed_var_mps: expected under start_mps ({self.start_mps}): the rover "
                           f"must keep moving forward, got {self.speed_var_mps!r}")
        lo, hi = self.follow_m
        if not 0 < lo <= hi:
            raise SimError(f"RoverDriveSpec.follow_m: expected 0 < nearest <= farthest, got {self.follow_m!r}")


def _rot_zyx(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    R = np.empty(yaw.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 0, 2] = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
    R[..., 1, 0], R[..., 1, 1], R[..., 1, 2] = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
    R[..., 2, 0], R[..., 2, 1], R[..., 2, 2] = -sp, cp * sr, cp * cr
    return R


@dataclass(frozen=True)
class RoverPath:
    """The rover's exact motion ``T_WL(t)`` (camera clock, seconds; W metres). Build with :func:`build_rover`."""

    spec: RoverDriveSpec
    roll: _Sines  # column 0 used, radians
    pitch: _Sines
    heave: _Sines

    def _ramp(self, t: np.ndarray):
        """The ramp e(t) in [0, 1] and its first two derivatives."""
        T = self.spec.ramp_s
        s, ds, dds = _septic(np.clip(t / T, 0.0, 1.0))
        return s, ds / T, dds / T**2

    def _forward(self, t: np.ndarray):
        """x, x', x'' (the forward speed's integral: ramp + speed sine)."""
        sp = self.spec
        T = sp.ramp_s
        tau = np.clip(t / T, 0.0, 1.0)
        S1 = tau**5 * (7.0 - 14.0 * tau + 10.0 * tau**2 - 2.5 * tau**3)  # integral of the septic s over [0, tau]
        e, de, _ = self._ramp(t)
        dv = sp.cruise_mps - sp.start_mps
        x = sp.start_mps * t + dv * (T * S1 + np.maximum(t - T, 0.0))
        w = 2.0 * np.pi * sp.speed_var_hz
        x = x + sp.speed_var_mps / w * (1.0 - np.cos(w * t))
        v = sp.start_mps + dv * e + sp.speed_var_mps * np.sin(w * t)
        a = dv * de + sp.speed_var_mps * w * np.cos(w * t)
        return x, v, a

    def _lateral(self, t: np.ndarray):
        """y, y', y'': the weave, faded in over twice the speed ramp (so that it never turns faster
        than at cruise while the rover is still slow)."""
        sp = self.spec
        w = 2.0 * np.pi * sp.weave_hz
        T = 2.0 * sp.ramp_s
        e, de, dde = _septic(np.clip(t / T, 0.0, 1.0))
        de, dde = de / T, dde / T**2
        s, c = np.sin(w * t), np.cos(w * t)
        A = sp.weave_m
        y = e * A * s
        v = de * A * s + e * A * w * c
        a = dde * A * s + 2.0 * de * A * w * c - e * A * w * w * s
        return y, v, a

    def _pva(self, t: np.ndarray):
        x, vx, ax = self._forward(t)
        y, vy, ay = self._lateral(t)
        z, vz, az = (self.heave.eval(t, k)[:, 0] for k in range(3))
        return np.stack([x, y, z], 1), np.stack([vx, vy, vz], 1), np.stack([ax, ay, az], 1)

    def position(self, t) -> np.ndarray:
        """(N, 3) L's origin in W, metres."""
        return self._pva(np.atleast_1d(np.asarray(t, dtype=np.float64)))[0]

    def velocity(self, t) -> np.ndarray:
        return self._pva(np.atleast_1d(np.asarray(t, dtype=np.float64)))[1]

    def acceleration(self, t) -> np.ndarray:
        """(N, 3) L's origin's acceleration in W (kinematic), m/s^2."""
        return self._pva(np.atleast_1d(np.asarray(t, dtype=np.float64)))[2]

    def yaw(self, t) -> np.ndarray:
        """(N,) heading: the direction of the horizontal velocity, radians."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        _, v, _ = self._pva(t)
        return np.arctan2(v[:, 1], v[:, 0])

    def yaw_rate(self, t) -> np.ndarray:
        """(N,) d(yaw)/dt, rad/s (the turn rate)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        _, v, a = self._pva(t)
        return (v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0]) / (v[:, 0] ** 2 + v[:, 1] ** 2)

    def roll_pitch(self, t) -> tuple[np.ndarray, np.ndarray]:
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        return self.roll.eval(t, 0)[:, 0], self.pitch.eval(t, 0)[:, 0]

    def rotation(self, t) -> np.ndarray:
        """(N, 3, 3) ``R_WL``."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        roll, pitch = self.roll_pitch(t)
        return _rot_zyx(self.yaw(t), pitch, roll)

    def angular_velocity(self, t) -> np.ndarray:
        """(N, 3) L's rate in L, rad/s (``R_WL^T dR_WL/dt = [omega_L]x``)."""
        return body_rate(self.rotation, np.atleast_1d(np.asarray(t, dtype=np.float64)))

    def poses(self, t) -> np.ndarray:
        """``POSE_DTYPE`` of ``T_WL`` at times t."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        return make_poses(t, self.position(t), continuous_quat(self.rotation(t)))

    def imu_point(self, t, t_LR: np.ndarray) -> np.ndarray:
        """(N, 3) the rover IMU's position in W, ``p_WL + R_WL t_LR``."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        return self.position(t) + self.rotation(t) @ np.asarray(t_LR, dtype=np.float64)

    def imu_point_acceleration(self, t, t_LR: np.ndarray) -> np.ndarray:
        """(N, 3) the rover IMU's acceleration in W: L's origin's (exact) plus the lever arm's
        ``d^2(R_WL t_LR)/dt^2`` (5-point second difference; the Euler and centripetal terms)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        r = np.asarray(t_LR, dtype=np.float64)
        h = _ACCEL_STEP_S
        arm = {j: self.rotation(t + j * h) @ r for j in (-2, -1, 0, 1, 2)}
        d2 = (-arm[2] + 16.0 * arm[1] - 30.0 * arm[0] + 16.0 * arm[-1] - arm[-2]) / (12.0 * h * h)
        return self.acceleration(t) + d2


def _two_sines(rng: np.random.Generator, peak: float, f_range: tuple[float, float]) -> _Sines:
    """Two sines on column 0 whose amplitudes add to ``peak``."""
    amp = np.zeros((2, 3))
    amp[:, 0] = peak / 2.0
    freq = rng.uniform(*f_range, size=(2, 3))
    return _Sines(amp, freq, rng.uniform(0.0, 2.0 * np.pi, size=(2, 3)))


def build_rover(spec: RoverDriveSpec, seed: int) -> RoverPath:
    """The rover's path for a spec, the ground's roll, pitch and heave drawn from ``seed``."""
    rng = np.random.default_rng([seed, _STREAM_GROUND])
    return RoverPath(spec, _two_sines(rng, np.deg2rad(spec.roll_deg), spec.bumps_hz),
                     _two_sines(rng, np.deg2rad(spec.pitch_deg), spec.bumps_hz),
                     _two_sines(rng, spec.heave_m, spec.bumps_hz))


@dataclass(frozen=True)
class FollowTrajectory(VibratingMotion):
    """The UAV following the rover, in W: ``T_WB(t)``. Build with :func:`build_follow`."""

    rover: RoverPath
    gravity_W: np.ndarray
    follow_phase: float
    wander: _Sines
    yaw_wander: _Sines
    vib_lin: _Sines
    vib_att: _Sines

    def _nominal(self, t: np.ndarray):
        sp = self.rover.spec
        x, vx, ax = self.rover._forward(t)
        y, vy, ay = self.rover._lateral(t)
        lo, hi = sp.follow_m
        w = 2.0 * np.pi * sp.follow_hz
        arg = w * t + self.follow_phase
        d = 0.5 * (lo + hi) + 0.5 * (hi - lo) * np.sin(arg)
        dd = 0.5 * (hi - lo) * w * np.cos(arg)
        ddd = -0.5 * (hi - lo) * w * w * np.sin(arg)
        k = sp.lateral_gain
        z = np.full_like(t, sp.alt_m)
        p = np.stack([x - d, k * y, z], 1)
        v = np.stack([vx - dd, k * vy, np.zeros_like(t)], 1)
        a = np.stack([ax - ddd, k * ay, np.zeros_like(t)], 1)
        return p + self.wander.eval(t, 0), v + self.wander.eval(t, 1), a + self.wander.eval(t, 2)

    def rotation(self, t) -> np.ndarray:
        """(N, 3, 3) ``R_WB``: thrust along ``a - g_W``, heading toward the rover, then the wobble."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        p, _, a = self._nominal(t)
        d = self.rover.position(t)[:, :2] - p[:, :2]
        R_nom = thrust_frame(a, self.gravity_W, np.arctan2(d[:, 1], d[:, 0]) + self.yaw_wander.eval(t, 0)[:, 0])
        return R_nom @ _exp_so3(self.vib_att.eval(t, 0))

    def angular_velocity(self, t) -> np.ndarray:
        """(N, 3) ``omega_B``, B's rate in W expressed in B, rad/s."""
        return body_rate(self.rotation, np.atleast_1d(np.asarray(t, dtype=np.float64)))


def build_follow(rover: RoverPath, physics: Physics, gravity: float, seed: int, *, wander_m: float = 0.03,
                 wander_hz: tuple[float, float] = (0.15, 0.6), yaw_wander_deg: float = 1.0) -> FollowTrajectory:
    """The UAV following ``rover``: wander and vibration drawn as :func:`sim.trajectory.build_trajectory` draws them."""
    wander, yaw, vib_lin, vib_att = draw_disturbances(physics, seed, wander_m, wander_hz, yaw_wander_deg)
    phase = float(np.random.default_rng([seed, _STREAM_FOLLOW]).uniform(0.0, 2.0 * np.pi))
    return FollowTrajectory(rover, np.array([0.0, 0.0, -float(gravity)]), phase, wander, yaw, vib_lin, vib_att)


@dataclass(frozen=True)
class RelativeTrajectory:
    """``T_LB(t) = T_WL(t)^-1 T_WB(t)``: the UAV seen from the moving rover (the interface of
    :class:`sim.trajectory.Trajectory` the event camera, the projections and the ground truth use)."""

    uav: FollowTrajectory
    rover: RoverPath
    end_s: float = field(default=np.inf)

    def rotation(self, t) -> np.ndarray:
        """(N, 3, 3) ``R_LB = R_WL^T R_WB``."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        return np.swapaxes(self.rover.rotation(t), 1, 2) @ self.uav.rotation(t)

    def position(self, t) -> np.ndarray:
        """(N, 3) B in L, ``R_WL^T (p_WB - p_WL)``, metres."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        d = self.uav.position(t) - self.rover.position(t)
        return np.einsum("nji,nj->ni", self.rover.rotation(t), d)

    def angular_velocity(self, t) -> np.ndarray:
        """(N, 3) B's rate relative to L, in B: ``omega_B - R_BL omega_L`` (``R_LB^T dR_LB/dt``)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        return self.uav.angular_velocity(t) - np.einsum("nji,nj->ni", self.rotation(t), self.rover.angular_velocity(t))

    def uav_specific_force(self, t) -> np.ndarray:
        """(N, 3) what the UAV's accelerometer reads: ``R_WB^T (a_WB - g_W)``."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        a = self.uav.acceleration(t) - self.uav.gravity_W[None]
        return np.einsum("nji,nj->ni", self.uav.rotation(t), a)

    def poses(self, t) -> np.ndarray:
        """``POSE_DTYPE`` of ``T_LB`` at times t (quaternion sign kept continuous)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        return make_poses(t, self.position(t), continuous_quat(self.rotation(t)))


def rover_imu_times(cfg: RoverImu, duration_s: float) -> np.ndarray:
    """Rover-IMU-clock sample times ``k / rate`` whose camera time lies in [0, duration_s]."""
    rate, off = cfg.rate_hz, cfg.time_offset_s
    k0 = int(np.ceil(-off * rate - 1e-9))
    k1 = int(np.floor((duration_s - off) * rate + 1e-9))
    return np.arange(max(k0, 0), k1 + 1, dtype=np.float64) / rate


def true_rover_imu(rover: RoverPath, cfg: RoverImu, gravity: float, t_rover: np.ndarray):
    """Noise-free (specific force (N, 3), rate (N, 3)) in R at rover-IMU-clock times."""
    t_cam = np.asarray(t_rover, dtype=np.float64) + cfg.time_offset_s
    R_WR = rover.rotation(t_cam) @ cfg.R_LR
    a = rover.imu_point_acceleration(t_cam, cfg.t_LR) - np.array([0.0, 0.0, -float(gravity)])[None]
    f_R = np.einsum("nji,nj->ni", R_WR, a)
    w_R = rover.angular_velocity(t_cam) @ cfg.R_LR  # R_LR^T omega_L, row-wise
    return f_R, w_R


def simulate_rover_imu(rover: RoverPath, cfg: RoverImu, physics: Physics, gravity: float, duration_s: float,
                       seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The rover IMU's samples (``ROVER_IMU_DTYPE``, its clock) and true biases (N, 6: accel then gyro),
    with the UAV IMU's physics switches (``imu_noise``, ``imu_bias``, ``imu_bias_walk``) and
    ``cfg``'s densities; the initial bias sigmas are the drive spec's."""
    t = rover_imu_times(cfg, duration_s)
    n = len(t)
    f_R, w_R = true_rover_imu(rover, cfg, gravity, t)
    dt = 1.0 / cfg.rate_hz
    bias = np.zeros((n, 6))
    sp = rover.spec
    if physics.imu_bias:
        rng = np.random.default_rng([seed, _STREAM_RBIAS0])
        bias += (rng.standard_normal(6) * np.repeat([sp.accel_bias_sigma_mps2, sp.gyro_bias_sigma_rad_s], 3))[None]
    if physics.imu_bias_walk and n > 1:
        rng = np.random.default_rng([seed, _STREAM_RWALK])
        steps = rng.standard_normal((n, 6)) * (np.repeat([cfg.accel_random_walk, cfg.gyro_random_walk], 3) * np.sqrt(dt))
        steps[0] = 0.0
        bias += np.cumsum(steps, axis=0)
    accel, gyro = f_R + bias[:, :3], w_R + bias[:, 3:]
    if physics.imu_noise:
        noise = np.random.default_rng([seed, _STREAM_RNOISE]).standard_normal((n, 6))
        accel = accel + noise[:, :3] * cfg.accel_noise_density * np.sqrt(cfg.rate_hz)
        gyro = gyro + noise[:, 3:] * cfg.gyro_noise_density * np.sqrt(cfg.rate_hz)
    return make_imu(t, accel, gyro), bias


__all__ = ["RoverDriveSpec", "RoverPath", "FollowTrajectory", "RelativeTrajectory", "build_rover", "build_follow",
           "rover_imu_times", "true_rover_imu", "simulate_rover_imu"]
