"""PnP (paper §IV-B): pose recovery, lever arm, covariance consistency, flip rejection."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from nvbm.backend.geometry import R_from_rpy, look_at_R_LB, rotation_angle, so3_log
from nvbm.backend.pnp import PnpResult, PnpSolver
from nvbm.messages.rig import Camera, CameraImu, ImuNoise, Landmark, Rig

R_CB = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
T_CB = np.array([0.05, -0.03, 0.10])  # a lever arm, metres
# Paper-like constellation: 7 LEDs ~1 m apart on a 3 x 3 x 3 m rover, not coplanar.
LEDS_L = np.array(
    [[-1.0, -1.0, 0.5], [0.0, -1.0, 1.0], [1.0, -1.0, 0.5], [-1.0, 0.0, 1.5], [1.0, 0.0, 1.0], [0.0, 1.0, 0.5], [0.0, 0.0, 2.0]]
)
CENTRE_L = np.array([0.0, 0.0, 1.0])


def make_rig(positions: np.ndarray, sigma_m: float = 1e-3, t_CB: np.ndarray = T_CB) -> Rig:
    return Rig(
        camera=Camera(640, 480, 772.5, 772.5, 320.0, 240.0),
        camera_imu=CameraImu(R_CB, np.asarray(t_CB, dtype=np.float64)),
        imu=ImuNoise(200.0, 1.2e-4, 5.9e-4, 1e-5, 1e-4),
        landmarks=tuple(
            Landmark(10 + i, 200.0 + 50.0 * i, np.asarray(p, dtype=np.float64), sigma_m) for i, p in enumerate(positions)
        ),
    )


def random_view(rng, rng_m=(4.0, 8.0), el_deg=(10.0, 35.0), target=CENTRE_L, roll_sigma=0.1):
    """Body pose T_LB whose forward camera looks at ``target`` from a random direction."""
    el = math.radians(rng.uniform(*el_deg))
    az = rng.uniform(-math.pi, math.pi)
    d = rng.uniform(*rng_m)
    eye = target + d * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    R_LB = look_at_R_LB(eye, target, roll=rng.normal(0.0, roll_sigma))
    # ``eye`` is the camera centre; the body origin sits at -R_CB^T t_CB from it, in B.
    t_LB = eye + R_LB @ (R_CB.T @ T_CB)
    return R_LB, t_LB


def visible_view(rng, solver, ids, **kw):
    for _ in range(100):
        R_LB, t_LB = random_view(rng, **kw)
        uv = solver.project(ids, R_LB, t_LB)
        if np.all((uv > 5.0) & (uv < np.array([635.0, 475.0]))):
            return R_LB, t_LB, uv
    raise RuntimeError("no view with every landmark in the image")


@pytest.mark.parametrize("method", ["sqpnp", "epnp_lm"])
def test_noise_free_recovers_body_pose_with_lever_arm(method):
    rig = make_rig(LEDS_L)
    solver = PnpSolver(rig, method=method)
    ids = rig.landmark_ids
    rng = np.random.default_rng(1)
    for _ in range(30):
        R_LB, t_LB, uv = visible_view(rng, solver, ids)
        res = solver.solve(ids, uv)
        assert res is not None and res.method == method and res.n_points == 7
        # ground truth tolerance: 1 µm / 1 µrad (noise-free; "within mm" with margin)
        assert np.linalg.norm(res.t_LB - t_LB) < 1e-6
        assert rotation_angle(res.R_LB, R_LB) < 1e-6
        assert res.rms_reproj_px < 1e-4
        # OpenCV's extrinsic is returned too and is consistent with T_LB and the rig
        assert np.allclose(res.R_CL, R_CB @ R_LB.T, atol=1e-8)
        assert np.allclose(res.t_CL, T_CB - res.R_CL @ t_LB, atol=1e-6)
        assert abs(res.yaw_rad - math.atan2(R_LB[1, 0], R_LB[0, 0])) < 1e-6


def test_lever_arm_is_not_dropped():
    """The same pixels with a different t_CB give a body position shifted by R_LB Δ(R_CB^T t_CB)."""
    rig_a, rig_b = make_rig(LEDS_L), make_rig(LEDS_L, t_CB=np.zeros(3))
    sa, sb = PnpSolver(rig_a), PnpSolver(rig_b)
    rng = np.random.default_rng(2)
    R_LB, t_LB, uv = visible_view(rng, sa, rig_a.landmark_ids)
    ra, rb = sa.solve(rig_a.landmark_ids, uv), sb.solve(rig_b.landmark_ids, uv)
    # with t_CB = 0 the "body" is the camera centre
    cam_centre = t_LB - R_LB @ (R_CB.T @ T_CB)
    assert np.linalg.norm(rb.t_LB - cam_centre) < 1e-6
    assert np.linalg.norm(ra.t_LB - t_LB) < 1e-6
    assert np.linalg.norm(ra.t_LB - rb.t_LB) == pytest.approx(np.linalg.norm(T_CB), abs=1e-6)


@pytest.mark.parametrize("use_landmark_sigma", [False, True])
def test_covariance_is_consistent_with_monte_carlo(use_landmark_sigma):
    """NEES of the 6-dof pose and of the position under 0.3 px pixel noise (and landmark noise)."""
    sigma_px, sigma_lm = 0.3, 2e-3
    rig = make_rig(LEDS_L, sigma_m=sigma_lm)
    solver = PnpSolver(rig, sigma_px=sigma_px, use_landmark_sigma=use_landmark_sigma)
    ids = rig.landmark_ids
    rng = np.random.default_rng(3)
    M = 800
    nees6, nees3, errs = [], [], []
    for k in range(M):
        if k % 100 == 0:  # eight geometries (4-8 m), 100 noise draws each
            R_LB, t_LB, _ = visible_view(rng, solver, ids)
        if use_landmark_sigma:
            # the map is wrong by sigma_lm: pixels come from perturbed landmarks
            moved = PnpSolver(make_rig(LEDS_L + rng.normal(0.0, sigma_lm, LEDS_L.shape)), sigma_px=sigma_px)
            uv = moved.project(ids, R_LB, t_LB)
        else:
            uv = solver.project(ids, R_LB, t_LB)
        uv = uv + rng.normal(0.0, sigma_px, uv.shape)
        res = solver.solve(ids, uv)
        assert res is not None
        e = np.concatenate([so3_log(res.R_LB @ R_LB.T), res.t_LB - t_LB])  # left perturbation in L
        nees6.append(e @ np.linalg.solve(res.cov_pose, e))
        nees3.append(e[3:] @ np.linalg.solve(res.cov_t_LB, e[3:]))
        errs.append(np.linalg.norm(e[3:]))
        assert np.allclose(res.cov_pose[3:, 3:], res.cov_t_LB) and np.allclose(res.cov_pose[:3, :3], res.cov_rot)
    # mean NEES of M draws: M * mean ~ chi2(M * dof); bounds at ±3.3 sigma (two-sided 99.9 %)
    for nees, dof in ((nees6, 6), (nees3, 3)):
        half = 3.3 * math.sqrt(2.0 * dof / M)
        assert dof - half < np.mean(nees) < dof + half, (dof, np.mean(nees))
    # the estimate itself is good: RMS position error well under 5 cm at 4-8 m
    assert math.sqrt(np.mean(np.square(errs))) < 0.05


def test_covariance_is_not_isotropic_at_range():
    """At 8 m tilt and sideways position trade off (DESIGN.md): lateral is worse than depth."""
    rig = make_rig(LEDS_L)
    solver = PnpSolver(rig, sigma_px=0.3)
    R_LB, t_LB, uv = visible_view(np.random.default_rng(4), solver, rig.landmark_ids, rng_m=(7.5, 8.0))
    res = solver.solve(rig.landmark_ids, uv)
    w, V = np.linalg.eigh(res.cov_t_LB)
    line_of_sight = (CENTRE_L - t_LB) / np.linalg.norm(CENTRE_L - t_LB)
    assert abs(V[:, 0] @ line_of_sight) > 0.9  # depth is the best-known direction here
    assert w[-1] > 1.4 * w[0]
    corr = res.cov_pose / np.sqrt(np.outer(np.diag(res.cov_pose), np.diag(res.cov_pose)))
    assert np.abs(corr[:3, 3:]).max() > 0.8  # rotation-position coupling is carried
    rpy = res.cov_rpy
    assert rpy.shape == (3, 3) and res.yaw_var_rad2 == rpy[2, 2] > 0


def _flip_scene(seed=3):
    """Four near-planar LEDs (0.7 m square, ±1 cm) seen from 6-8 m: flip-prone."""
    rng = np.random.default_rng(seed)
    P = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]]) * 0.35
    P[:, 2] = 1.0 + rng.normal(0.0, 0.01, 4)
    return rng, make_rig(P)


def test_flip_ambiguity_rejected_with_prior():
    rng, rig = _flip_scene()
    ids = rig.landmark_ids
    plain = PnpSolver(rig, reject_ambiguous=False)
    safe = PnpSolver(rig)
    flipped = {"plain": 0, "safe": 0, "prior": 0, "flagged": 0}
    flip_deg = 15.0  # flips here are 18-66 deg off; noise alone stays under 12 deg
    n = 200
    for _ in range(n):
        R_LB, t_LB = random_view(rng, rng_m=(6.0, 8.0), el_deg=(55.0, 80.0), target=np.array([0.0, 0.0, 1.0]))
        uv = plain.project(ids, R_LB, t_LB) + rng.normal(0.0, 0.5, (4, 2))
        prior = (R_from_rpy(*rng.normal(0.0, math.radians(1.5), 3)) @ R_LB, t_LB + rng.normal(0.0, 0.05, 3))
        for key, res in (("plain", plain.solve(ids, uv)), ("safe", safe.solve(ids, uv)), ("prior", safe.solve(ids, uv, prior))):
            if res is not None and rotation_angle(res.R_LB, R_LB) > math.radians(flip_deg):
                flipped[key] += 1
                flipped["flagged"] += key == "plain" and res.ambiguous
    assert flipped["plain"] >= 5  # the scene does flip (11 of 200 with this seed)
    assert flipped["flagged"] >= flipped["plain"] - 1  # and the ambiguity is seen
    assert flipped["safe"] == 0  # ambiguous frames without a prior are refused
    assert flipped["prior"] == 0  # the prior picks the right branch


def test_prior_selects_the_branch():
    """On one ambiguous frame the returned branch follows the prior, and a far prior gives None."""
    rng, rig = _flip_scene()
    ids = rig.landmark_ids
    plain = PnpSolver(rig, reject_ambiguous=False)
    for _ in range(500):
        R_LB, t_LB = random_view(rng, rng_m=(6.0, 8.0), el_deg=(55.0, 80.0), target=np.array([0.0, 0.0, 1.0]))
        uv = plain.project(ids, R_LB, t_LB) + rng.normal(0.0, 0.5, (4, 2))
        res = plain.solve(ids, uv)
        if res is not None and rotation_angle(res.R_LB, R_LB) > math.radians(20.0):
            break
    else:
        pytest.fail("no flipped frame found")
    assert res.ambiguous
    assert PnpSolver(rig).solve(ids, uv) is None
    good = plain.solve(ids, uv, prior=(R_LB, t_LB))
    assert rotation_angle(good.R_LB, R_LB) < math.radians(5.0)
    assert np.linalg.norm(good.t_LB - t_LB) < 0.7
    # the flipped pose as prior keeps the flipped branch (the prior decides, not luck)
    again = plain.solve(ids, uv, prior=res)
    assert rotation_angle(again.R_LB, res.R_LB) < math.radians(1.0)
    # a prior far from every candidate: nothing consistent
    far = (R_from_rpy(0.0, 0.0, math.pi / 2) @ R_LB, t_LB + np.array([3.0, 0.0, 0.0]))
    assert plain.solve(ids, uv, prior=far) is None


def test_too_few_points_returns_none():
    rig = make_rig(LEDS_L)
    solver = PnpSolver(rig)
    R_LB, t_LB, uv = visible_view(np.random.default_rng(5), solver, rig.landmark_ids)
    ids = rig.landmark_ids
    assert solver.solve(ids[:3], uv[:3]) is None
    assert solver.solve(ids[:0], uv[:0]) is None
    assert solver.solve(ids[:4], uv[:4]) is not None
    assert PnpSolver(rig, min_points=6).solve(ids[:5], uv[:5]) is None


def test_nonsense_is_rejected():
    rig = make_rig(LEDS_L)
    solver = PnpSolver(rig, max_reproj_px=3.0)
    rng = np.random.default_rng(6)
    R_LB, t_LB, uv = visible_view(rng, solver, rig.landmark_ids)
    ids = rig.landmark_ids
    # wrong correspondences: no pose explains them within 3 px
    assert solver.solve(ids, uv[[1, 0, 3, 2, 5, 4, 6]]) is None
    # a candidate pose with the landmarks behind the camera is never kept, even if it
    # reprojected well (pixels alone cannot show it: check the candidate evaluation directly)
    obj = np.ascontiguousarray(LEDS_L)
    R_CL, t_CL = solver.camera_from_body(R_LB, t_LB)
    R_back = np.diag([-1.0, 1.0, -1.0]) @ R_CL  # turned 180 deg about the camera y axis
    t_back = -(obj.mean(axis=0) @ R_back.T) + np.array([0.0, 0.0, -6.0])
    rv_back = cv2.Rodrigues(R_back)[0]
    assert np.all((obj @ R_back.T + t_back)[:, 2] < 0)
    assert solver._evaluate(obj, uv, rv_back, t_back.reshape(3, 1), "test") is None
    assert solver._evaluate(obj, uv, cv2.Rodrigues(R_CL)[0], t_CL.reshape(3, 1), "test") is not None
    # gross outliers in two points
    bad = uv.copy()
    bad[:2] += 40.0
    assert solver.solve(ids, bad) is None


def test_input_checks_and_dtypes():
    rig = make_rig(LEDS_L)
    solver = PnpSolver(rig)
    R_LB, t_LB, uv = visible_view(np.random.default_rng(7), solver, rig.landmark_ids)
    ids = rig.landmark_ids
    # integer pixels are accepted (converted to float64 for OpenCV); rounding costs < 0.5 px
    res = solver.solve(ids.astype(np.int32), np.round(uv).astype(np.int64))
    assert res is not None and res.rms_reproj_px < 0.6
    # order of the points does not matter
    perm = np.random.default_rng(8).permutation(7)
    assert np.linalg.norm(solver.solve(ids[perm], uv[perm]).t_LB - t_LB) < 1e-6
    with pytest.raises(ValueError, match="not in the rig"):
        solver.solve(np.array([10, 11, 12, 13, 99]), uv[:5])
    with pytest.raises(ValueError, match="repeated"):
        solver.solve(np.array([10, 11, 12, 12]), uv[:4])
    with pytest.raises(ValueError, match="NaN"):
        solver.solve(ids, np.where(np.arange(7)[:, None] == 2, np.nan, uv))
    with pytest.raises(ValueError, match="uv_undistorted"):
        solver.solve(ids, uv[:, :1])
    with pytest.raises(ValueError, match="ids"):
        solver.solve(ids.astype(float), uv)
    with pytest.raises(ValueError, match="method"):
        PnpSolver(rig, method="p3p")
    with pytest.raises(ValueError, match="min_points"):
        PnpSolver(rig, min_points=3)
    with pytest.raises(ValueError, match="prior"):
        solver.solve(ids, uv, prior=np.eye(3))
    assert isinstance(res, PnpResult) and res.q_xyzw.shape == (4,)
