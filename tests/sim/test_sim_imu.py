"""The simulated IMU against the ground truth: frames, clock offset, noise and biases."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import make_interp_spline
from scipy.spatial.transform import Rotation, Slerp

from nvbm.messages.events import imu_accel, imu_gyro, pose_positions, pose_quats_xyzw
from nvbm.sim.generate import simulate
from nvbm.sim.imu import imu_times
from nvbm.sim.scenarios import get_scenario

QUIET_IMU = dict(imu_noise=False, imu_bias=False, imu_bias_walk=False)


def _derivatives_from_groundtruth(gt: np.ndarray, t_cam: np.ndarray):
    """Specific force and body rate at camera times t_cam, differentiated from T_LB samples alone.

    Position: quintic spline, 2nd derivative. Rotation: body rate Log(R_k^T R_k+1)/dt at the
    midpoints, cubic-spline interpolated; attitude by slerp.
    """
    t = gt["t"]
    acc_L = make_interp_spline(t, pose_positions(gt), k=5)(t_cam, 2)
    R = Rotation.from_quat(pose_quats_xyzw(gt))
    w_mid = (R[:-1].inv() * R[1:]).as_rotvec() / np.diff(t)[:, None]
    w_B = make_interp_spline(0.5 * (t[1:] + t[:-1]), w_mid, k=3)(t_cam)
    R_c = Slerp(t, R)(t_cam)
    return R_c, acc_L, w_B


@pytest.fixture(scope="module")
def smooth_square():
    """paper-square, IMU noise and biases off, vibration off (smooth enough to differentiate 200 Hz GT)."""
    scn = get_scenario("paper-square").with_physics(vibration_deg=0.0, vibration_accel_mps2=0.0, **QUIET_IMU)
    return simulate(scn, seed=2, duration_s=12.0)


def _errors(res, offset_s):
    """Max |accel| and |gyro| error of the IMU against the ground truth for an assumed offset."""
    imu = res.imu
    t_cam = imu["t"] + offset_s
    m = (t_cam > 0.05) & (t_cam < res.groundtruth["t"][-1] - 0.05)
    R_c, acc_L, w_B = _derivatives_from_groundtruth(res.groundtruth, t_cam[m])
    g = res.rig.imu.gravity_L
    f_B = R_c.inv().apply(acc_L - g)  # R_LB^T (a_L - g_L)
    return np.abs(f_B - imu_accel(imu)[m]).max(), np.abs(w_B - imu_gyro(imu)[m]).max()


def test_imu_is_the_derivative_of_groundtruth_with_the_clock_offset(smooth_square):
    res = smooth_square
    off = res.rig.camera_imu.time_offset_s
    assert off == pytest.approx(0.0032)
    acc_err, gyro_err = _errors(res, off)
    # brief: consistent to 1e-3 rad/s and 1e-2 m/s^2 before noise (we do much better)
    assert acc_err < 1e-3
    assert gyro_err < 1e-4
    # the same check with the offset forgotten (or its sign flipped) fails clearly
    for wrong in (0.0, -off):
        acc_bad, gyro_bad = _errors(res, wrong)
        assert acc_bad > 5 * acc_err and acc_bad > 3e-3
        assert gyro_bad > 5 * gyro_err and gyro_bad > 5e-4


def test_imu_with_vibration_against_dense_truth():
    """Vibration is real motion: IMU matches the trajectory differentiated at 5 kHz; a 3.2 ms
    offset error is then glaring (the wobble's rate is ~0.5 rad/s at 20-60 Hz)."""
    scn = get_scenario("paper-hover").with_physics(**QUIET_IMU)
    res = simulate(scn, seed=4, duration_s=3.0)
    dense = res.trajectory.poses(np.arange(0.0, 3.0 + 1e-9, 1.0 / 5000.0))
    off = res.rig.camera_imu.time_offset_s
    R_c, acc_L, w_B = _derivatives_from_groundtruth(dense, res.imu["t"][10:-10] + off)
    f_B = R_c.inv().apply(acc_L - res.rig.imu.gravity_L)
    acc, gyro = imu_accel(res.imu)[10:-10], imu_gyro(res.imu)[10:-10]
    assert np.abs(f_B - acc).max() < 1e-2
    assert np.abs(w_B - gyro).max() < 1e-3
    assert np.abs(gyro).max() > 0.2  # the wobble is there
    R_w, acc_w, w_w = _derivatives_from_groundtruth(dense, res.imu["t"][10:-10])
    assert np.abs(w_w - gyro).max() > 0.05
    assert np.abs(R_w.inv().apply(acc_w - res.rig.imu.gravity_L) - acc).max() > 0.05
    # the 200 Hz ground truth file is the same trajectory
    gt = res.groundtruth
    assert np.allclose(pose_positions(gt), res.trajectory.position(gt["t"]), atol=1e-12)


def test_imu_at_rest_reads_plus_g_up():
    scn = get_scenario("paper-hover").with_physics(vibration_deg=0.0, vibration_accel_mps2=0.0, **QUIET_IMU)
    res = simulate(scn, seed=0, duration_s=0.9)  # on the ground for the first second
    acc, gyro = imu_accel(res.imu), imu_gyro(res.imu)
    assert np.allclose(acc, [0.0, 0.0, 9.81], atol=1e-9)
    assert np.allclose(gyro, 0.0, atol=1e-9)
    mars = get_scenario("mars-far").with_physics(vibration_deg=0.0, vibration_accel_mps2=0.0, **QUIET_IMU)
    assert np.allclose(imu_accel(simulate(mars, duration_s=0.5).imu), [0.0, 0.0, 3.71], atol=1e-9)


def test_imu_clock_and_rate():
    res = simulate("paper-hover", seed=0, duration_s=2.0)
    t = res.imu["t"]
    assert t[0] == 0.0 and np.allclose(np.diff(t), 1.0 / 200.0)
    assert t[-1] + res.rig.camera_imu.time_offset_s <= 2.0
    assert len(imu_times(res.rig, 2.0)) == len(t) == 400  # camera times 0.0032 .. 1.9982


def test_imu_noise_and_bias_statistics():
    scn = get_scenario("paper-hover").with_physics(vibration_deg=0.0, vibration_accel_mps2=0.0, imu_bias_walk=False)
    res = simulate(scn, seed=11, duration_s=20.0)
    quiet = simulate(scn.with_physics(**QUIET_IMU), seed=11, duration_s=20.0)
    d_acc = imu_accel(res.imu) - imu_accel(quiet.imu)
    d_gyro = imu_gyro(res.imu) - imu_gyro(quiet.imu)
    b = res.imu_bias[0]
    assert np.allclose(res.imu_bias, b)  # no walk: constant
    n = res.rig.imu
    sig_a = n.accel_noise_density * np.sqrt(n.rate_hz)
    sig_g = n.gyro_noise_density * np.sqrt(n.rate_hz)
    # 4000 samples per axis: the std estimate is good to ~2 % (1 sigma); allow 8 %
    assert np.allclose((d_acc - b[:3]).std(axis=0), sig_a, rtol=0.08)
    assert np.allclose((d_gyro - b[3:]).std(axis=0), sig_g, rtol=0.08)
    assert np.allclose(d_acc.mean(axis=0), b[:3], atol=4 * sig_a / np.sqrt(len(d_acc)))
    # initial biases: a few mg and ~0.1 deg/s
    assert 1e-4 < np.abs(b[:3]).max() < 0.15
    assert 1e-5 < np.abs(b[3:]).max() < np.deg2rad(0.5)
    walk = simulate(scn.with_physics(imu_bias_walk=True), seed=11, duration_s=20.0).imu_bias
    drift = walk[-1] - walk[0]
    exp = np.repeat([n.accel_random_walk, n.gyro_random_walk], 3) * np.sqrt(20.0)
    assert np.all(np.abs(drift) < 5 * exp) and np.any(np.abs(drift) > 0.05 * exp)
