"""A driving rover (sim/rover.py): both vehicles move in the world, L's view is computed from them.

The two IMUs integrate to the truth they were made from, the relative rate from both gyros is the
rate of the ground truth's ``T_LB``, the ground truth agrees with the projections and with the
rover's world pose, and the scenarios drive in their stated ranges. Short durations throughout.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nvbm.messages.recording import open_recording
from nvbm.sim.errors import SimError
from nvbm.sim.generate import ROVER_GROUNDTRUTH_TXT, run_sim, simulate
from nvbm.sim.rover import RelativeTrajectory, build_follow, build_rover, true_rover_imu
from nvbm.sim.scenarios import get_scenario


def _world(name: str, seed: int = 0):
    scn = get_scenario(name)
    rover = build_rover(scn.rover, seed)
    uav = build_follow(rover, scn.physics, scn.rig.imu.gravity, seed)
    return scn, rover, uav, RelativeTrajectory(uav, rover)


def _log(R):
    return Rotation.from_matrix(R).as_rotvec()


def _integrate_gyro(w, dt):
    """Product of Exp(dt * (w_k + w_{k+1}) / 2): the midpoint rule on (N, 3) rates."""
    R = np.eye(3)
    for k in range(len(w) - 1):
        R = R @ Rotation.from_rotvec(0.5 * dt * (w[k] + w[k + 1])).as_matrix()
    return R


def test_rover_drive_is_in_its_stated_ranges():
    scn, rover, _uav, rel = _world("rover-drive")
    t = np.arange(0.0, scn.duration_s, 0.005)
    speed = np.linalg.norm(rover.velocity(t)[:, :2], axis=1)
    turn = np.degrees(np.abs(rover.yaw_rate(t)))
    roll, pitch = (np.degrees(np.abs(a)) for a in rover.roll_pitch(t))
    assert 1.4 <= speed.max() <= 1.5 and speed.min() > 0.25  # accelerates from 0.3 m/s, never stops
    assert speed[0] == pytest.approx(0.3) and speed[t > 6].min() > 1.0
    assert 30.0 <= turn.max() <= 40.0
    assert 2.5 <= roll.max() <= 3.0 and 2.0 <= pitch.max() <= 2.5
    rng = np.linalg.norm(rel.position(t), axis=1)
    assert 4.0 <= rng.min() and rng.max() <= 8.0
    # L really moves: 30 s of driving cover tens of metres, and turn it
    assert np.linalg.norm(rover.position(t[-1]) - rover.position(0.0)) > 25.0


def test_rover_creep_is_the_perseverance_speed():
    scn, rover, _uav, rel = _world("rover-creep")
    t = np.arange(0.0, scn.duration_s, 0.01)
    speed = np.linalg.norm(rover.velocity(t)[:, :2], axis=1)
    assert 0.043 <= speed.max() <= 0.05 and speed[t > 10].mean() == pytest.approx(0.043, abs=0.004)
    assert np.degrees(np.abs(rover.yaw_rate(t))).max() < 2.0
    rng = np.linalg.norm(rel.position(t), axis=1)
    assert 4.0 <= rng.min() and rng.max() <= 8.0


def test_the_rover_gyro_integrates_to_R_WL():
    """Noise-free: the midpoint rule's error over 0.5 s at 200 Hz is ~N dt^3 |w||dw/dt| / 12 =
    100 * 1.25e-7 * 0.65 * 0.7 / 12 ~ 5e-7 rad; 1e-5 rad leaves 20x. The frame: R = L's mount R_LR."""
    scn, rover, _uav, _rel = _world("rover-drive")
    cfg = scn.rig.rover_imu
    dt = 1.0 / cfg.rate_hz
    for t0 in (4.0, 11.0, 17.3):
        t = t0 + np.arange(101) * dt  # rover IMU clock
        _f, w_R = true_rover_imu(rover, cfg, scn.rig.imu.gravity, t)
        R_int = _integrate_gyro(w_R, dt)
        R_WR = rover.rotation(t[[0, -1]] + cfg.time_offset_s) @ cfg.R_LR
        assert np.abs(_log(R_WR[0].T @ R_WR[1] @ R_int.T)).max() < 1e-5
        assert np.degrees(np.linalg.norm(_log(R_WR[0].T @ R_WR[1]))) > 5.0  # it did turn


