"""The rig's gravity direction in the filter path (Madgwick, the TDKF's kinematic acceleration, BackEnd).

A rover on a slope has gravity off L's -z (``rig.imu.gravity_direction_L``). With the true
vector the filters' tilt and acceleration errors are small; with ``[0, 0, -g]`` they are the slope
itself. A level rig runs the level equations bit for bit.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nvbm.backend.geometry import R_from_rpy, look_at_R_LB, rotation_angle
from nvbm.backend.madgwick import Madgwick
from nvbm.backend.pipeline import BackEnd
from nvbm.backend.pnp import PnpSolver
from nvbm.messages.events import TRACK_DTYPE, make_imu
from nvbm.sim.scenarios import get_scenario

G = 9.81


def tilted(deg: float, azimuth_deg: float = 30.0) -> tuple[float, float, float]:
    """Unit gravity direction ``deg`` away from -z, leaning toward ``azimuth_deg`` in L's x-y plane."""
    a, b = math.radians(deg), math.radians(azimuth_deg)
    return (math.sin(a) * math.cos(b), math.sin(a) * math.sin(b), -math.cos(a))


def attitude(t: np.ndarray):
    """R_LB (N, 3, 3) and body rates (N, 3): a swaying, slowly turning hover (roll/pitch ±10°)."""
    A, f, ph = np.radians([10.0, 8.0, 40.0]), np.array([0.21, 0.29, 0.05]), np.array([0.3, 1.1, 2.0])
    rot = Rotation.from_euler("ZYX", (A * np.sin(2 * np.pi * f * t[:, None] + ph))[:, ::-1])
    R = rot.as_matrix()
    dt = t[1] - t[0]
    w = np.vstack([(rot[:-1].inv() * rot[1:]).as_rotvec() / dt, np.zeros((1, 3))])  # body rate over each step
    return R, w


def run_madgwick(direction_filter, direction_true, seed: int = 3, seconds: float = 30.0):
    """Madgwick on a hover under ``direction_true`` gravity, told ``direction_filter``; yaw from truth at 100 Hz.
    Returns the largest attitude error (deg) over the last 10 s."""
    rng = np.random.default_rng(seed)
    dt = 0.005
    t = np.arange(0.0, seconds, dt)
    R, w = attitude(t)
    g_L = G * np.asarray(direction_true)
    m = Madgwick(beta=0.05, gyro_bias_gain=0.0, q0_xyzw=Rotation.from_matrix(R[0]).as_quat(),
                 gravity_direction_L=direction_filter)
    err = []
    for k in range(1, t.size):
        f_B = R[k].T @ (-g_L) + rng.normal(0.0, 0.02, 3)  # at rest in position: specific force = -g
        m.predict(dt, w[k - 1] + rng.normal(0.0, 1e-3, 3), f_B)
        if k % 2 == 0:
            m.update_yaw(math.atan2(R[k][1, 0], R[k][0, 0]))
        if t[k] > seconds - 10.0:
            err.append(math.degrees(rotation_angle(m.R_LB, R[k])))
    return max(err)


@pytest.mark.parametrize("slope_deg", [5.0, 8.0])
def test_madgwick_with_the_true_gravity_vector_keeps_the_tilt(slope_deg):
    d = tilted(slope_deg)
    right = run_madgwick(d, d)
    wrong = run_madgwick((0.0, 0.0, -1.0), d)
    assert right < 0.5
    assert wrong > 0.7 * slope_deg  # the filter levels the body to the wrong "down"


def test_madgwick_level_runs_are_unchanged_and_the_general_form_reduces_to_them():
    """The level default and an explicit (0, 0, -1) give the same bits; the general equations with
    an up direction along z (forced) give the same numbers to rounding."""
    a = run_madgwick((0.0, 0.0, -1.0), (0.0, 0.0, -1.0), seconds=12.0)
    b = run_madgwick([0.0, 0.0, -1.0], (0.0, 0.0, -1.0), seconds=12.0)
    assert a == b
    m1, m2 = Madgwick(beta=0.1), Madgwick(beta=0.1)
    m2._level = False  # the general form (eq. 19-20) with d = e_z
    rng = np.random.default_rng(0)
    for _ in range(500):
        w, f = rng.normal(0, 0.5, 3), rng.normal(0, 1, 3) + (0, 0, G)
        m1.predict(0.005, w, f)
        m2.predict(0.005, w, f)
    assert np.abs(m1.q_xyzw - m2.q_xyzw).max() < 1e-12


