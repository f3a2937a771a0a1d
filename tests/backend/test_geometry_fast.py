"""The TDKF's direct fast paths give the numbers of the generic code they replace, bit for bit.

``quat_xyzw_from_R`` (Shepperd's method on floats) against scipy's ``Rotation.from_matrix`` on
seeded random rotations, near-180-degree ones (where the pivot leaves the trace), near-identity
ones, exact axis flips and pivot ties; the stack and fallback paths; ``Tdkf``'s ``np.kron(A, I3)``
replacement; Madgwick's cached ``R_LB``. Tolerance: exact equality (and the brief's 1e-12 holds a
fortiori, checked explicitly too).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nvbm.messages import rotations
from nvbm.messages.rotations import quat_xyzw_from_R
from nvbm.backend.madgwick import Madgwick
from nvbm.backend.tdkf import Tdkf, _kron_I3, tdkf_matrices


def _scipy_quat(R: np.ndarray) -> np.ndarray:
    """What ``quat_xyzw_from_R`` returned before: scipy's quaternion with ``w < 0`` negated."""
    q = Rotation.from_matrix(R).as_quat()
    return q * np.where(q[..., 3:] < 0.0, -1.0, 1.0)


def _random_axes(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.normal(size=(n, 3))
    return a / np.linalg.norm(a, axis=1)[:, None]


def _matrices(seed: int = 7) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    n = 3000
    near_pi = np.pi - 10.0 ** rng.uniform(-13, -1, n)
    near_pi[:50] = np.pi
    small = 10.0 ** rng.uniform(-13, -1, (n, 1))
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1)[:, None]
    w, x, y, z = q.T  # matrices the way Madgwick.R_LB builds them (rounded like the filter's)
    madgwick = np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                         np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                         np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], 1)
    exact = np.array([np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0]),
                      [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
                      [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
                      [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]])  # last: a tie R00 = R11 = 0
    # 180 degrees about axes in the coordinate planes: two diagonal entries tie
    th = rng.uniform(0, 2 * np.pi, 200)
    planar = np.concatenate([np.stack([np.cos(th), np.sin(th), 0 * th], -1), np.stack([0 * th, np.cos(th), np.sin(th)], -1)])
    return {
        "random": Rotation.random(n, random_state=seed).as_matrix(),
        "near_180": Rotation.from_rotvec(_random_axes(rng, n) * near_pi[:, None]).as_matrix(),
        "near_identity": Rotation.from_rotvec(rng.normal(size=(n, 3)) * small).as_matrix(),
        "madgwick": madgwick,
        "exact": exact,
        "planar_180": Rotation.from_rotvec(planar * np.pi).as_matrix(),
    }


@pytest.mark.parametrize("kind", ["random", "near_180", "near_identity", "madgwick", "exact", "planar_180"])
def test_single_matrix_matches_scipy_bit_for_bit(kind):
    mats = _matrices()[kind]
    for R in mats:
        got, want = quat_xyzw_from_R(R), _scipy_quat(R)
        assert got.shape == (4,) and got.dtype == np.float64
        assert got.tobytes() == want.tobytes(), (R, got, want)
    # the brief's tolerance, stated: 1e-12 (implied by the equality above)
    got = np.array([quat_xyzw_from_R(R) for R in mats])
    np.testing.assert_allclose(got, _scipy_quat(mats), rtol=0, atol=1e-12)


def test_sign_convention_w_nonnegative_and_half_turns_as_scipy():
    mats = _matrices()["near_180"]
    q = np.array([quat_xyzw_from_R(R) for R in mats])
    assert np.all(q[:, 3] >= 0.0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, rtol=0, atol=1e-15)
    # a half turn: w == 0 (or its rounding), the vector part's sign as scipy leaves it
    R = Rotation.from_rotvec([0.0, 0.0, np.pi]).as_matrix()
    assert quat_xyzw_from_R(R).tobytes() == _scipy_quat(R).tobytes()
    for R in _matrices()["exact"][1:4]:
        q = quat_xyzw_from_R(R)
        assert q[3] == 0.0 and q.tobytes() == _scipy_quat(R).tobytes()


