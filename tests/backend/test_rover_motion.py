"""The filter path's relative kinematics on a driving rover (backend/rover.py, issue 17 item 3).

- the relative rate ``w_B - R_BL R_LR w_R`` that :class:`RoverMotion` gives from a written
  recording (rover IMU clock + ``time_offset_s``, interpolated at the UAV IMU's camera times)
  against the rate of the recording's ground truth ``T_LB``;
- the relative acceleration formula (:func:`relative_accel_L`) against second differences of the
  simulator's noise-free ``T_LB``;
- gravity's direction in L from the rover gyro against the truth;
- ``rover_model_for``: the default and the refusals.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from nvbm.backend.rover import ConstantRateRover, RoverModelError, RoverMotion, relative_accel_L, relative_rate_B, rover_model_for
from nvbm.messages.recording import open_recording
from nvbm.sim.generate import run_sim
from nvbm.sim.rover import RelativeTrajectory, build_follow, build_rover, true_rover_imu
from nvbm.sim.scenarios import get_scenario


@pytest.fixture(scope="module")
def drive_rec(tmp_path_factory):
    out = tmp_path_factory.mktemp("rover") / "rd"
    run_sim("rover-drive", out, seed=0, duration_s=3.0, progress=False)
    return open_recording(out)


def _gt_rotation(gt):
    q = np.stack([gt[k] for k in ("qx", "qy", "qz", "qw")], -1)
    return Slerp(gt["t"], Rotation.from_quat(q))


def test_relative_rate_from_the_recording_matches_the_truth(drive_rec):
    """At the UAV IMU's camera times in 0.5-2.5 s: ``w_B - R_BL w_L`` (the recording's gyros, the
    ground truth's ``R_LB``, :class:`RoverMotion` interpolating the rover gyro at those times on the
    camera clock) against the simulator's relative rate (the UAV's rate, motor vibration included,
    minus the rover's; the ground truth's 200 Hz poses cannot resolve the vibration). The two gyros'
    noise (1.2e-4 and 1.7e-4 rad/s/sqrt(Hz) at 200 Hz: ~3e-3 rad/s per sample) and biases dominate:
    the mean error must stay under 0.01 rad/s, while the static model (``w_B`` alone) is off by the
    rover's turn rate, a tenth of a rad/s and more."""
    rec = drive_rec
    rig = rec.rig
    motion = RoverMotion(rec.rover_imu(), rig.rover_imu, gravity=rig.imu.gravity)
    imu = rec.imu()
    t = imu["t"] + rig.camera_imu.time_offset_s
    keep = (t > 0.5) & (t < 2.5)
    t, imu = t[keep], imu[keep]
    R = _gt_rotation(rec.groundtruth())(t).as_matrix()
    scn = get_scenario("rover-drive")
    rover = build_rover(scn.rover, 0)
    truth = RelativeTrajectory(build_follow(rover, scn.physics, rig.imu.gravity, 0), rover).angular_velocity(t)
    w_B = np.stack([imu["gx"], imu["gy"], imu["gz"]], -1)
    rel = np.array([relative_rate_B(w_B[k], R[k], motion.at(float(t[k]))[0]) for k in range(len(t))])
    err = np.linalg.norm(rel - truth, axis=1)
    static_err = np.linalg.norm(w_B - truth, axis=1)
    assert err.mean() < 0.01
    assert static_err.mean() > 0.1
    # the clock: without the rover IMU's offset the rover's rate is read 2 ms off (what this test
    # can resolve is the sample timing itself)
    assert motion.t[0] == pytest.approx(rec.rover_imu()["t"][0] + rig.rover_imu.time_offset_s)


def test_gravity_in_L_follows_the_rover_tilt(drive_rec):
    """g_L from the rover gyro, started from the accelerometer's mean over 0.5 s, against the truth
    ``R_WL^T g_W``: the start-up direction is off by the rover's acceleration over g (it accelerates
    from 0.3 m/s then: ~0.3 m/s^2, ~1.9 deg; under 2.5 deg), and that error stays what it was (within
    0.2 deg: the gyro carries the tilt's changes) while the rover's tilt changes by more than 1 deg."""
    rec = drive_rec
    rig = rec.rig
    motion = RoverMotion(rec.rover_imu(), rig.rover_imu, gravity=rig.imu.gravity)
    scn = get_scenario("rover-drive")
    rover = build_rover(scn.rover, 0)
    t = np.arange(0.2, 2.8, 0.05)
    true_dir = np.einsum("nji,j->ni", rover.rotation(t), np.array([0.0, 0.0, -1.0]))
    est = np.array([motion.gravity_direction_L(float(x)) for x in t])
    ang = np.degrees(np.arccos(np.clip(np.sum(est * true_dir, 1), -1, 1)))
    level = np.degrees(np.arccos(np.clip(-true_dir[:, 2], -1, 1)))
    assert ang.max() < 2.5
    assert ang.max() - ang.min() < 0.2
    assert level.max() - level.min() > 1.0  # the tilt changes by more than the test's tolerance


