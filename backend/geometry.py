"""Rotation and quaternion helpers shared by the back-end estimators (numpy only).

Conventions (DESIGN.md): L is z up; a pose ``T_LB`` maps B coordinates into L
(``p_L = R_LB p_B + t_LB``); quaternions are Hamilton, scalar last (``q_xyzw``) at every
interface. Euler angles are intrinsic ZYX (yaw ψ about L z, then pitch θ, then roll φ):
``R_LB = Rz(ψ) Ry(θ) Rx(φ)``; with z up, positive pitch is nose down.

Rotation uncertainties are *left* perturbations expressed in L: ``R = exp([δθ]x) R̂``,
``δθ`` (3,) rad in L. :func:`rpy_jacobian_left` maps them to (roll, pitch, yaw).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from nvbm.messages.rotations import R_from_quat_xyzw, quat_xyzw_from_R  # re-exported: one copy

__all__ = [
    "wrap_angle",
    "skew",
    "so3_exp",
    "so3_log",
    "rotation_angle",
    "quat_xyzw_from_R",
    "R_from_quat_xyzw",
    "rpy_from_R",
    "R_from_rpy",
    "yaw_from_R",
    "rpy_jacobian_left",
    "cov_rpy_from_cov_rot",
    "look_at_R_LB",
]


def wrap_angle(a):
    """Wrap angle(s) in rad to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def skew(v: np.ndarray) -> np.ndarray:
    """(3,) -> (3, 3) cross-product matrix ``[v]x`` with ``[v]x w = v x w``."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) rad -> rotation matrix (3, 3)."""
    return Rotation.from_rotvec(np.asarray(phi, dtype=np.float64)).as_matrix()


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> rotation vector (3,) rad."""
    return Rotation.from_matrix(R).as_rotvec()


def rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle (rad) of the rotation taking ``R_b`` to ``R_a`` (geodesic distance on SO(3))."""
    c = (np.trace(R_a @ R_b.T) - 1.0) / 2.0
    return math.acos(min(1.0, max(-1.0, c)))


def rpy_from_R(R: np.ndarray) -> np.ndarray:
    """Rotation(s) -> ZYX Euler ``[roll, pitch, yaw]`` rad, (3,) or (N, 3)."""
    ypr = Rotation.from_matrix(R).as_euler("ZYX")
    return ypr[..., ::-1]


def R_from_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """ZYX Euler angles (rad) -> ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    return Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()


def yaw_from_R(R: np.ndarray) -> float:
    """ZYX yaw (rad, in [-pi, pi]) of ``R_LB``: heading of the body x axis about L z."""
    return math.atan2(R[1, 0], R[0, 0])


def rpy_jacobian_left(R: np.ndarray) -> np.ndarray:
    """(3, 3) Jacobian ``d[roll, pitch, yaw] / dδθ_L`` for the left perturbation ``exp([δθ]x) R``.

    From ``ω_L = E [φ', θ', ψ']`` with ``E = [Rz Ry e_x, Rz e_y, e_z]``; singular at pitch ±90°.
    """
    _, pitch, yaw = rpy_from_R(R)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    E = np.array([[cy * cp, -sy, 0.0], [sy * cp, cy, 0.0], [-sp, 0.0, 1.0]])
    return np.linalg.inv(E)


def cov_rpy_from_cov_rot(R: np.ndarray, cov_rot: np.ndarray) -> np.ndarray:
    """Covariance (3, 3) rad² of ``[roll, pitch, yaw]`` from a left-perturbation covariance in L."""
    J = rpy_jacobian_left(R)
    return J @ cov_rot @ J.T


def look_at_R_LB(eye_L: np.ndarray, target_L: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """``R_LB`` of a body at ``eye_L`` whose x axis points at ``target_L`` (z up, then ``roll`` rad).

    Yaw and pitch are chosen so that body x is the unit vector from eye to target; useful to
    build synthetic scenes for a forward-looking camera (``R_CB`` mapping body x to camera z).
    """
    d = np.asarray(target_L, dtype=np.float64) - np.asarray(eye_L, dtype=np.float64)
    yaw = math.atan2(d[1], d[0])
    pitch = math.atan2(-d[2], math.hypot(d[0], d[1]))
    return R_from_rpy(roll, pitch, yaw)
