"""The front end at a new calibration version: the LTKF switches its camera, live tracks carried over."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from nvbm.frontend.ltkf import Ltkf
from nvbm.frontend.pipeline import FrontEnd
from nvbm.messages.calibration import Calibration
from nvbm.messages.camera import distort_pixels, undistort_pixels
from nvbm.sim.scenarios import get_scenario


def test_ltkf_set_camera_carries_tracks_through_the_raw_pixel():
    rig = get_scenario("mars-far").rig  # a distorted lens
    cam = rig.camera
    assert cam.has_distortion
    new = replace(cam, fx=cam.fx * 1.01, cx=cam.cx + 2.0, distortion=(cam.distortion[0] * 0.9, *cam.distortion[1:]))
    lt = Ltkf(cam)
    raw = np.array([[100.0, 80.0], [600.0, 420.0]])
    und = undistort_pixels(cam, raw)
    for i, z in enumerate(und):
        lt.update(i + 1, z, 0.0)
    lt.set_camera(new)
    assert lt.camera == new
    for i in (1, 2):
        tr = lt.tracks[i]
        np.testing.assert_allclose(distort_pixels(new, tr.x[None])[0], raw[i - 1], atol=1e-6)
        np.testing.assert_allclose(tr.x_anchor, tr.x)
    # no distortion on either side: the raw pixel is the undistorted one, tracks stay put
    pin = replace(cam, distortion=(0.0,) * 5)
    lt = Ltkf(pin)
    lt.update(1, np.array([50.0, 60.0]), 0.0)
    lt.set_camera(replace(pin, fx=pin.fx * 1.05))
    np.testing.assert_array_equal(lt.tracks[1].x, [50.0, 60.0])


def test_front_end_takes_only_newer_versions_and_keeps_the_rigs_clock_offset():
    rig = get_scenario("tiny").rig
    fe = FrontEnd(rig)
    assert fe.calibration_version == 0
    cal = Calibration.from_rig(rig, version=2)
    cal = replace(cal, camera=replace(cal.camera, fy=cal.camera.fy * 0.99), time_offset_s=0.01,
                  t_CB=cal.t_CB + 0.002)
    assert fe.set_calibration(cal)
    assert fe.calibration_version == 2 and fe.ltkf.camera.fy == cal.camera.fy and fe.rig.camera.fy == cal.camera.fy
    np.testing.assert_allclose(fe._lever_C, -(rig.camera_imu.t_CB + 0.002))
    assert fe.rig.camera_imu.time_offset_s == rig.camera_imu.time_offset_s
    assert not fe.set_calibration(replace(cal, version=1))
    assert not fe.set_calibration(cal)
    assert fe.calibration_version == 2