def test_relative_acceleration_formula_matches_second_differences():
    """Noise-free, from the simulator's world trajectories: ``p''`` of ``t_LB`` by a central second
    difference (h = 0.25 ms: its truncation error, h^2/12 times the fourth derivative, is ~2e-4
    m/s^2 with the UAV's motor vibration in the motion) against ``R_LB f_B - R_LR f_R - alpha x r - w x (w x r) - 2 w x p'`` with the
    true IMU readings (``alpha`` a central difference of ``w_L``). The static model's ``R_LB f_B + g_L`` is off by the rover's acceleration and the
    rotating frame's terms (m/s^2)."""
    scn = get_scenario("rover-drive")
    cfg = scn.rig.rover_imu
    g = scn.rig.imu.gravity
    rover = build_rover(scn.rover, 0)
    rel = RelativeTrajectory(build_follow(rover, scn.physics, g, 0), rover)
    t = np.linspace(1.0, 20.0, 40)
    h = 2.5e-4
    p = rel.position(t)
    v = (rel.position(t + h) - rel.position(t - h)) / (2 * h)
    a_fd = (rel.position(t + h) - 2 * p + rel.position(t - h)) / h**2
    R_LB = rel.rotation(t)
    f_B = rel.uav_specific_force(t)
    f_R, _w_R = true_rover_imu(rover, cfg, g, t - cfg.time_offset_s)
    f_L = f_R @ cfg.R_LR.T
    w_L = rover.angular_velocity(t)
    alpha = (rover.angular_velocity(t + h) - rover.angular_velocity(t - h)) / (2 * h)
    a = np.array([relative_accel_L(R_LB[k], f_B[k], f_L[k], w_L[k], alpha[k], p[k], v[k], cfg.t_LR)
                  for k in range(len(t))])
    err = np.linalg.norm(a - a_fd, axis=1)
    g_L = np.einsum("nji,j->ni", rover.rotation(t), np.array([0.0, 0.0, -g]))
    static = np.einsum("nij,nj->ni", R_LB, f_B) + g_L
    static_err = np.linalg.norm(static - a_fd, axis=1)
    assert err.max() < 1e-3
    assert static_err.mean() > 0.5
    # every term matters: leaving out the Coriolis term alone is off by more than 0.1 m/s^2
    no_coriolis = a + 2.0 * np.cross(w_L, v)
    assert np.linalg.norm(no_coriolis - a_fd, axis=1).mean() > 0.1


def test_rover_model_default_and_refusals(drive_rec):
    rig = drive_rec.rig
    assert rover_model_for(None, rig, True) == "imu"
    assert rover_model_for(None, rig, False) == "static"
    assert rover_model_for(None, replace(rig, rover_imu=None), True) == "static"
    assert rover_model_for("static", rig, True) == "static"
    with pytest.raises(RoverModelError, match="no rover IMU"):
        rover_model_for("imu", rig, False)
    with pytest.raises(RoverModelError, match=r"no \[rover_imu\] table"):
        rover_model_for("imu", replace(rig, rover_imu=None), True)
    assert rover_model_for("constant-velocity", replace(rig, rover_imu=None), False) == "constant-velocity"
    with pytest.raises(RoverModelError, match="expected static, constant-velocity or imu"):
        rover_model_for("moving", rig, True)


def test_constant_rate_rover_recovers_a_turning_rovers_rate_and_gravity():
    """A rover turning at a constant 0.5 rad/s (yaw, with some roll rate) under a UAV fixed in the
    world (gyro 0): from exact PnP attitudes ``R_LB = R_WL^T R_WB`` at 100 Hz the estimated rate
    converges to the truth (the measurement is exact over its baseline; the filter's start-up decays
    as exp(-t / 0.5 s): under 1e-4 rad/s after 5 s), and gravity in L turns with the rover."""
    w_true = np.array([0.05, 0.0, 0.5])
    g0 = np.array([0.0, 0.0, -9.81])
    cr = ConstantRateRover(g0)
    R_WB = Rotation.from_euler("xyz", [0.1, -0.2, 0.3]).as_matrix()
    dt = 0.005
    for k in range(1, 1001):
        t = k * dt
        cr.propagate(dt, np.zeros(3))
        if k % 2 == 0:
            R_WL = Rotation.from_rotvec(w_true * t).as_matrix()
            cr.fix(t, R_WL.T @ R_WB)
    assert np.abs(cr.w_L - w_true).max() < 1e-4
    w, alpha, f, g = cr.at(5.0)
    assert np.array_equal(alpha, np.zeros(3)) and np.array_equal(f, -g)
    # g_L = R_WL(t)^T g_W; W is L at the first fix (t = 0.01 s), so compare L's turn since then: the
    # rate estimate's start-up lag leaves an error of a few degrees, bounded here by 5 deg
    g_true = Rotation.from_rotvec(w_true * (5.0 - 0.01)).as_matrix().T @ g0
    ang = np.degrees(np.arccos(np.clip(g @ g_true / (9.81 * np.linalg.norm(g)), -1, 1)))
    assert ang < 5.0