def test_the_noisy_rover_gyro_integrates_to_R_WL_within_its_noise():
    """The recording's samples minus their true bias: the white noise integrated over 0.5 s has
    sigma = density * sqrt(rate) * dt * sqrt(N) = 1.7e-4 * sqrt(200) * 0.005 * 10 = 1.2e-4 rad per
    axis; 6 sigma (7e-4 rad) bounds it (plus the 5e-7 rad of the midpoint rule)."""
    res = simulate("rover-drive", seed=3, duration_s=6.0)
    cfg = res.rig.rover_imu
    imu, bias = res.rover_imu, res.rover_imu_bias
    w = np.stack([imu[k] for k in ("gx", "gy", "gz")], 1) - bias[:, 3:]
    k0 = int(np.searchsorted(imu["t"], 4.0))
    R_int = _integrate_gyro(w[k0 : k0 + 101], 1.0 / cfg.rate_hz)
    R_WR = res.rover.rotation(imu["t"][[k0, k0 + 100]] + cfg.time_offset_s) @ cfg.R_LR
    assert np.abs(_log(R_WR[0].T @ R_WR[1] @ R_int.T)).max() < 7e-4
    # the bias is there: integrating it too misses by about |b_g| * 0.5 s
    raw = np.stack([imu[k] for k in ("gx", "gy", "gz")], 1)[k0 : k0 + 101]
    miss = np.abs(_log(R_WR[0].T @ R_WR[1] @ _integrate_gyro(raw, 1.0 / cfg.rate_hz).T))
    assert miss.max() > 3 * 7e-4 or np.abs(bias[k0, 3:]).max() < 4e-3


def _double_integrate(f, R, g_W, p0, v0, dt):
    """Position after integrating a_W = R f + g_W (trapezoid twice) on a fine grid."""
    a = np.einsum("nij,nj->ni", R, f) + g_W
    v = v0 + np.concatenate([[np.zeros(3)], np.cumsum(0.5 * dt * (a[1:] + a[:-1]), axis=0)])
    return p0 + np.sum(0.5 * dt * (v[1:] + v[:-1]), axis=0)


def test_the_rover_accelerometer_integrates_to_its_position():
    """Specific force at the rover IMU (lever arm t_LR: Euler and centripetal terms) rotated to W
    plus gravity, integrated twice over 1 s at 2 kHz from the IMU point's true position and
    velocity, lands on its true position. The trapezoid's error is ~T^2 dt^2 |a''| / 12 = 2.5e-7 *
    ~20 m/s^4 / 12 ~ 4e-7 m; 1e-5 m leaves 20x (a wrong lever-arm term would miss by millimetres)."""
    scn, rover, _uav, _rel = _world("rover-drive")
    cfg = scn.rig.rover_imu
    dt = 5e-4
    g_W = np.array([0.0, 0.0, -scn.rig.imu.gravity])
    for t0 in (5.0, 12.5):
        t = t0 + np.arange(2001) * dt  # rover clock
        tc = t + cfg.time_offset_s
        f, _w = true_rover_imu(rover, cfg, scn.rig.imu.gravity, t)
        R_WR = rover.rotation(tc) @ cfg.R_LR
        p = rover.imu_point(tc, cfg.t_LR)
        h = 1e-4
        v0 = (rover.imu_point(tc[:1] + h, cfg.t_LR) - rover.imu_point(tc[:1] - h, cfg.t_LR))[0] / (2 * h)
        got = _double_integrate(f, R_WR, g_W, p[0], v0, dt)
        assert np.abs(got - p[-1]).max() < 1e-5
        # without the lever arm's acceleration the same integration misses
        f0 = np.einsum("nji,nj->ni", R_WR, rover.acceleration(tc) - g_W)
        assert np.abs(_double_integrate(f0, R_WR, g_W, p[0], v0, dt) - p[-1]).max() > 1e-4


def test_the_uav_imu_measures_its_world_motion():
    """The UAV's specific force and rate (what its IMU reads) integrate to T_WB, not to T_LB: same
    bounds as the rover's (the gyro at 2 kHz: the motor wobble is tens of Hz)."""
    scn, _rover, uav, rel = _world("rover-drive")
    dt = 5e-4
    g_W = uav.gravity_W
    t = 9.0 + np.arange(2001) * dt
    f = rel.uav_specific_force(t)
    R = uav.rotation(t)
    got = _double_integrate(f, R, g_W, uav.position(t[:1])[0], uav.velocity(t[:1])[0], dt)
    assert np.abs(got - uav.position(t[-1:])[0]).max() < 1e-5
    R_int = _integrate_gyro(uav.angular_velocity(t), dt)
    assert np.abs(_log(R[0].T @ R[-1] @ R_int.T)).max() < 1e-5
    R_LB = rel.rotation(t[[0, -1]])  # not the rotation relative to the driving rover
    assert np.abs(_log(R_LB[0].T @ R_LB[1] @ R_int.T)).max() > 0.05


