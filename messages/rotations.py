"""Quaternion <-> rotation matrix: the project's one hand-written implementation.

Quaternions are Hamilton, scalar last (``q_xyzw``), at every interface (DESIGN.md). The hot
paths (the back end's Madgwick and TDKF outputs, the front end's feedback, the wire codec) convert
a few hundred times a second, where scipy's ``Rotation`` costs ~50-100 us a call against ~2-3 us
for these closed forms on Python floats (``bench/backend.py``); scipy stays the reference in the
tests (tests/messages/test_rotations.py) and the fallback for what the closed form does not take
(stacks, matrices that are not orthonormal to rounding).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["quat_xyzw_from_R", "quat_xyzw_from_R_3x3", "R_from_quat_xyzw"]

#: Orthonormality margins of the direct conversion (:func:`quat_xyzw_from_R`): a matrix whose
#: ``R Rᵀ`` is this close to ``I`` (off-diagonal, diagonal) is orthonormal also by scipy's test
#: (``isclose(R Rᵀ, I, atol=1e-12)``, rtol 1e-5) however the Gramian is rounded, so scipy would
#: convert it as is; anything else (and a non-positive determinant, a non-finite entry) goes to
#: ``Rotation.from_matrix`` itself (its SVD orthogonalisation, its errors).
_ORTHO_OFFDIAG = 0.5e-12
_ORTHO_DIAG = 0.5e-5
#: Largest (N, 3, 3) stack converted matrix by matrix on Python floats (beyond it scipy's loop wins).
_DIRECT_MAX_N = 32


def quat_xyzw_from_R_3x3(R: np.ndarray) -> tuple[float, float, float, float] | None:
    """One (3, 3) float64 rotation -> ``xyzw`` (w >= 0) on Python floats; ``None`` if not clearly orthonormal.

    Shepperd's method with scipy's choice of pivot (largest of ``R00, R11, R22, trace``, the first
    on a tie) and scipy's operation order (normalised by division by the 4-norm), so the result is
    bit-for-bit what ``Rotation.from_matrix(R).as_quat()`` gives, then ``w < 0`` flipped.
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
    (``w == 0`` kept as it comes), computed directly (Shepperd's method) for one matrix and for
    stacks of up to :data:`_DIRECT_MAX_N`. Larger stacks go to scipy (its compiled loop is faster
    there), and so does a matrix that is not orthonormal to ~1e-12 (scipy then orthogonalises it by
    SVD) or not a proper rotation (scipy raises ``ValueError``).
    """
    a = np.asarray(R, dtype=np.float64)
    if a.shape == (3, 3):
        q = quat_xyzw_from_R_3x3(a)
        if q is not None:
            return np.array(q)
    elif a.ndim == 3 and a.shape[1:] == (3, 3) and 0 < a.shape[0] <= _DIRECT_MAX_N:
        qs = [quat_xyzw_from_R_3x3(m) for m in a]
        if None not in qs:
            return np.array(qs)
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R).as_quat()
    return q * np.where(q[..., 3:] < 0.0, -1.0, 1.0)


def R_from_quat_xyzw(q_xyzw, *, normalise: bool = True) -> np.ndarray:
    """Quaternion ``xyzw`` (4,) -> rotation matrix (3, 3), the closed form on Python floats.

    ``normalise``: scale by ``2 / |q|²`` so that any non-zero quaternion gives a rotation (a zero,
    NaN or infinite one is a ``ValueError``); ``False`` takes ``q`` as unit already (an estimator's
    own normalised state) and skips the norm.
    """
    x, y, z, w = (float(c) for c in q_xyzw)
    if normalise:
        n2 = x * x + y * y + z * z + w * w
        if not (0.0 < n2 < float("inf")):  # (also false for NaN)
            raise ValueError(f"expected a finite non-zero quaternion xyzw, got {tuple(q_xyzw)}")
        s = 2.0 / n2
    else:
        s = 2.0
    return np.array([
        [1 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)],
        [s * (x * y + w * z), 1 - s * (x * x + z * z), s * (y * z - w * x)],
        [s * (x * z - w * y), s * (y * z + w * x), 1 - s * (x * x + y * y)],
    ])
