"""A tilted rover (``Physics.rover_tilt_deg``, the ``paper-slope`` scenario): true gravity in L is
not along L's -z; the UAV's thrust and the IMU follow it, the written rig stays level."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from nvbm.messages.events import imu_accel
from nvbm.messages.rig import DOWN_L, load_rig
from nvbm.sim import SimError, get_scenario, run_sim, simulate
from nvbm.sim.physics import Physics, gravity_direction
from nvbm.sim.trajectory import build_trajectory


def test_gravity_direction_is_the_documented_rotation():
    assert gravity_direction(0.0, 0.0) == DOWN_L  # exactly: a level rover stays bit for bit
    for roll, pitch in ((8.0, 5.0), (-3.0, 12.0), (20.0, -30.0)):
        d = np.array(gravity_direction(roll, pitch))
        r, p = math.radians(roll), math.radians(pitch)
        Rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
        Ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
        assert np.allclose(d, Rx @ Ry @ [0.0, 0.0, -1.0], atol=1e-15)
        # its angle to L's -z is acos(cos roll cos pitch)
        assert math.degrees(math.acos(-d[2])) == pytest.approx(math.degrees(math.acos(math.cos(r) * math.cos(p))))
    # a roll about x tips gravity toward +y (the rover's left side is up), a pitch toward -x
    assert gravity_direction(8.0, 0.0)[1] > 0 and gravity_direction(0.0, 5.0)[0] < 0


@pytest.mark.parametrize("bad", [(50.0, 0.0), (0.0, -45.0), (float("nan"), 0.0), (1.0,), "flat", (True, 0.0)])
def test_bad_tilt_is_one_error(bad):
    with pytest.raises(SimError, match=r"Physics.rover_tilt_deg: expected \(roll, pitch\) in degrees"):
        Physics(rover_tilt_deg=bad)


def test_negative_angles_and_lists_are_accepted():
    assert Physics(rover_tilt_deg=[-8.0, 5.0]).rover_tilt_deg == (-8.0, 5.0)


def test_paper_slope_truth_and_written_rig():
    scn = get_scenario("paper-slope")
    assert scn.physics.rover_tilt_deg == (8.0, 5.0)
    assert scn.rig.imu.level and scn.rig.uncertainty.gravity_tilt_deg == 10.0
    true = scn.true_rig
    assert true.imu.gravity_direction_L == gravity_direction(8.0, 5.0)
    assert true.imu.tilt_deg == pytest.approx(9.4254, abs=1e-3)
    assert true.uncertainty == scn.rig.uncertainty  # the same declared table
    level = get_scenario("paper-square")
    assert level.true_rig is level.rig  # no tilt: the truth is the written rig


def test_level_gravity_as_a_scalar_or_a_vector_is_the_same_trajectory():
    scn = get_scenario("paper-square")
    t = np.linspace(0.0, 12.0, 500)
    a = build_trajectory(scn.trajectory, scn.physics, 9.81, 12.0, 3)
    b = build_trajectory(scn.trajectory, scn.physics, np.array([0.0, 0.0, -9.81]), 12.0, 3)
    assert np.array_equal(a.rotation(t), b.rotation(t))
    with pytest.raises(SimError, match="gravity: expected"):
        build_trajectory(scn.trajectory, scn.physics, [0.0, 0.0, 9.81], 12.0, 3)


def test_thrust_follows_true_gravity():
    """Body z is along ``a - g_L``: at rest it points against true gravity, 9.4 deg off L's z."""
    scn = get_scenario("paper-slope").with_physics(vibration_deg=0.0, vibration_accel_mps2=0.0, wander=False)
    g_L = scn.true_rig.imu.gravity_L
    traj = build_trajectory(scn.trajectory, scn.physics, g_L, 30.0, 0)
    t = np.linspace(0.0, 30.0, 301)
    z_B = traj.rotation(t)[:, :, 2]
    want = traj.acceleration(t) - g_L
    assert np.allclose(z_B, want / np.linalg.norm(want, axis=1, keepdims=True), atol=1e-12)
    rest = t < 1.0  # the ground idle
    assert np.allclose(z_B[rest], -g_L / np.linalg.norm(g_L), atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_imu_at_hover_measures_the_true_tilted_gravity(seed):
    """paper-slope, full IMU noise and vibration, wander off so the hold after take-off (camera
    times 4-5 s: the take-off ends at 4 s, the first leg starts at 5 s) is a hover.

    mean_k R_LB(t_k) (f_k - b_k) = mean(a_L) - g_L with b the true bias (``SimResult.imu_bias``).
    Tolerance: white noise 5.9e-4 m/s^2/sqrtHz * sqrt(200 Hz) = 8.3e-3 per sample, over 200 samples
    5.9e-4 per axis (4 sigma: 2.4e-3); the linear vibration (one 0.3 m/s^2 sine per axis at >= 30
    Hz) averages over 1 s to at most 0.3 / (pi * 30) = 3.2e-3 per axis. |error| < 0.01 m/s^2. The
    level-gravity answer [0, 0, 9.81] is 1.61 m/s^2 away.
    """
    scn = get_scenario("paper-slope").with_physics(wander=False)
    res = simulate(scn, seed=seed, duration_s=5.5)
    g_true = res.rig.imu.gravity_L
    t_cam = res.imu["t"] + res.rig.camera_imu.time_offset_s
    m = (t_cam >= 4.0) & (t_cam <= 5.0)
    R = res.trajectory.rotation(t_cam[m])
    f_L = np.einsum("nij,nj->ni", R, imu_accel(res.imu)[m] - res.imu_bias[m, :3]).mean(axis=0)
    assert np.linalg.norm(f_L - (-g_true)) < 0.01
    assert np.linalg.norm(f_L - np.array([0.0, 0.0, 9.81])) > 1.5
    angle = math.degrees(math.acos(f_L[2] / np.linalg.norm(f_L)))
    assert angle > 5.0 and angle == pytest.approx(9.425, abs=0.1)


def test_paper_slope_recording_writes_the_truth_beside_the_level_rig(tmp_path):
    out = run_sim("paper-slope", tmp_path / "rec", seed=1, duration_s=0.3, progress=False)
    written, true = load_rig(out / "rig.toml"), load_rig(out / "rig_true.toml")
    assert written.imu.level and written.uncertainty.gravity_tilt_deg == 10.0
    assert np.allclose(true.imu.gravity_direction_L, gravity_direction(8.0, 5.0), atol=1e-15)
    assert true.uncertainty == written.uncertainty
    # nothing else differs
    assert true.to_toml().replace(
        f"gravity_direction_L = [{', '.join(repr(x) for x in true.imu.gravity_direction_L)}]   # unit vector\n", ""
    ) == written.to_toml()
    meta = json.loads((out / "scenario.json").read_text())
    assert meta["physics"]["rover_tilt_deg"] == [8.0, 5.0]
    assert meta["gravity"]["true_tilt_deg"] == pytest.approx(9.4254, abs=1e-3)
    assert meta["gravity"]["written_direction_L"] == [0.0, 0.0, -1.0]
    level = run_sim("tiny", tmp_path / "tiny", seed=1, duration_s=0.3, progress=False)
    assert not (level / "rig_true.toml").exists()
