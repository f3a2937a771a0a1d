"""BackEnd.set_calibration and the back-end node's tracks of another calibration version (no Zenoh)."""

from __future__ import annotations

import queue
from dataclasses import replace

import numpy as np

from nvbm.backend.node import BackendNode, BackendNodeOptions
from nvbm.backend.pipeline import BackEnd
from nvbm.messages.calibration import Calibration
from nvbm.messages.camera import distort_pixels, undistort_pixels
from nvbm.messages.events import TRACK_DTYPE
from nvbm.messages.keys import Keys
from nvbm.messages.wire import track_set
from nvbm.sim.scenarios import get_scenario


class FakeIO:
    def __init__(self):
        self.inbox, self.put = queue.Queue(), []

    def publisher(self, stream, key, **_k):
        return lambda msg: self.put.append((stream, msg))

    def subscribe(self, *a, **k):
        pass


def test_set_calibration_rebuilds_pnp_and_gravity_and_ignores_older_versions():
    rig = get_scenario("paper-hover").rig
    be = BackEnd(rig)
    cal = Calibration.from_rig(rig, version=5)
    g = np.array([0.0, np.sin(0.1), -np.cos(0.1)])
    cal = replace(cal, camera=replace(cal.camera, fx=800.0), gravity_direction_L=g,
                  landmark_positions=cal.landmark_positions + 0.01, time_offset_s=0.5)
    assert be.set_calibration(cal)
    assert be.calibration_version == 5 and be.pnp.K[0, 0] == 800.0
    np.testing.assert_allclose(be.pnp._pos_sorted, rig.landmark_positions[np.argsort(rig.landmark_ids)] + 0.01)
    np.testing.assert_allclose(be._g_L, rig.imu.gravity * g)
    assert not be.madgwick._level
    assert be.rig.camera_imu.time_offset_s == rig.camera_imu.time_offset_s  # the clock stays the rig's
    assert not be.set_calibration(replace(cal, version=4, camera=replace(cal.camera, fx=900.0)))
    assert be.pnp.K[0, 0] == 800.0


def test_node_carries_tracks_of_another_version_to_its_camera():
    rig = get_scenario("mars-far").rig  # distorted: the raw pixel is not the undistorted one
    node = BackendNode(rig, Keys(), FakeIO(), BackendNodeOptions(estimators=("tdkf",), calibration="online"))
    cal = Calibration.from_rig(rig, version=1)
    cal = replace(cal, camera=replace(cal.camera, fx=cal.camera.fx * 1.01, distortion=(-0.1, *cal.camera.distortion[1:])))
    node._take_calibration(cal)
    assert node.be.calibration_version == 1 and node.counters["calibration_changes"] == 1
    raw = np.array([[100.0, 200.0], [500.0, 100.0]])
    rows = np.zeros(2, TRACK_DTYPE)
    rows["landmark_id"] = [1, 2]
    und0 = undistort_pixels(rig.camera, raw)  # what a front end on version 0 sends
    rows["u_px"], rows["v_px"] = und0[:, 0], und0[:, 1]
    got = node._track_rows(track_set(rows, 1.0, 1, 0, calibration_version=0))
    uv = np.stack([got["u_px"], got["v_px"]], -1)
    np.testing.assert_allclose(distort_pixels(cal.apply(rig).camera, uv), raw, atol=1e-6)
    assert node.counters["tracks_recalibrated"] == 1
    same = node._track_rows(track_set(rows, 1.0, 2, 0, calibration_version=1))  # already in its version
    np.testing.assert_array_equal(same["u_px"], rows["u_px"])
    node._track_rows(track_set(rows, 1.0, 3, 0, calibration_version=9))  # a version it never saw: as is
    assert node.counters["tracks_calibration_unknown"] == 1


def test_fixed_mode_publishes_nothing_and_online_publishes_at_a_version_change_and_each_period():
    rig = get_scenario("tiny").rig

    class Src:
        cal = Calibration.from_rig(rig)

        def calibration(self):
            return self.cal

    io = FakeIO()
    fixed = BackendNode(rig, Keys(), io, BackendNodeOptions(estimators=("tdkf",)), calibration_source=Src())
    assert fixed.put_calibration is None
    fixed.step_calibration(0.0)
    src = Src()
    node = BackendNode(rig, Keys(), io, BackendNodeOptions(estimators=("tdkf",), calibration="online",
                                                           calibration_period_s=1.0), calibration_source=src)
    for t in (0.0, 0.3, 0.9):
        node.step_calibration(t)
    assert [m.version for _s, m in io.put] == [0]
    src.cal = replace(src.cal, version=1)
    node.step_calibration(1.0)  # new version: at once
    node.step_calibration(1.5)
    node.step_calibration(2.05)  # the period
    assert [m.version for _s, m in io.put] == [0, 1, 1]
    assert [m.seq for _s, m in io.put] == [1, 2, 3]
    assert node.be.calibration_version == 1


def test_a_new_gravity_vector_moves_the_tdkf_bias_not_its_trajectory():
    """The TDKF's input ``u = R f + g_L`` changes by the gravity difference when a calibration
    brings a new direction: the bias takes the difference, so the predicted trajectory is the one
    the old vector would have given (before the fix the TDKF on a 10 s slope went 0.72 -> 2.09 mm)."""
    from nvbm.backend.tdkf import Tdkf

    a, b = (Tdkf(accel_noise_density=0.05, accel_bias_random_walk=1e-3) for _ in range(2))
    for f in (a, b):
        f.reset(np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.0, -0.2]), accel_bias=np.array([0.05, -0.02, 0.01]))
    u = np.array([0.3, -0.1, 0.02])
    delta = np.array([1.35, -0.8, 0.12])  # ~9 deg of tilt times g
    b.shift_input(delta)
    for _ in range(200):
        a.predict(0.005, u)
        b.predict(0.005, u + delta)
    assert np.allclose(a.position, b.position, atol=1e-12) and np.allclose(a.velocity, b.velocity, atol=1e-12)
    assert np.allclose(b.accel_bias - a.accel_bias, delta)


def test_back_end_hands_the_tdkf_the_gravity_difference():
    rig = get_scenario("paper-hover").rig
    be = BackEnd(rig)
    be.initialised = True
    before = be.tdkf.accel_bias
    d = np.array([0.1, 0.0, -float(np.sqrt(1 - 0.01))])
    cal = replace(Calibration.from_rig(rig, version=2), gravity_direction_L=d)
    assert be.set_calibration(cal)
    assert np.allclose(be.tdkf.accel_bias - before, rig.imu.gravity * d - rig.imu.gravity_L)
