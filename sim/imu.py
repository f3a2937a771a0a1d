"""IMU model: exact specific force and body rate from the trajectory, plus noise and biases.

Clock: IMU sample k carries ``t_imu_k = k / rate_hz`` (IMU clock) and is taken at camera time
``t_imu_k + time_offset_s`` (DESIGN: ``t_camera = t_imu + time_offset_s``). Samples cover
camera times [0, duration].

Before noise: ``f_B = R_LB^T (a_L - g_L)`` (reads +g up at rest) with ``g_L`` the true rig's
gravity in L (``[0, 0, -g]`` for a level rover; tilted when the rover stands on a slope, so pass
:attr:`sim.scenarios.Scenario.true_rig`, not the written rig) and
``omega_B`` (body rates) from :class:`sim.trajectory.Trajectory`, exact to ~1e-9. Then
``f = f_B + b_a + n_a``, ``omega = omega_B + b_g + n_g`` with discrete white noise
``sigma = density * sqrt(rate_hz)`` and biases ``b_{k+1} = b_k + rw * sqrt(dt) * N(0, 1)`` from
an initial constant bias drawn per axis (``Physics.gyro_bias_sigma_rad_s`` = 0.1 deg/s,
``Physics.accel_bias_sigma_mps2`` = 3 mg). Instantaneous point samples (no anti-alias filter).
"""

from __future__ import annotations

import numpy as np

from nvbm.messages.events import make_imu
from nvbm.messages.rig import Rig

from .physics import Physics
from .trajectory import Trajectory

_STREAM_BIAS0 = 201
_STREAM_WALK = 202
_STREAM_NOISE = 203


def imu_times(rig: Rig, duration_s: float) -> np.ndarray:
    """IMU-clock sample times (N,) s: ``k / rate`` whose camera time lies in [0, duration_s]."""
    rate = rig.imu.rate_hz
    off = rig.camera_imu.time_offset_s
    k0 = int(np.ceil(-off * rate - 1e-9))
    k1 = int(np.floor((duration_s - off) * rate + 1e-9))
    return np.arange(max(k0, 0), k1 + 1, dtype=np.float64) / rate


def true_imu(traj: Trajectory, rig: Rig, t_imu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free (specific force (N, 3) m/s^2, body rate (N, 3) rad/s) at IMU-clock times (``rig``:
    the true rig; its gravity and clock offset are the physics)."""
    t_cam = np.asarray(t_imu, dtype=np.float64) + rig.camera_imu.time_offset_s
    R = traj.rotation(t_cam)
    a = traj.acceleration(t_cam) - rig.imu.gravity_L[None]
    f_B = np.einsum("nji,nj->ni", R, a)  # R_LB^T (a_L - g_L)
    return f_B, traj.angular_velocity(t_cam)


def simulate_imu(
    traj: Trajectory, rig: Rig, physics: Physics, duration_s: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """IMU samples and their true biases.

    Returns:
        imu: ``IMU_DTYPE`` (N,), IMU clock.
        bias: (N, 6) true accelerometer (m/s^2) then gyro (rad/s) bias at each sample.
    """
    t = imu_times(rig, duration_s)
    n = len(t)
    f_B, w_B = true_imu(traj, rig, t)
    m = rig.imu
    dt = 1.0 / m.rate_hz
    bias = np.zeros((n, 6))
    if physics.imu_bias:
        rng = np.random.default_rng([seed, _STREAM_BIAS0])
        b0 = rng.standard_normal(6) * np.repeat([physics.accel_bias_sigma_mps2, physics.gyro_bias_sigma_rad_s], 3)
        bias += b0[None]
    if physics.imu_bias_walk and n > 1:
        rng = np.random.default_rng([seed, _STREAM_WALK])
        rw = np.repeat([m.accel_random_walk, m.gyro_random_walk], 3) * np.sqrt(dt)
        steps = rng.standard_normal((n, 6)) * rw[None]
        steps[0] = 0.0
        bias += np.cumsum(steps, axis=0)
    accel, gyro = f_B + bias[:, :3], w_B + bias[:, 3:]
    if physics.imu_noise:
        rng = np.random.default_rng([seed, _STREAM_NOISE])
        noise = rng.standard_normal((n, 6))
        accel = accel + noise[:, :3] * m.accel_noise_density * np.sqrt(m.rate_hz)
        gyro = gyro + noise[:, 3:] * m.gyro_noise_density * np.sqrt(m.rate_hz)
    return make_imu(t, accel, gyro), bias
