"""Trajectory: smoothness, exact derivatives, thrust-consistent attitude, camera facing the rover."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nvbm.messages.events import pose_quats_xyzw
from nvbm.sim.physics import Physics
from nvbm.sim.scenarios import get_scenario
from nvbm.sim.trajectory import build_trajectory


def _traj(name, physics=None, end_s=40.0, seed=0):
    scn = get_scenario(name)
    return build_trajectory(scn.trajectory, physics or scn.physics, scn.true_rig.imu.gravity_L, end_s, seed), scn


def test_velocity_and_acceleration_are_the_derivatives_of_position():
    traj, _ = _traj("paper-square")
    t = np.random.default_rng(0).uniform(0.0, 30.0, 300)
    h = 1e-4
    p = [traj.position(t + k * h) for k in (-2, -1, 0, 1, 2)]
    v_fd = (p[0] - 8 * p[1] + 8 * p[3] - p[4]) / (12 * h)
    a_fd = (-p[0] + 16 * p[1] - 30 * p[2] + 16 * p[3] - p[4]) / (12 * h * h)
    assert np.abs(traj.velocity(t) - v_fd).max() < 1e-6
    # vibration included (0.3 m/s^2 at 30-60 Hz); the FD is limited by roundoff ~ 1e-15 / h^2
    assert np.abs(traj.acceleration(t) - a_fd).max() < 2e-3


def test_motion_is_continuous_through_segment_boundaries():
    traj, _ = _traj("paper-square", Physics.ideal())
    eps = 1e-7
    for t0 in traj.seg_t0[1:]:
        t = np.array([t0 - eps, t0 + eps])
        assert np.abs(np.diff(traj.position(t), axis=0)).max() < 1e-6
        assert np.abs(np.diff(traj.velocity(t), axis=0)).max() < 1e-5
        assert np.abs(np.diff(traj.acceleration(t), axis=0)).max() < 1e-5  # C2 ...
        w = traj.angular_velocity(t)
        assert np.abs(np.diff(w, axis=0)).max() < 1e-4  # ... and continuous body rates (C3)


def test_angular_velocity_matches_an_independent_finite_difference():
    traj, _ = _traj("paper-square")  # with the motor wobble
    t = np.random.default_rng(1).uniform(0.5, 30.0, 200)
    h = 2e-6
    Rm, Rp = traj.rotation(t - h), traj.rotation(t + h)
    # omega_L = vee(dR R^T); omega_B = R^T omega_L
    w_L = Rotation.from_matrix(Rp @ np.swapaxes(Rm, 1, 2)).as_rotvec() / (2 * h)
    w_B = np.einsum("nji,nj->ni", traj.rotation(t), w_L)
    assert np.abs(traj.angular_velocity(t) - w_B).max() < 1e-4
    assert np.abs(w_B).max() > 0.1  # the wobble is in it


def test_attitude_follows_the_thrust_and_faces_the_rover():
    traj, scn = _traj("paper-square", Physics(vibration_deg=0.0, vibration_accel_mps2=0.0))
    t = np.linspace(0.0, 30.0, 3001)
    R = traj.rotation(t)
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    thrust = traj.acceleration(t) + np.array([0.0, 0.0, 9.81])
    thrust /= np.linalg.norm(thrust, axis=1, keepdims=True)
    assert np.allclose(R[:, :, 2], thrust, atol=1e-9)  # body z along a + g e_z
    to_rover = np.asarray(scn.trajectory.look_at)[None, :2] - traj.position(t)[:, :2]
    x_h = R[:, :2, 0]
    cos = np.sum(x_h * to_rover, 1) / np.linalg.norm(x_h, axis=1) / np.linalg.norm(to_rover, axis=1)
    ang = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    assert ang.max() < 2.0  # heading toward the rover, up to the 1 deg yaw wander
    # body y is left: x_B cross y_B = z_B
    assert np.allclose(np.cross(R[:, :, 0], R[:, :, 1]), R[:, :, 2], atol=1e-12)


@pytest.mark.parametrize(
    "name, lo, hi, frac_lo, frac_hi",
    [("paper-square", 3.9, 7.0, 4.0, 7.0), ("paper-hover", 4.8, 5.3, 4.8, 5.3), ("mars-far", 9.5, 21.6, 10.0, 21.5)],
)
def test_range_envelopes(name, lo, hi, frac_lo, frac_hi):
    traj, scn = _traj(name)
    t = np.linspace(0.0, scn.duration_s, 2000)
    r = np.linalg.norm(traj.position(t) - np.asarray(scn.trajectory.look_at), axis=1)
    assert lo <= r.min() and r.max() <= hi
    assert np.mean((r >= frac_lo) & (r <= frac_hi)) > 0.9


def test_poses_quaternions_unit_and_continuous():
    traj, _ = _traj("paper-square")
    gt = traj.poses(np.arange(0, 30, 0.005))
    q = pose_quats_xyzw(gt)
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    assert np.all(np.sum(q[1:] * q[:-1], axis=1) > 0.99)
    assert np.allclose(Rotation.from_quat(q).as_matrix(), traj.rotation(gt["t"]), atol=1e-12)


def test_same_seed_same_trajectory():
    a, _ = _traj("paper-square", seed=3)
    b, _ = _traj("paper-square", seed=3)
    c, _ = _traj("paper-square", seed=4)
    t = np.linspace(0, 20, 500)
    assert np.array_equal(a.position(t), b.position(t))
    assert not np.array_equal(a.position(t), c.position(t))
    assert np.abs(a.position(t) - c.position(t)).max() < 0.2  # same flight, different wander/vibration