def test_relative_rate_from_both_gyros_is_the_rate_of_T_LB():
    """``w_B - R_BL R_LR w_R`` (both gyros, clocks aligned: the rover's sampled at camera time minus
    its offset) equals the rate of the ground truth's ``R_LB`` (central difference of its poses
    at 0.1 ms: ~1e-8 rad/s); and the static assumption (``w_B`` alone) is off by the rover's turn."""
    scn, rover, uav, rel = _world("rover-drive")
    cfg = scn.rig.rover_imu
    t = np.linspace(6.0, 20.0, 57)  # camera clock
    _f, w_R = true_rover_imu(rover, cfg, scn.rig.imu.gravity, t - cfg.time_offset_s)
    w_B = uav.angular_velocity(t)
    R_LB = rel.rotation(t)
    w_rel = w_B - np.einsum("nji,nj->ni", R_LB, w_R @ cfg.R_LR.T)
    h = 1e-4
    truth = np.stack([
        (-_log(np.swapaxes(R_LB, 1, 2) @ rel.rotation(t + 2 * h)) + 8 * _log(np.swapaxes(R_LB, 1, 2) @ rel.rotation(t + h))
         - 8 * _log(np.swapaxes(R_LB, 1, 2) @ rel.rotation(t - h)) + _log(np.swapaxes(R_LB, 1, 2) @ rel.rotation(t - 2 * h)))
        / (12 * h)])[0]
    assert np.abs(w_rel - truth).max() < 1e-6
    np.testing.assert_allclose(rel.angular_velocity(t), truth, atol=1e-6)
    assert np.degrees(np.linalg.norm(w_B - truth, axis=1)).max() > 25.0  # a static model would miss this


def test_recording_ground_truth_projections_and_the_rover_pose_agree(tmp_path):
    folder = run_sim("rover-drive", tmp_path / "rec", seed=1, duration_s=0.3, progress=False)
    rec = open_recording(folder)
    assert rec.rig.rover_imu == get_scenario("rover-drive").rig.rover_imu
    rover_imu = rec.rover_imu()
    assert rover_imu is not None and rover_imu.shape[0] == pytest.approx(0.3 * 200, abs=2)
    gt = rec.groundtruth()
    res = simulate("rover-drive", seed=1, duration_s=0.3)
    np.testing.assert_array_equal(rover_imu["gz"], res.rover_imu["gz"])
    # T_LB = T_WL^-1 T_WB, from the files: the UAV's world position back from groundtruth + rover_groundtruth
    from nvbm.messages.formats.ecd import read_groundtruth

    wl = read_groundtruth(folder / ROVER_GROUNDTRUTH_TXT)
    np.testing.assert_allclose(wl["t"], gt["t"], atol=1e-9)
    R_WL = Rotation.from_quat(np.stack([wl[k] for k in ("qx", "qy", "qz", "qw")], 1)).as_matrix()
    R_LB = Rotation.from_quat(np.stack([gt[k] for k in ("qx", "qy", "qz", "qw")], 1)).as_matrix()
    p_LB = np.stack([gt[k] for k in ("px", "py", "pz")], 1)
    p_WB = np.stack([wl[k] for k in ("px", "py", "pz")], 1) + np.einsum("nij,nj->ni", R_WL, p_LB)
    np.testing.assert_allclose(p_WB, res.trajectory.uav.position(gt["t"]), atol=1e-6)  # text: 17 digits
    np.testing.assert_allclose(R_WL @ R_LB, res.trajectory.uav.rotation(gt["t"]), atol=1e-9)
    # the projections are the ground truth's: pinhole of the LEDs through T_LB and T_CB
    truth = np.load(folder / "truth_projections.npz")
    rig = rec.rig
    k = np.searchsorted(truth["t"], gt["t"])
    ok = np.abs(truth["t"][k] - gt["t"]) < 1e-9
    P = rig.landmark_positions
    p_B = np.einsum("nji,nmj->nmi", R_LB[ok], P[None] - p_LB[ok][:, None])
    p_C = p_B @ rig.camera_imu.R_CB.T + rig.camera_imu.t_CB
    u = rig.camera.fx * p_C[..., 0] / p_C[..., 2] + rig.camera.cx
    v = rig.camera.fy * p_C[..., 1] / p_C[..., 2] + rig.camera.cy
    assert ok.sum() > 50
    np.testing.assert_allclose(u, truth["u_ideal"][k[ok]], atol=2e-3)  # float32 storage
    np.testing.assert_allclose(v, truth["v_ideal"][k[ok]], atol=2e-3)
    meta = __import__("json").loads((folder / "scenario.json").read_text())
    assert meta["rover"]["drive"]["cruise_mps"] == 1.2


def test_a_parked_rover_writes_no_rover_files(tmp_path):
    folder = run_sim("tiny", tmp_path / "rec", seed=0, duration_s=0.1, progress=False)
    assert not (folder / "rover_imu.txt").exists() and not (folder / ROVER_GROUNDTRUTH_TXT).exists()
    assert open_recording(folder).rover_imu() is None and open_recording(folder).rig.rover_imu is None
    assert "rover" not in __import__("json").loads((folder / "scenario.json").read_text())
    res = simulate("tiny", seed=0, duration_s=0.1)
    assert res.rover is None and res.rover_imu is None


def test_a_driving_rover_needs_its_imu_and_no_slope():
    scn = get_scenario("rover-drive")
    with pytest.raises(SimError, match="needs the rig's \\[rover_imu\\]"):
        simulate(replace(scn, rig=replace(scn.rig, rover_imu=None)), duration_s=0.05)
    with pytest.raises(SimError, match="rover_tilt_deg = \\(0, 0\\)"):
        simulate(scn.with_physics(rover_tilt_deg=(3.0, 0.0)), duration_s=0.05)
