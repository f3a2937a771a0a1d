"""The smoothers' relative kinematics on a driving rover (backend/smoother/relative.py, issue 17 item 3).

- the relative rate and acceleration (:func:`pseudo_gyro`, :func:`rover_accel_L`) against the
  simulator's ground-truth trajectories of the rover and the UAV (noise-free, exact rates);
- the relative preintegration (:class:`RelativeImu`) from noise-free IMU samples of both vehicles
  predicting the true relative state 10 ms and 100 ms ahead, where the static model is off by
  centimetres;
- a rover at rest gives the static model's preintegration;
- the smoothers without a rover are the static code path: same factors, same estimates.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from nvbm.backend.rover import RoverMotion
from nvbm.backend.smoother import BatchSmoother, FixedLagSmoother, SmootherConfig
from nvbm.backend.smoother.factors import Factors
from nvbm.backend.smoother.relative import RelativeImu, pseudo_gyro, relative_imu, rover_accel_L, smoother_rovers
from nvbm.messages.events import make_imu
from nvbm.sim.rover import RelativeTrajectory, build_follow, build_rover, true_rover_imu
from nvbm.sim.scenarios import get_scenario

H = 1e-3  # central-difference step of the truth's position, s


@pytest.fixture(scope="module")
def drive():
    """The rover-drive scenario's seed-0 trajectories, without the UAV's motor vibration (whose
    20-60 Hz a 200 Hz IMU cannot carry: a sampling error of either model, not of the kinematics)."""
    scn = get_scenario("rover-drive").with_physics(vibration_deg=0.0, vibration_accel_mps2=0.0)
    rig = scn.rig
    rover = build_rover(scn.rover, 0)
    uav = build_follow(rover, scn.physics, rig.imu.gravity, 0)
    return rig, rover, uav, RelativeTrajectory(uav, rover)


def _pva(rel, t):
    p = rel.position(t)
    v = (rel.position(t + H) - rel.position(t - H)) / (2 * H)
    a = (rel.position(t + H) - 2 * p + rel.position(t - H)) / H**2
    return p, v, a


def test_relative_rate_and_acceleration_match_the_simulator(drive):
    """At 40 times of 4-10 s (the rover at 1.2-1.3 m/s, turning at up to ~35 deg/s, rolling and
    pitching): ``w_B - R_BL w_L`` against the truth's relative rate to 1e-6 rad/s, and ``R_LB f_B +
    a_rov`` (the rover's rate, angular acceleration and accelerometer, at its lever arm t_LR) against
    the second difference of the truth's ``t_LB`` to 1e-4 m/s² (the differences' own error), while
    the relative acceleration is metres per second squared and the static model's (``R_LB f_B + g_L``,
    gravity fixed in L) is off by more than 0.5 m/s²."""
    rig, rover, uav, rel = drive
    cfg = rig.rover_imu
    t = np.linspace(4.0, 10.0, 40)
    p, v, acc = _pva(rel, t)
    R_LB = rel.rotation(t)
    w_L = rover.angular_velocity(t)
    alpha_L = (rover.angular_velocity(t + H) - rover.angular_velocity(t - H)) / (2 * H)
    f_R, w_R = true_rover_imu(rover, cfg, rig.imu.gravity, t - cfg.time_offset_s)
    f_L, w_L_imu = f_R @ cfg.R_LR.T, w_R @ cfg.R_LR.T
    np.testing.assert_allclose(w_L_imu, w_L, atol=1e-12)
    f_B, w_B = rel.uav_specific_force(t), uav.angular_velocity(t)
    truth_w = rel.angular_velocity(t)
    g_L = np.einsum("nji,j->ni", rover.rotation(t), np.array([0.0, 0.0, -rig.imu.gravity]))
    for k in range(len(t)):
        np.testing.assert_allclose(pseudo_gyro(w_B[k], R_LB[k], w_L[k]), truth_w[k], atol=1e-6)
        a = R_LB[k] @ f_B[k] + rover_accel_L(w_L[k], alpha_L[k], f_L[k], p[k], v[k], cfg.t_LR)
        np.testing.assert_allclose(a, acc[k], atol=1e-4)
    assert np.linalg.norm(acc, axis=1).mean() > 1.0
    static = np.einsum("nij,nj->ni", R_LB, f_B) + g_L
    assert np.linalg.norm(static - acc, axis=1).mean() > 0.5


@pytest.fixture(scope="module")
def imus(drive):
    """Noise-free 200 Hz IMU samples of both vehicles over 0-12 s; the rover's through RoverMotion
    (its clock, mount and lever arm as a recording has them)."""
    rig, rover, uav, rel = drive
    cfg = rig.rover_imu
    tr = np.arange(0.0, 12.0, 1.0 / cfg.rate_hz)
    f_R, w_R = true_rover_imu(rover, cfg, rig.imu.gravity, tr)
    motion = RoverMotion(make_imu(tr, f_R, w_R), cfg, gravity=rig.imu.gravity)
    ti = np.arange(0.0, 12.0, 1.0 / rig.imu.rate_hz)
    return motion, ti.tolist(), list(rel.uav_specific_force(ti)), list(uav.angular_velocity(ti))


@pytest.mark.parametrize("T, tol_p", [(0.01, 1e-5), (0.1, 5e-4)])
def test_the_relative_preintegration_predicts_the_true_relative_state(drive, imus, T, tol_p):
    """From the true ``(R_LB, t_LB, v)`` at 20 times of 4-10 s, the relative preintegration of the
    two IMUs' noise-free samples predicts the true state ``T`` ahead: position to ``tol_p`` (10 ms:
    10 um; 100 ms: 0.5 mm -- the rover's angular acceleration is a Savitzky-Golay derivative of its
    gyro), attitude to 1e-5 rad; the static model's preintegration (the UAV IMU alone, gravity
    fixed in L) is off by ten times that on average (the rover's acceleration, rotation and tilt)."""
    rig, rover, uav, rel = drive
    motion, ts, acc, gyro = imus
    f = Factors(rig, SmootherConfig())
    ri = relative_imu(Factors(rig, SmootherConfig()), motion)
    zero = gtsam.imuBias.ConstantBias()
    err_p, err_r, err_static = [], [], []
    for t0 in np.linspace(4.0, 10.0, 20):
        t1 = t0 + T
        R0 = rel.rotation(t0)[0]
        p0, v0, _ = (x[0] for x in _pva(rel, np.array([t0])))
        nav0 = gtsam.NavState(gtsam.Rot3(R0), p0, v0)
        nav = ri.pim(zero, ts, acc, gyro, t0, t1, R0, p0, v0).predict(nav0, zero)
        p1 = rel.position(t1)[0]
        err_p.append(np.linalg.norm(nav.position() - p1))
        err_r.append(np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(rel.rotation(t1)[0]).between(nav.attitude()))))
        pim = f.new_pim(zero)
        f.integrate(pim, ts, acc, gyro, t0, t1)
        err_static.append(np.linalg.norm(pim.predict(nav0, zero).position() - p1))
    assert max(err_p) < tol_p
    assert max(err_r) < 1e-5
    assert np.mean(err_static) > 10 * tol_p


