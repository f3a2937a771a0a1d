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


#: Orthonormality margins of the direct conversion (:func:`quat_xyzw_from_R`): a matrix whose
#: ``R Rᵀ`` is this close to ``I`` (off-diagonal, diagonal) is orthonormal also by scipy's test
#: (``isclose(R Rᵀ, I, atol=1e-12)``, rtol 1e-5) however the Gramian is rounded, so scipy would
#: convert it as is; anything else (and a non-positive determinant, a non-finite entry) goes to
#: ``Rotation.from_matrix`` itself (its SVD orthogonalisation, its errors).
_ORTHO_OFFDIAG = 0.5e-12
_ORTHO_DIAG = 0.5e-5
#: Largest (N, 3, 3) stack converted matrix by matrix on Python floats (beyond it scipy's loop wins).
_DIRECT_MAX_N = 32


def _quat_xyzw_from_R_3x3(R: np.ndarray) -> tuple[float, float, float, float] | None:
    """One (3, 3) float64 rotation -> ``xyzw`` (w >= 0) on Python floats; ``None`` if not clearly orthonormal.

    Shepperd's method with scipy's choice of pivot (largest of ``R00, R11, R22, trace``, the first
    on a tie) and scipy's operation order (normalised by division by the 4-norm), so the result is
    bit-for-bit what ``Rotation.from_matrix(R).as_quat()`` gives, then ``w < 0`` flipped (~100x faster).
    """
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    g01 = r00 * r10 + r01 * r11 + r02 * r12
    g02 = r00 * r20 + r01 * r21 + r02 * r22
    g12 = r10 * r20 + r11 * r21 + r12 * r22
    g00 = r00 * r00 + r01 * r01 + r02 * r02
    g11 = r10 * r10 + r11 * r11 + r12 * r12
    g22 = r20 * r20 + r21 * r21 + r22 * r22
    det = r00 * (r11 * r22 - r12 * r21) - r01 * (r10 * r22 - r12 * r20) + r02 * (r10 * r21 - r11 * r20)
    od, dg = _ORTHO_OFFDIAG, _ORTHO_DIAG
    # written so that a NaN fails every test
    if not (abs(g01) <= od and abs(g02) <= od and abs(g12) <= od and abs(g00 - 1.0) <= dg
            and abs(g11 - 1.0) <= dg and abs(g22 - 1.0) <= dg and det > 0.5):
        return None
    tr = r00 + r11 + r22
    choice, vmax = 0, r00
    if r11 > vmax:
        choice, vmax = 1, r11
    if r22 > vmax:
        choice, vmax = 2, r22
    if tr > vmax:
        choice = 3
    if choice == 0:
        x, y, z, w = 1.0 - tr + 2.0 * r00, r10 + r01, r20 + r02, r21 - r12
    elif choice == 1:
        x, y, z, w = r01 + r10, 1.0 - tr + 2.0 * r11, r21 + r12, r02 - r20
    elif choice == 2:
        x, y, z, w = r02 + r20, r12 + r21, 1.0 - tr + 2.0 * r22, r10 - r01
    else:
        x, y, z, w = r21 - r12, r02 - r20, r10 - r01, 1.0 + tr
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    if w < 0.0:
        return -x, -y, -z, -w
    return x, y, z, w


def quat_xyzw_from_R(R: np.ndarray) -> np.ndarray:
    """(3, 3) or (N, 3, 3) rotation -> unit quaternion(s) ``xyzw`` with ``w >= 0``.

    The same numbers, bit for bit, as ``Rotation.from_matrix(R).as_quat()`` with ``w < 0`` negated
    (``w == 0`` kept as it comes; tests/backend/test_geometry_fast.py checks it against the installed
    scipy), computed directly (Shepperd's method) for one matrix and for
    stacks of up to :data:`_DIRECT_MAX_N`: ~2.5 us a matrix where scipy's call costs ~100 us. Larger
    stacks go to scipy (its compiled loop is faster there than numpy's element-wise version, measured),
    and so does a matrix that is not orthonormal to ~1e-12 (scipy then orthogonalises it by SVD) or
    not a proper rotation (scipy raises).
    """
    a = np.asarray(R, dtype=np.float64)
    if a.shape == (3, 3):
        q = _quat_xyzw_from_R_3x3(a)
        if q is not None:
            return np.array(q)
    elif a.ndim == 3 and a.shape[1:] == (3, 3) and 0 < a.shape[0] <= _DIRECT_MAX_N:
        qs = [_quat_xyzw_from_R_3x3(m) for m in a]
        if None not in qs:
            return np.array(qs)
    q = Rotation.from_matrix(R).as_quat()
    return q * np.where(q[..., 3:] < 0.0, -1.0, 1.0)


def R_from_quat_xyzw(q_xyzw: np.ndarray) -> np.ndarray:
    """Quaternion(s) ``xyzw`` (4,) or (N, 4), normalised here -> rotation matrix (3, 3) / (N, 3, 3)."""
    return Rotation.from_quat(q_xyzw).as_matrix()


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
