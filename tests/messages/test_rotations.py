"""The project's one quaternion <-> matrix implementation against scipy (the reference)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nvbm.messages.rotations import R_from_quat_xyzw, quat_xyzw_from_R


def _random_quats(n: int, seed: int) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_matrix_from_quaternion_matches_scipy_to_rounding():
    rng = np.random.default_rng(1)
    for q in _random_quats(2000, 0):
        scale = rng.uniform(0.01, 100.0)  # any non-zero norm: normalised here
        assert np.max(np.abs(R_from_quat_xyzw(q * scale) - Rotation.from_quat(q).as_matrix())) < 4e-15


def test_unit_quaternion_path_skips_the_norm_and_agrees():
    for q in _random_quats(500, 2):
        np.testing.assert_allclose(R_from_quat_xyzw(q, normalise=False), R_from_quat_xyzw(q), atol=2e-15)


@pytest.mark.parametrize("bad", [(0.0, 0.0, 0.0, 0.0), (np.nan, 0.0, 0.0, 1.0), (np.inf, 0.0, 0.0, 1.0)])
def test_zero_or_non_finite_quaternion_is_a_value_error(bad):
    with pytest.raises(ValueError, match="finite non-zero quaternion"):
        R_from_quat_xyzw(bad)


def test_round_trip_quaternion_matrix_quaternion():
    for q in _random_quats(1000, 3):
        back = quat_xyzw_from_R(R_from_quat_xyzw(q))
        want = q if q[3] >= 0 else -q  # the w >= 0 hemisphere
        np.testing.assert_allclose(back, want, atol=1e-14)


def test_quaternion_from_matrix_is_scipys_bit_for_bit():
    mats = Rotation.from_quat(_random_quats(300, 4)).as_matrix()
    for R in mats:
        want = Rotation.from_matrix(R).as_quat()
        want = -want if want[3] < 0 else want
        assert quat_xyzw_from_R(R).tobytes() == want.tobytes()