def test_madgwick_aligns_to_the_tilted_up_direction_and_accel_L_removes_tilted_gravity():
    d = tilted(8.0, azimuth_deg=-70.0)
    R = R_from_rpy(0.2, -0.1, 0.7)
    g_L = G * np.asarray(d)
    m = Madgwick(gravity_direction_L=d)
    f_B = R.T @ (-g_L)
    m.predict(0.005, (0.0, 0.0, 0.0), f_B)  # aligns to the first specific force
    assert np.allclose(m.R_LB.T @ (-np.asarray(d)), f_B / G, atol=1e-12)
    m = Madgwick(q0_xyzw=Rotation.from_matrix(R).as_quat(), gravity_direction_L=d)
    a_L = np.array([0.3, -0.2, 0.5])
    assert np.allclose(m.accel_L(R.T @ (a_L - g_L), g_L), a_L, atol=1e-12)
    # told [0, 0, -g] the same rover at rest shows g sin(8 deg) of horizontal acceleration
    assert np.linalg.norm(m.accel_L(R.T @ (-g_L), G)[:2]) == pytest.approx(G * math.sin(math.radians(8.0)), rel=1e-9)
    with pytest.raises(ValueError, match="gravity_direction_L"):
        Madgwick(gravity_direction_L=(0.0, 0.0, -2.0))
    with pytest.raises(ValueError, match="points up"):
        Madgwick(gravity_direction_L=(0.0, 0.0, 1.0))


# --------------------------------------------------------------------------- BackEnd (TDKF + PnP)


def hover_streams(rig, direction_true, seconds: float, seed: int = 1):
    """IMU samples (IMU clock) and exact undistorted tracks of a body hovering 5 m from the rover."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / rig.imu.rate_hz
    t = np.arange(0.0, seconds, dt)
    eye = np.array([-5.0, 0.3, 1.5])
    R0 = look_at_R_LB(eye, np.array([0.0, 0.0, 1.0]))
    R_sway, _w = attitude(t)
    R = np.array([R0 @ Rotation.from_rotvec(0.3 * Rotation.from_matrix(r).as_rotvec()).as_matrix() for r in R_sway])
    w = np.vstack([(Rotation.from_matrix(R[:-1]).inv() * Rotation.from_matrix(R[1:])).as_rotvec() / dt,
                   np.zeros((1, 3))])
    g_L = G * np.asarray(direction_true)
    f = np.einsum("nji,j->ni", R, -g_L) + rng.normal(0.0, 0.01, (t.size, 3))
    imu = make_imu(t - rig.camera_imu.time_offset_s, f, w + rng.normal(0.0, 5e-4, (t.size, 3)))
    pnp = PnpSolver(rig)
    ids = rig.landmark_ids
    tracks = []
    for k in range(t.size):
        uv = pnp.project(ids, R[k], eye) + rng.normal(0.0, 0.1, (ids.size, 2))
        rows = np.empty(ids.size, TRACK_DTYPE)
        rows["t"], rows["landmark_id"], rows["u_px"], rows["v_px"], rows["var_px2"] = t[k], ids, uv[:, 0], uv[:, 1], 0.1
        tracks.append(rows)
    return t, R, eye, imu, tracks


def run_backend(rig, imu, tracks):
    be = BackEnd(rig)
    out = []
    for k in range(imu.shape[0]):
        pred = be.process_imu(imu[k : k + 1])
        corr = be.process_tracks(tracks[k])
        row = corr if corr.shape[0] else pred
        if row.shape[0]:
            out.append(row)
    return be, np.concatenate(out)


def test_backend_on_a_slope_with_the_rig_vector_has_small_tilt_and_acceleration_errors():
    rig0 = get_scenario("paper-hover").rig
    d = tilted(8.0)
    t, R, eye, imu, tracks = hover_streams(rig0, d, seconds=6.0)
    rig_right = replace(rig0, imu=replace(rig0.imu, gravity_direction_L=d))
    be_r, est_r = run_backend(rig_right, imu, tracks)
    be_w, est_w = run_backend(rig0, imu, tracks)

    def tilt_err(be_):
        return math.degrees(rotation_angle(be_.madgwick.R_LB, R[-1]))

    late_r = est_r["t"] > 4.0
    pos_err_r = np.linalg.norm(np.stack([est_r["px"], est_r["py"], est_r["pz"]], -1)[late_r] - eye, axis=1)
    assert tilt_err(be_r) < 0.05
    assert pos_err_r.max() < 0.01
    # the TDKF's acceleration input: ~0 at rest with the rig's vector; with [0, 0, -g] the PnP tilt gain
    # keeps the attitude (the "TDKF copes") but g sin(8 deg) = 1.37 m/s^2 of false horizontal
    # acceleration is left for the TDKF's bias state to absorb
    f_last = np.array([imu["ax"][-1], imu["ay"][-1], imu["az"][-1]])
    assert np.linalg.norm(be_r.madgwick.accel_L(f_last, rig_right.imu.gravity_L)) < 0.1
    assert np.linalg.norm(be_r.tdkf.accel_bias) < 0.05
    assert np.linalg.norm(be_w.tdkf.accel_bias[:2]) > 1.0


def test_backend_on_a_level_rig_is_bit_for_bit_todays():
    """A level rig's BackEnd output, hashed: the digest was computed with the code before gravity
    vectors existed (commit 1770961) on this same input."""
    rig = get_scenario("paper-hover").rig
    _t, _R, _eye, imu, tracks = hover_streams(rig, (0.0, 0.0, -1.0), seconds=2.0)
    _be, est = run_backend(rig, imu, tracks)
    assert est.shape[0] > 300
    assert hashlib.sha256(est.tobytes()).hexdigest() == LEVEL_DIGEST


LEVEL_DIGEST = "dbabaebc6af8d076d16af9067f21c7a6662527e3496023a68e5968885772912e"
