"""Camera model: projection agrees with OpenCV, undistortion inverts distortion."""

import cv2
import numpy as np

from nvbm.messages.camera import distort_pixels, in_image, project_camera_points, undistort_pixels
from nvbm.messages.rig import Camera

DAVIS = Camera(240, 180, 199.092366542, 198.82882047, 132.192071378, 110.712660011,
               (-0.368436311798, 0.150947243557, -0.000296130534385, -0.000759431726241, 0.0))
DVX = Camera(640, 480, 772.5, 772.5, 320.0, 240.0, (-0.12, 0.03, 0.0005, -0.0004, 0.001))


def test_projection_matches_opencv():
    rng = np.random.default_rng(0)
    p = rng.uniform([-2, -2, 3], [2, 2, 9], (200, 3))
    for cam in (DAVIS, DVX):
        ours = project_camera_points(cam, p)
        ref = cv2.projectPoints(p, np.zeros(3), np.zeros(3), cam.K, cam.dist)[0].reshape(-1, 2)
        np.testing.assert_allclose(ours, ref, atol=1e-9)
    assert np.isnan(project_camera_points(DVX, np.array([[0.0, 0.0, -1.0]]))).all()


def test_undistort_inverts_distort_over_the_sensor():
    for cam in (DAVIS, DVX):
        uu, vv = np.meshgrid(np.linspace(0, cam.width - 1, 25), np.linspace(0, cam.height - 1, 25))
        uv = np.stack([uu.ravel(), vv.ravel()], -1)
        back = distort_pixels(cam, undistort_pixels(cam, uv))
        assert np.abs(back - uv).max() < 1e-8


def test_in_image_edges():
    cam = DVX
    uv = np.array([[-0.5, 0.0], [-0.6, 0.0], [639.5, 479.5], [639.6, 10.0], [np.nan, 1.0]])
    np.testing.assert_array_equal(in_image(cam, uv), [True, False, True, False, False])