@pytest.mark.parametrize("n", [1, 2, 5, rotations._DIRECT_MAX_N, rotations._DIRECT_MAX_N + 1, 500])
def test_stack_matches_scipy(n):
    rng = np.random.default_rng(n)
    mats = np.concatenate([_matrices(n)["near_180"][: n // 2], Rotation.random(n - n // 2, random_state=rng).as_matrix()])
    rng.shuffle(mats)
    got, want = quat_xyzw_from_R(mats), _scipy_quat(mats)
    assert got.shape == (n, 4)
    assert got.tobytes() == want.tobytes()


def test_lists_and_integer_matrices():
    assert quat_xyzw_from_R([[1, 0, 0], [0, 1, 0], [0, 0, 1]]).tolist() == [0.0, 0.0, 0.0, 1.0]
    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert quat_xyzw_from_R(R).tobytes() == _scipy_quat(R).tobytes()


def test_non_orthonormal_matrices_go_through_scipy():
    """Beyond the margins scipy orthogonalises by SVD (or not, inside its own tolerance): same result."""
    rng = np.random.default_rng(3)
    base = Rotation.random(400, random_state=3).as_matrix()
    noisy = base + rng.normal(size=base.shape) * 10.0 ** rng.uniform(-15, -8, (400, 1, 1))
    for R in noisy:
        assert quat_xyzw_from_R(R).tobytes() == _scipy_quat(R).tobytes()
    assert quat_xyzw_from_R(noisy).tobytes() == _scipy_quat(noisy).tobytes()
    assert quat_xyzw_from_R(noisy[:4]).tobytes() == _scipy_quat(noisy[:4]).tobytes()


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_improper_and_degenerate_matrices_raise_as_scipy():
    for R in (np.diag([1.0, 1.0, -1.0]), np.zeros((3, 3))):
        with pytest.raises(ValueError):
            quat_xyzw_from_R(R)
        with pytest.raises(ValueError):
            quat_xyzw_from_R(np.stack([np.eye(3), R]))
    R = np.full((3, 3), np.nan)
    with pytest.raises(Exception):
        _scipy_quat(R)
    with pytest.raises(Exception):
        quat_xyzw_from_R(R)


def test_kron_I3_is_np_kron_bit_for_bit():
    rng = np.random.default_rng(11)
    I3 = np.eye(3)
    for _ in range(300):
        A = rng.normal(size=(3, 3))
        A[rng.random((3, 3)) < 0.3] = 0.0
        A[rng.random((3, 3)) < 0.2] *= -1.0  # signed zeros too
        got, want = _kron_I3(A), np.kron(A, I3)
        assert got.shape == (9, 9) and got.flags.c_contiguous
        assert got.tobytes() == want.tobytes()
    for dt in (0.005, 0.0049999999999, 1e-4, 0.1):
        F1, _B1, Q1 = tdkf_matrices(dt, 0.05, 0.02)
        assert _kron_I3(F1).tobytes() == np.kron(F1, I3).tobytes()
        assert _kron_I3(Q1).tobytes() == np.kron(Q1, I3).tobytes()


def test_tdkf_predict_as_with_np_kron():
    """A few predictions against the same filter written with np.kron (the code before)."""
    rng = np.random.default_rng(5)
    f = Tdkf(accel_noise_density=0.05, accel_bias_random_walk=0.02)
    x, P = f.x, f.P
    for _ in range(50):
        dt, a = 0.005 + rng.normal() * 1e-7, rng.normal(size=3)
        f.predict(dt, a)
        F1, B1, Q1 = tdkf_matrices(dt, 0.05, 0.02)
        F, Q = np.kron(F1, np.eye(3)), np.kron(Q1, np.eye(3))
        ua = a - x[6:]
        x = np.concatenate([x[:3] + dt * x[3:6] + B1[0] * ua, x[3:6] + B1[1] * ua, x[6:]])
        P = F @ P @ F.T + Q
        assert f.x.tobytes() == x.tobytes() and f.P.tobytes() == P.tobytes()


def test_madgwick_R_LB_cache_follows_the_orientation():
    rng = np.random.default_rng(2)
    m = Madgwick(beta=0.01, yaw_gain=0.05)

    def built(mw):
        w, x, y, z = mw._q
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                         [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                         [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])

    assert m.R_LB.tobytes() == built(m).tobytes()
    m.reset(Rotation.random(random_state=1).as_quat())
    for k in range(40):
        a = m.R_LB
        a[0, 0] = 99.0  # a caller's array is its own
        assert m.R_LB.tobytes() == built(m).tobytes()
        m.predict(0.005, rng.normal(size=3) * 0.3, np.array([0.0, 0.0, 9.81]) + rng.normal(size=3) * 0.1)
        assert m.R_LB.tobytes() == built(m).tobytes()
        if k % 5 == 0:
            m.update_yaw(float(rng.uniform(-3, 3)))
        if k % 7 == 0:
            m.update_orientation(Rotation.random(random_state=k).as_matrix(), 0.1, 0.002)
        assert m.R_LB.tobytes() == built(m).tobytes()
    assert m.R_LB is not m.R_LB
