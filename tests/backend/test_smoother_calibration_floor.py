"""The batch form's calibration against correlated centroid errors, and the survey's floor
(backend/smoother/calibration.py: MAP_TWO_STAGE, align_points, map_shape_error).

The front end's centroid errors are correlated over ~0.5 s; a persistent map fed 100 keyframes/s
of them as white noise learns their biases as its shape. The synthetic flights here
(tests/backend/test_smoother.py's generator, the recovery flight of
test_smoother_calibration_batch.py) get an AR(1) centroid error of 0.3 px with a 0.5 s time
constant per LED and axis on top of the generator's white noise.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nvbm.backend.smoother import batch
from nvbm.backend.smoother.calibration import align_points, map_shape_error

import test_smoother_calibration_batch as tcb  # noqa: E402 (tests/backend is on sys.path)


def correlated(flight, seed, sigma_px=0.3, tau_s=0.5):
    """``flight`` with an AR(1) centroid error (``sigma_px``, time constant ``tau_s``) per LED and axis."""
    rng = np.random.default_rng(seed)
    a = math.exp(-float(np.median(np.diff(flight.nv_t))) / tau_s)
    n = np.zeros(flight.nv_uv.shape)
    n[0] = rng.normal(0.0, sigma_px, n[0].shape)
    for k in range(1, n.shape[0]):
        n[k] = a * n[k - 1] + math.sqrt(1.0 - a * a) * rng.normal(0.0, sigma_px, n[0].shape)
    return replace(flight, nv_uv=flight.nv_uv + n)


@pytest.fixture(scope="module")
def base_flight():
    return tcb.make_flight(tcb.DURATION_S, seed=3, swing=4.0)


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_align_points_recovers_a_similarity(seed):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(7, 3))
    R = Rotation.from_rotvec(rng.normal(size=3) * 0.3).as_matrix()
    t, s = rng.normal(size=3), 1.0 + 0.01 * rng.normal()
    q = s * p @ R.T + t
    s1, R1, t1 = align_points(p, q, scale=True, yaw_only=False)
    assert abs(s1 - s) < 1e-12 and np.allclose(R1, R, atol=1e-12) and np.allclose(t1, t, atol=1e-12)
    s2, R2, _ = align_points(p, q, scale=False, yaw_only=False)
    assert s2 == 1.0 and np.allclose(R2, R, atol=1e-3)  # rigid: the rotation still found
    assert map_shape_error(q, p) < 1e-12  # a similarity is no shape error


def test_align_points_yaw_only_keeps_gravity():
    """Yaw-only: a rotation about z (roll and pitch come from the IMU), the best yaw of a tilted copy."""
    rng = np.random.default_rng(4)
    p = rng.normal(size=(7, 3))
    Rz = Rotation.from_euler("z", 0.2).as_matrix()
    q = p @ Rz.T + [0.1, -0.2, 0.3]
    s, R, t = align_points(p, q, scale=False, yaw_only=True)
    assert np.allclose(R, Rz, atol=1e-12) and np.allclose(t, [0.1, -0.2, 0.3], atol=1e-12)
    tilted = p @ Rotation.from_euler("x", 0.05).as_matrix().T @ Rz.T
    _, R2, _ = align_points(p, tilted, scale=False, yaw_only=True)
    assert np.allclose(R2[2], [0.0, 0.0, 1.0]) and abs(Rotation.from_matrix(R2).as_euler("zyx")[0] - 0.2) < 0.01


def test_map_shape_error_is_the_residual_after_a_similarity():
    rng = np.random.default_rng(5)
    p = rng.normal(size=(7, 3))
    e = np.zeros((7, 3))
    e[0, 0] = 0.01  # one LED 10 mm off: not a similarity, most of it stays
    q = 2.0 * (p + e) @ Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix().T + 5.0
    err = map_shape_error(q, p)
    assert 0.5 * 0.01 / math.sqrt(21) < err < 0.01 / math.sqrt(21)


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_exact_survey_declared_is_not_made_worse(base_flight, seed, monkeypatch):
    """An exact rig with the [uncertainty] table, correlated centroid errors: the two-stage batch
    is within issue 16's 5 % of the fixed rig; the one-graph form (a persistent map weighed as if
    the errors were white) is worse (its map learns the errors)."""
    f = correlated(base_flight, seed)
    fixed, _ = tcb.run(f, f.rig)
    declared = replace(f.rig, uncertainty=tcb.DECLARED)
    two, _ = tcb.run(f, declared)
    monkeypatch.setattr(batch, "MAP_TWO_STAGE", False)
    one, _ = tcb.run(f, declared)
    e_fixed, e_two, e_one = (tcb.errors(f, e)[0].mean() for e in (fixed, two, one))
    assert e_two <= 1.05 * e_fixed, (e_fixed, e_two)
    assert e_one > 1.05 * e_two, (e_two, e_one)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_map_shape_is_learned_under_correlated_errors(base_flight, seed):
    """A survey 2 mm per axis off (declared 3 mm), correlated centroid errors: the two-stage
    batch's map has a better shape (after the best similarity: its gauge stays the survey's)
    than the survey."""
    f = correlated(base_flight, seed)
    rng = np.random.default_rng(50 + seed)
    lms = tuple(replace(lm, position=np.asarray(lm.position) + rng.normal(0.0, 0.002, 3), position_sigma_m=0.003)
                for lm in f.rig.landmarks)
    rig = replace(f.rig, landmarks=lms, uncertainty=tcb.DECLARED)
    _, sm = tcb.run(f, rig)
    order = np.argsort(f.rig.landmark_ids)
    truth = f.rig.landmark_positions[order]
    survey = map_shape_error(rig.landmark_positions[order], truth)
    learned = map_shape_error(sm.calibration().landmark_positions, truth)
    assert learned < 0.9 * survey, (survey, learned)
    assert sm.stats["calibration_keyframes"] < sm.stats["keyframes"]  # the calibration solve's stride