class _RoverAtRest:
    """A parked rover's IMU as RoverMotion gives it: no rate, its accelerometer reading ``-g_L``."""

    def __init__(self, g_L, t_LR):
        self.g_L = np.asarray(g_L, dtype=np.float64)
        self.t_LR = np.asarray(t_LR, dtype=np.float64)

    def at(self, t):
        return np.zeros(3), np.zeros(3), -self.g_L, self.g_L


def test_a_rover_at_rest_gives_the_static_preintegration(drive, imus):
    """Gravity cancels between the accelerometers: with the rover at rest (``f_L = -g_L``, no rate)
    the relative preintegration is the static model's, its ``n_gravity`` the rig's gravity, its
    deltas the same to 1e-12 (only the noise differs, by the rover IMU's densities)."""
    rig = drive[0]
    _, ts, acc, gyro = imus
    f = Factors(rig, SmootherConfig())
    ri = RelativeImu(Factors(rig, SmootherConfig()), _RoverAtRest(rig.imu.gravity_L, (0.3, -0.2, 0.5)),
                     t_LR=(0.3, -0.2, 0.5))
    bias = gtsam.imuBias.ConstantBias(np.array([0.01, -0.02, 0.005]), np.array([1e-3, -2e-3, 5e-4]))
    t0, t1 = 5.0, 5.1
    lin = (np.eye(3), np.array([-5.0, 0.0, 1.5]), np.array([0.2, 0.0, 0.0]))
    a = ri.pim(bias, ts, acc, gyro, t0, t1, *lin)
    b = f.new_pim(bias)
    f.integrate(b, ts, acc, gyro, t0, t1)
    np.testing.assert_allclose(ri.segments(bias, ts, acc, gyro, t0, t1, *lin)[1], rig.imu.gravity_L, atol=1e-12)
    np.testing.assert_allclose(a.deltaRij().matrix(), b.deltaRij().matrix(), atol=1e-12)
    np.testing.assert_allclose(a.deltaPij(), b.deltaPij(), atol=1e-12)
    np.testing.assert_allclose(a.deltaVij(), b.deltaVij(), atol=1e-12)


def test_without_a_rover_the_smoothers_are_the_static_code_path(drive):
    """``rover=None`` (``--rover-model static``, or a recording without a rover IMU): no relative
    preintegration, the factors' gravity-direction switch untouched; the runner's mapping gives
    the rover IMU to both forms and the constant-rate model to the fixed-lag form beside a TDKF."""
    rig = drive[0]
    for cls in (FixedLagSmoother, BatchSmoother):
        sm = cls(rig, SmootherConfig())
        assert sm._rel is None
    assert smoother_rovers(None, True) == (("static", "static"), (None, None))

    class Cv:
        t_LR = np.zeros(3)

        def at(self, t):
            return np.zeros(3), np.zeros(3), -rig.imu.gravity_L, rig.imu.gravity_L

    cv = Cv()
    assert smoother_rovers(cv, True) == (("constant-velocity", "static"), (cv, None))
    assert smoother_rovers(cv, False) == (("static", "static"), (None, None))
