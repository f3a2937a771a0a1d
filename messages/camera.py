"""The rig camera model: pinhole K with OpenCV radial-tangential distortion (k1 k2 p1 p2 k3).

"Raw" pixels are what the sensor reports; "undistorted" pixels are the pinhole projection with the
same K and no distortion (what the LTKF, PnP and the smoother work on).
"""

from __future__ import annotations

import numpy as np

from .rig import Camera


def distort_normalized(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Apply radial-tangential distortion to normalised coordinates, (N, 2) -> (N, 2)."""
    k1, k2, p1, p2, k3 = np.asarray(dist, dtype=np.float64)
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def project_camera_points(camera: Camera, p_C: np.ndarray, *, distort: bool = True) -> np.ndarray:
    """Project (N, 3) points in the camera frame to (N, 2) pixels (NaN where z <= 0)."""
    p_C = np.asarray(p_C, dtype=np.float64).reshape(-1, 3)
    z = p_C[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = p_C[:, :2] / z[:, None]
    if distort and camera.has_distortion:
        xy = distort_normalized(xy, camera.dist)
    uv = np.stack([camera.fx * xy[:, 0] + camera.cx, camera.fy * xy[:, 1] + camera.cy], axis=-1)
    uv[z <= 0] = np.nan
    return uv


def undistort_normalized(xy_d: np.ndarray, dist: np.ndarray, iterations: int = 20) -> np.ndarray:
    """Invert :func:`distort_normalized` by Newton's method, (N, 2) -> (N, 2).

    Version-independent (OpenCV 4 and 5 differ in how ``undistortPoints`` iterates) and converges
    to ~1e-12 in a few steps for any lens whose distortion is monotone over the sensor.
    """
    k1, k2, p1, p2, k3 = np.asarray(dist, dtype=np.float64)
    xy = xy_d.copy()
    for _ in range(iterations):
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
        res = distort_normalized(xy, dist) - xy_d
        # Jacobian of the distortion map
        j11 = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
        j12 = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        j21 = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        j22 = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
        det = j11 * j22 - j12 * j21
        dx = (j22 * res[:, 0] - j12 * res[:, 1]) / det
        dy = (-j21 * res[:, 0] + j11 * res[:, 1]) / det
        xy = xy - np.stack([dx, dy], axis=-1)
        if np.nanmax(np.abs(res), initial=0.0) < 1e-13:
            break
    return xy


def undistort_pixels(camera: Camera, uv_raw: np.ndarray) -> np.ndarray:
    """Raw sensor pixels (N, 2) -> undistorted pixels (N, 2) with the same K."""
    uv_raw = np.asarray(uv_raw, dtype=np.float64).reshape(-1, 2)
    if not camera.has_distortion or uv_raw.shape[0] == 0:
        return uv_raw.copy()
    xy_d = np.stack([(uv_raw[:, 0] - camera.cx) / camera.fx, (uv_raw[:, 1] - camera.cy) / camera.fy], axis=-1)
    xy = undistort_normalized(xy_d, camera.dist)
    return np.stack([camera.fx * xy[:, 0] + camera.cx, camera.fy * xy[:, 1] + camera.cy], axis=-1)


def distort_pixels(camera: Camera, uv_undist: np.ndarray) -> np.ndarray:
    """Undistorted pixels (N, 2) -> raw sensor pixels (N, 2)."""
    uv = np.asarray(uv_undist, dtype=np.float64).reshape(-1, 2)
    if not camera.has_distortion:
        return uv.copy()
    xy = np.stack([(uv[:, 0] - camera.cx) / camera.fx, (uv[:, 1] - camera.cy) / camera.fy], axis=-1)
    xy = distort_normalized(xy, camera.dist)
    return np.stack([camera.fx * xy[:, 0] + camera.cx, camera.fy * xy[:, 1] + camera.cy], axis=-1)


def in_image(camera: Camera, uv: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
    """(N,) bool: pixel inside the sensor (pixel centres at integer coordinates), shrunk by a margin."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    with np.errstate(invalid="ignore"):
        return (
            (uv[:, 0] >= -0.5 + margin_px)
            & (uv[:, 0] <= camera.width - 0.5 - margin_px)
            & (uv[:, 1] >= -0.5 + margin_px)
            & (uv[:, 1] <= camera.height - 0.5 - margin_px)
        )
