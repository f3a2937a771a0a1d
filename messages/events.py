"""The project's structured dtypes: events, IMU samples and poses.

One dtype for each kind of sample, defined once here and used everywhere: functions take and
return structured arrays of these, never per-sample Python objects.

- ``EVENT_DTYPE``: ``t`` seconds (float64, camera clock), ``x`` pixel column, ``y`` pixel row
  (uint16, raw sensor pixels), ``p`` polarity 0/1 (uint8; the paper's -1/+1 is ``2p - 1``).
- ``IMU_DTYPE``: ``t`` seconds (IMU clock), specific force ``ax ay az`` in B (m/s^2, reads +g up
  at rest) and angular rate ``gx gy gz`` in B (rad/s).
- ``ROVER_IMU_DTYPE``: the same fields for the rover's own IMU (``rover_imu.txt``): ``t`` on the
  rover IMU's clock, specific force and angular rate in its body frame R (rig ``[rover_imu]``).
- ``POSE_DTYPE``: ``t`` seconds, position ``px py pz`` (m) and orientation quaternion
  ``qx qy qz qw`` (Hamilton, scalar last) of ``T_LB`` -- B expressed in L.
"""

from __future__ import annotations

import numpy as np

EVENT_DTYPE = np.dtype([("t", np.float64), ("x", np.uint16), ("y", np.uint16), ("p", np.uint8)])
IMU_DTYPE = np.dtype(
    [("t", np.float64)] + [(k, np.float64) for k in ("ax", "ay", "az", "gx", "gy", "gz")]
)
#: The rover IMU's samples: the UAV IMU's fields, read in the rover IMU's clock and frame R.
ROVER_IMU_DTYPE = IMU_DTYPE
POSE_DTYPE = np.dtype(
    [("t", np.float64)] + [(k, np.float64) for k in ("px", "py", "pz", "qx", "qy", "qz", "qw")]
)


def make_events(t, x, y, p) -> np.ndarray:
    """Build an ``EVENT_DTYPE`` array from column arrays (copied, cast to the field types)."""
    t = np.asarray(t)
    ev = np.empty(t.shape[0], dtype=EVENT_DTYPE)
    ev["t"], ev["x"], ev["y"], ev["p"] = t, x, y, p
    return ev


def make_imu(t, accel, gyro) -> np.ndarray:
    """Build an ``IMU_DTYPE`` array from ``t`` (N,), ``accel`` (N, 3) m/s^2, ``gyro`` (N, 3) rad/s."""
    t = np.asarray(t, dtype=np.float64)
    accel = np.asarray(accel, dtype=np.float64).reshape(-1, 3)
    gyro = np.asarray(gyro, dtype=np.float64).reshape(-1, 3)
    out = np.empty(t.shape[0], dtype=IMU_DTYPE)
    out["t"] = t
    for i, k in enumerate(("ax", "ay", "az")):
        out[k] = accel[:, i]
    for i, k in enumerate(("gx", "gy", "gz")):
        out[k] = gyro[:, i]
    return out


def make_poses(t, p_xyz, q_xyzw) -> np.ndarray:
    """Build a ``POSE_DTYPE`` array from ``t`` (N,), positions (N, 3) m, quaternions (N, 4) xyzw."""
    t = np.asarray(t, dtype=np.float64)
    p_xyz = np.asarray(p_xyz, dtype=np.float64).reshape(-1, 3)
    q_xyzw = np.asarray(q_xyzw, dtype=np.float64).reshape(-1, 4)
    out = np.empty(t.shape[0], dtype=POSE_DTYPE)
    out["t"] = t
    for i, k in enumerate(("px", "py", "pz")):
        out[k] = p_xyz[:, i]
    for i, k in enumerate(("qx", "qy", "qz", "qw")):
        out[k] = q_xyzw[:, i]
    return out


def imu_accel(imu: np.ndarray) -> np.ndarray:
    """(N, 3) specific force in B, m/s^2, from an ``IMU_DTYPE`` array."""
    return np.stack([imu["ax"], imu["ay"], imu["az"]], axis=-1)


def imu_gyro(imu: np.ndarray) -> np.ndarray:
    """(N, 3) angular rate in B, rad/s, from an ``IMU_DTYPE`` array."""
    return np.stack([imu["gx"], imu["gy"], imu["gz"]], axis=-1)


def pose_positions(poses: np.ndarray) -> np.ndarray:
    """(N, 3) positions of ``T_LB`` in L, metres."""
    return np.stack([poses["px"], poses["py"], poses["pz"]], axis=-1)


def pose_quats_xyzw(poses: np.ndarray) -> np.ndarray:
    """(N, 4) orientation quaternions of ``T_LB``, scalar last."""
    return np.stack([poses["qx"], poses["qy"], poses["qz"], poses["qw"]], axis=-1)


#: One NVBM: an identified landmark's blob centroid in one window (raw sensor pixels).
#: ``t`` is the window's end (camera clock), ``window_s`` its length.
NVBM_DTYPE = np.dtype(
    [
        ("t", np.float64),
        ("window_s", np.float64),
        ("landmark_id", np.int32),
        ("freq_hz", np.float64),
        ("u_px", np.float64),
        ("v_px", np.float64),
        ("n_transitions", np.int32),
    ]
)

#: One LTKF track sample at the IMU rate: undistorted pixels (pinhole K, no distortion), camera clock.
#: ``var_px2`` is the mean of the two diagonal entries of the track covariance.
TRACK_DTYPE = np.dtype(
    [
        ("t", np.float64),
        ("landmark_id", np.int32),
        ("u_px", np.float64),
        ("v_px", np.float64),
        ("var_px2", np.float64),
    ]
)

#: Estimate status codes (``ESTIMATE_DTYPE["status"]``).
STATUS_LOST, STATUS_DEGRADED, STATUS_OK = 0, 1, 2
STATUS_NAMES = {STATUS_LOST: "lost", STATUS_DEGRADED: "degraded", STATUS_OK: "ok"}

#: One state estimate: ``T_LB`` (position m, quaternion xyzw), velocity of B in L (m/s), the
#: diagonal of the position covariance (m^2), status, landmarks used, camera clock.
ESTIMATE_DTYPE = np.dtype(
    [("t", np.float64)]
    + [(k, np.float64) for k in ("px", "py", "pz", "qx", "qy", "qz", "qw", "vx", "vy", "vz")]
    + [(k, np.float64) for k in ("var_px", "var_py", "var_pz")]
    + [("status", np.uint8), ("n_landmarks", np.uint8)]
)


def estimates_to_poses(est: np.ndarray) -> np.ndarray:
    """The ``POSE_DTYPE`` view (t, position, quaternion) of ``ESTIMATE_DTYPE`` rows (a copy)."""
    out = np.empty(est.shape[0], POSE_DTYPE)
    for k in POSE_DTYPE.names:
        out[k] = est[k]
    return out
