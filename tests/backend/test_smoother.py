"""GTSAM smoother (DESIGN block 8) against a synthetic flight with exact ground truth.

The generator below flies a smooth (sum-of-sines) trajectory 5.3-7.7 m in front of the paper's
7 non-coplanar LEDs (~1 m apart on a 3x3x3 m rover), camera along body +x with a lever arm, and
produces the exact IMU (specific force and rate in B from the analytic derivatives) plus white
noise and a constant bias, and NVBMs at 100 Hz: the true pinhole projections + 0.3 px noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nvbm.backend.smoother import BatchSmoother, FixedLagSmoother, SmootherConfig, SmootherEstimate
from nvbm.messages.rig import Camera, CameraImu, ImuNoise, Landmark, Rig

LED_POSITIONS = np.array(
    [[0.0, 0.0, 0.5], [0.0, 1.0, 1.0], [1.0, -1.0, 1.5], [-1.0, 0.5, 2.0],
     [0.5, 1.2, 2.5], [-0.8, -1.2, 0.8], [1.2, 0.3, 2.2]]
)
R_CB = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
T_CB = np.array([0.04, -0.06, 0.08])  # lever arm, metres
BIAS_ACC = np.array([0.04, -0.03, 0.05])  # m/s^2
BIAS_GYRO = np.array([0.003, -0.002, 0.0025])  # rad/s
IMU_OFFSET_S = 0.0032  # IMU samples are not aligned with the 10 ms NVBM windows


def make_rig(landmark_sigma_m=1e-3, world_yaw=0.0) -> Rig:
    leds = LED_POSITIONS @ Rotation.from_euler("z", world_yaw).as_matrix().T
    lms = tuple(Landmark(i + 1, 200.0 + 50.0 * i, p.copy(), landmark_sigma_m) for i, p in enumerate(leds))
    return Rig(
        camera=Camera(640, 480, 772.5, 772.5, 320.0, 240.0),
        camera_imu=CameraImu(R_CB, T_CB, 0.0),
        imu=ImuNoise(200.0, 1.2e-4, 5.9e-4, 1.0e-5, 1.0e-4, 9.81),
        landmarks=lms,
    )


# -- trajectory: p(t) = c + sum A sin(w t + phi); ZYX Euler angles likewise -----------------------
_POS = (np.array([-6.2, 0.0, 1.5]), np.array([[0.3, 0.9, 0.3], [0.2, 0.7, 1.9]]),
        np.array([[0.3, 0.5, 0.2], [0.4, 1.3, 0.4]]), np.array([[0.15, 0.3, 1.1], [0.05, 0.9, 2.2]]))
_ANG = (np.array([0.0, 0.0, -0.04]), np.array([[0.04, 0.7, 0.3], [0.02, 1.9, 1.0]]),
        np.array([[0.03, 0.8, 1.2], [0.015, 2.3, 0.1]]), np.array([[0.06, 0.5, 2.0], [0.02, 1.7, 0.5]]))


def _sines(t, spec):
    """Value, 1st and 2nd derivative of ``c + sum A sin(w t + phi)`` for 3 channels, (N, 3) each."""
    c, *chans = spec
    t = np.asarray(t, dtype=np.float64)[:, None]
    x, dx, ddx = np.zeros((t.shape[0], 3)) + c, np.zeros((t.shape[0], 3)), np.zeros((t.shape[0], 3))
    for ax, terms in enumerate(chans):
        for A, w, ph in terms:
            s, co = np.sin(w * t[:, 0] + ph), np.cos(w * t[:, 0] + ph)
            x[:, ax] += A * s
            dx[:, ax] += A * w * co
            ddx[:, ax] -= A * w * w * s
    return x, dx, ddx


def truth(t, world_yaw=0.0):
    """Ground truth at times t (N,): R_LB (N,3,3), p_LB, v_L, a_L (N,3), omega_B (N,3).

    ``world_yaw`` (rad) turns the whole scene (rover and flight) about L z.
    """
    p, v, a = _sines(t, _POS)
    e, de, _ = _sines(t, _ANG)  # roll, pitch, yaw
    phi, th, psi = e[:, 0], e[:, 1], e[:, 2]
    R = Rotation.from_euler("ZYX", np.column_stack([psi + world_yaw, th, phi])).as_matrix()
    dphi, dth, dpsi = de[:, 0], de[:, 1], de[:, 2]
    w_B = np.column_stack([
        dphi - dpsi * np.sin(th),
        dth * np.cos(phi) + dpsi * np.sin(phi) * np.cos(th),
        -dth * np.sin(phi) + dpsi * np.cos(phi) * np.cos(th),
    ])
    Rw = Rotation.from_euler("z", world_yaw).as_matrix()
    return R, p @ Rw.T, v @ Rw.T, a @ Rw.T, w_B


@dataclass
class Flight:
    rig: Rig
    imu_t: np.ndarray  # (M,)
    acc: np.ndarray  # (M, 3)
    gyro: np.ndarray  # (M, 3)
    nv_t: np.ndarray  # (K,)
    nv_uv: np.ndarray  # (K, 7, 2), NaN where not visible
    R: np.ndarray  # truth at nv_t
    p: np.ndarray
    v: np.ndarray

    def nvbm(self, k):
        ok = np.all(np.isfinite(self.nv_uv[k]), axis=1)
        return self.rig.landmark_ids[ok], self.nv_uv[k][ok]

    def feed(self, sm, hide=None, modify=None, n=None, after=None):
        """Interleave IMU and NVBMs (the first ``n``) in time order into ``sm``; returns the keyframe estimates.

        hide(t) -> bool mask (7,) of landmarks to drop; modify(k, ids, uv) -> (ids, uv); after() is
        called after each NVBM.
        """
        out = []
        i = 0
        M = self.imu_t.size
        for k, t in enumerate(self.nv_t[:n]):
            while i < M and self.imu_t[i] <= t:
                sm.add_imu(self.imu_t[i], self.acc[i], self.gyro[i])
                i += 1
            ids, uv = self.nvbm(k)
            if hide is not None:
                keep = ~hide(t)[ids - 1]
                ids, uv = ids[keep], uv[keep]
            if modify is not None:
                ids, uv = modify(k, ids, uv)
            est = sm.add_nvbm(t, ids, uv)
            out.append(est)
            if after is not None:
                after()
        return out


def make_flight(duration_s=6.0, seed=0, px_sigma=0.3, bias=True, landmark_sigma_m=1e-3, world_yaw=0.0) -> Flight:
    rng = np.random.default_rng(seed)
    rig = make_rig(landmark_sigma_m, world_yaw)
    leds = rig.landmark_positions
    imu_t = IMU_OFFSET_S + np.arange(int(duration_s * 200.0) + 1) / 200.0
    R, p, v, a, w_B = truth(imu_t, world_yaw)
    g = np.array([0.0, 0.0, -9.81])
    f_B = np.einsum("nji,nj->ni", R, a - g)  # specific force R^T (a - g)
    sd_a = rig.imu.accel_noise_density * math.sqrt(rig.imu.rate_hz)
    sd_w = rig.imu.gyro_noise_density * math.sqrt(rig.imu.rate_hz)
    acc = f_B + (BIAS_ACC if bias else 0.0) + rng.normal(0.0, sd_a, f_B.shape)
    gyro = w_B + (BIAS_GYRO if bias else 0.0) + rng.normal(0.0, sd_w, w_B.shape)

    nv_t = 0.01 * np.arange(1, int(duration_s * 100.0))
    Rn, pn, vn, _, _ = truth(nv_t, world_yaw)
    R_CL = np.einsum("ij,nkj->nik", R_CB, Rn)  # R_CB R_LB^T
    t_CL = T_CB - np.einsum("nij,nj->ni", R_CL, pn)
    pc = np.einsum("nij,lj->nli", R_CL, leds) + t_CL[:, None, :]
    uv = 772.5 * pc[..., :2] / pc[..., 2:3] + np.array([320.0, 240.0])
    uv += rng.normal(0.0, px_sigma, uv.shape)
    inside = (pc[..., 2] > 0) & (uv[..., 0] >= 0) & (uv[..., 0] < 640) & (uv[..., 1] >= 0) & (uv[..., 1] < 480)
    uv[~inside] = np.nan
    return Flight(rig, imu_t, acc, gyro, nv_t, uv, Rn, pn, vn)


def errors(flight: Flight, ests: list[SmootherEstimate | None], t_from=1.0):
    """Position error (m) and rotation error (deg) of the keyframe estimates with t >= t_from."""
    pos, rot = [], []
    for k, e in enumerate(ests):
        if e is None or flight.nv_t[k] < t_from:
            continue
        pos.append(np.linalg.norm(e.p_LB - flight.p[k]))
        rot.append(np.degrees(Rotation.from_matrix(e.R_LB @ flight.R[k].T).magnitude()))
    return np.array(pos), np.array(rot)


# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def flight():
    return make_flight(6.0, seed=1)


@pytest.fixture(scope="module")
def fixed_lag_run(flight):
    sm = FixedLagSmoother(flight.rig)
    return sm, flight.feed(sm)


def test_generator_is_consistent():
    # the analytic body rate integrates to the trajectory's rotation (checks the generator itself)
    t = np.linspace(0.0, 2.0, 20001)
    R, _, _, _, w = truth(t)
    dR = np.einsum("nji,njk->nik", R[:-1], R[1:])  # R_k^T R_{k+1}
    w_fd = Rotation.from_matrix(dR).as_rotvec() / (t[1] - t[0])
    np.testing.assert_allclose(w_fd, 0.5 * (w[:-1] + w[1:]), atol=1e-6)
    f = make_flight(1.0, seed=0)
    assert np.isfinite(f.nv_uv).all()  # every LED in view throughout
    depth = np.linalg.norm(LED_POSITIONS[None] - f.p[:, None], axis=2)
    assert 4.0 < depth.min() and depth.max() < 8.5


def test_fixed_lag_accuracy(flight, fixed_lag_run):
    sm, ests = fixed_lag_run
    assert ests[0] is not None  # initialised from PnP on the first window
    pos, rot = errors(flight, ests, t_from=1.0)
    assert pos.size == len(ests) - 99
    assert pos.mean() < 0.004, f"mean position error {pos.mean() * 1e3:.2f} mm"
    assert pos.max() < 0.015, f"max position error {pos.max() * 1e3:.2f} mm"
    assert rot.max() < 0.5, f"max rotation error {rot.max():.3f} deg"
    assert sm.stats["keyframes"] == len(ests)
    assert sm.stats["reseeds"] == 0 and sm.stats["resets"] == 0
    vel = np.array([np.linalg.norm(e.v_L - flight.v[k]) for k, e in enumerate(ests) if flight.nv_t[k] >= 1.0])
    assert vel.mean() < 0.02, f"mean velocity error {vel.mean():.4f} m/s"


def test_covariance_is_consistent():
    # Pixel noise as modelled (0.5 px) and landmarks known to 10 µm: the pose error should then be
    # as large as the covariance says. NEES = e' P^-1 e averages to 6 for a consistent 6-dof
    # estimate; a frame or unit mistake in the rotation block (body vs L) or the position block
    # would push it far off. (With the default 1 mm landmark sigma and exact landmarks, the
    # covariance is rightly larger than the error.)
    # The scene is turned by 2 rad about z so that R_LB is far from identity: body-frame and
    # L-frame covariances then differ.
    # The smoother is told the truth about this synthetic flight: white 0.5 px centroids and an IMU
    # with the datasheet noise (the defaults inflate both for real, correlated errors).
    f = make_flight(4.0, seed=4, px_sigma=0.5, landmark_sigma_m=1e-5, world_yaw=2.0)
    ests = f.feed(FixedLagSmoother(f.rig, SmootherConfig(sigma_px=0.5, imu_noise_scale=1.0)))
    nees = []
    for k, e in enumerate(ests):
        if f.nv_t[k] < 1.0:
            continue
        dth = Rotation.from_matrix(e.R_LB @ f.R[k].T).as_rotvec()  # left error, in L
        d = np.r_[dth, e.p_LB - f.p[k]]
        nees.append(d @ np.linalg.solve(e.cov_pose, d))
    assert 2.0 < np.mean(nees) < 15.0, f"mean pose NEES {np.mean(nees):.2f} (expected ~6)"
    assert all(e.cov_pose is not None and np.all(np.linalg.eigvalsh(e.cov_pose) > 0) for e in ests)


def test_bias_converges(flight, fixed_lag_run):
    _, ests = fixed_lag_run
    last = ests[-1]
    # gyro bias is well observed by the camera attitude; accel bias through attitude + position
    assert np.linalg.norm(last.bias_gyro - BIAS_GYRO) < 0.25 * np.linalg.norm(BIAS_GYRO), last.bias_gyro
    assert np.linalg.norm(last.bias_acc - BIAS_ACC) < 0.5 * np.linalg.norm(BIAS_ACC), last.bias_acc
    early = ests[50]  # 0.5 s in: the estimate moves from its zero prior toward the truth
    assert np.linalg.norm(last.bias_gyro - BIAS_GYRO) < np.linalg.norm(early.bias_gyro - BIAS_GYRO)


def test_imu_rate_prediction_is_continuous(flight):
    sm = FixedLagSmoother(flight.rig)
    preds = []
    i = 0
    for k, t in enumerate(flight.nv_t[:200]):
        while flight.imu_t[i] <= t:
            e = sm.add_imu(flight.imu_t[i], flight.acc[i], flight.gyro[i])
            if e is not None:
                preds.append(e)
            i += 1
        sm.add_nvbm(t, *flight.nvbm(k))
    assert len(preds) > 300 and not any(p.keyframe for p in preds)
    t_p = np.array([p.t_s for p in preds])
    assert np.all(np.diff(t_p) > 0)
    _, p_t, _, _, _ = truth(t_p)
    err = np.array([np.linalg.norm(p.p_LB - q) for p, q in zip(preds, p_t)])
    assert err[t_p > 1.0].max() < 0.015  # between keyframes the prediction follows the truth
    last = sm.estimate()  # the latest output: here the keyframe of the last window
    assert last.keyframe and last.t_s == flight.nv_t[199]


def test_batch_beats_fixed_lag():
    f = make_flight(3.0, seed=2)
    fl = FixedLagSmoother(f.rig)
    fl_ests = f.feed(fl)
    bs = BatchSmoother(f.rig)
    f.feed(bs)
    calls = []
    ests = bs.solve(progress=lambda i, n, err: calls.append(err))
    assert len(ests) == f.nv_t.size and calls and bs.stats["iterations"] >= 1
    pos_b, rot_b = errors(f, ests, t_from=1.0)
    pos_f, rot_f = errors(f, fl_ests, t_from=1.0)
    assert pos_b.mean() < 0.004 and rot_b.max() < 0.5
    # (the batch uses the future too; over seeds its RMS is ~0.6x the fixed-lag output, seldom ~1.05x)
    assert np.sqrt(np.mean(pos_b**2)) <= np.sqrt(np.mean(pos_f**2)) * 1.1, (pos_b.mean(), pos_f.mean())
    # the first second too: the batch uses the future, the fixed-lag start is a cold start
    pos_b0, _ = errors(f, ests, t_from=0.0)
    assert pos_b0.max() < 0.015


def test_batch_from_given_initial_trajectory():
    f = make_flight(2.0, seed=3)
    bs = BatchSmoother(f.rig)
    f.feed(bs)

    def initial(t):  # a perturbed truth, as a filter would give
        R, p, v, _, _ = truth(np.array([t]))
        return Rotation.from_rotvec([0.01, -0.01, 0.02]).as_matrix() @ R[0], p[0] + [0.05, -0.04, 0.03], v[0] * 0.9

    pos, rot = errors(f, bs.solve(initial=initial), t_from=0.5)
    assert pos.mean() < 0.004 and rot.max() < 0.5


def test_batch_bridges_windows_without_pnp():
    # 0.3 s with 2 landmarks: no PnP there, the initial poses are interpolated, LM does the rest
    f = make_flight(2.0, seed=6)
    bs = BatchSmoother(f.rig)
    f.feed(bs, hide=lambda t: np.r_[[False] * 2, [True] * 5] if 0.8 <= t < 1.1 else np.zeros(7, bool))
    pos, rot = errors(f, bs.solve(), t_from=0.3)
    assert pos.max() < 0.015 and rot.max() < 0.5


def _no_jump(ests, flight, t0, t1):
    """Largest change of the position error across consecutive keyframes within [t0, t1]."""
    k = [i for i, e in enumerate(ests) if e is not None and t0 <= flight.nv_t[i] <= t1]
    err = np.array([ests[i].p_LB - flight.p[i] for i in k])
    return np.abs(np.diff(err, axis=0)).max()


@pytest.mark.parametrize("hidden,t_occ", [((0, 3, 5), 1.0), ((0, 1, 2, 3, 4), 0.5)])
def test_occlusion_no_reset_no_jump(flight, hidden, t_occ):
    sm = FixedLagSmoother(flight.rig)
    t0 = 2.5
    mask = np.zeros(7, bool)
    mask[list(hidden)] = True

    def hide(t):
        return mask if t0 <= t < t0 + t_occ else np.zeros(7, bool)

    ests = flight.feed(sm, hide=hide)
    assert all(e is not None for e in ests)
    assert sm.stats["resets"] == 0 and sm.stats["reseeds"] == 0
    pos, rot = errors(flight, ests, t_from=1.0)
    assert pos.max() < 0.02 and rot.max() < 0.5, (pos.max(), rot.max())
    # no jump on re-appearance: the error changes smoothly through the occlusion and after
    assert _no_jump(ests, flight, t0 - 0.1, t0 + t_occ + 0.3) < 0.005


def test_outlier_is_down_weighted(flight, fixed_lag_run):
    # 0.2 s with one centroid 50 px off: plain least squares is dragged far, Huber (k = 2.5 sigma)
    # bounds the pull, Cauchy (the default) rejects it.
    k_out = set(range(300, 320))
    n = 420

    def modify(k, ids, uv):
        if k in k_out:
            uv = uv.copy()
            uv[2] += [50.0, -10.0]
        return ids, uv

    base = errors(flight, fixed_lag_run[1][:n], t_from=2.5)[0]  # the same flight without the outlier
    err = {}
    for robust in ("cauchy", "huber", "none"):
        sm = FixedLagSmoother(flight.rig, SmootherConfig(robust=robust))
        err[robust] = errors(flight, flight.feed(sm, modify=modify, n=n), t_from=2.5)[0].max()
    assert SmootherConfig().robust == "cauchy"
    assert err["none"] > 0.05, err
    assert err["huber"] < 0.03 and err["huber"] < 0.1 * err["none"], err
    assert err["cauchy"] < base.max() + 0.002, (err, base.max())


class _FailingOnce:
    """Stands in for the GTSAM smoother and fails its next update like an indeterminant system."""

    def __init__(self, inner):
        self.inner = inner

    def update(self, *args):
        raise RuntimeError("Indeterminant linear system detected while working near variable 7782220156096217091")

    def __getattr__(self, name):
        return getattr(self.inner, name)


def test_failure_reseeds_instead_of_raising(flight):
    sm = FixedLagSmoother(flight.rig)
    ests = []
    i = 0
    for k, t in enumerate(flight.nv_t[:400]):
        while flight.imu_t[i] <= t:
            sm.add_imu(flight.imu_t[i], flight.acc[i], flight.gyro[i])
            i += 1
        if k in (200, 300):
            sm._smoother = _FailingOnce(sm._smoother)
        ests.append(sm.add_nvbm(t, *flight.nvbm(k)))
    assert sm.stats["reseeds"] == 2 and sm.stats["resets"] == 0
    assert "Indeterminant" in sm.stats["last_error"]
    assert all(e is not None for e in ests)
    pos, rot = errors(flight, ests, t_from=1.0)
    assert pos.max() < 0.015 and rot.max() < 0.5
    assert _no_jump(ests, flight, 1.9, 3.2) < 0.005


def test_bad_input_is_dropped_not_fatal(flight):
    sm = FixedLagSmoother(flight.rig)

    def modify(k, ids, uv):
        if k == 150:
            uv = uv.copy()
            uv[1] = np.nan  # a NaN centroid
        if k == 160:
            ids = np.r_[ids, 99]  # an unknown landmark id
            uv = np.vstack([uv, [300.0, 200.0]])
        return ids, uv

    ests = flight.feed(sm, modify=modify)
    assert sm.stats["rows_rejected"] == 2 and sm.stats["reseeds"] == 0
    assert sm.add_imu(100.0, [np.nan, 0, 0], [0, 0, 0]) is None and sm.stats["imu_rejected"] == 1
    pos, _ = errors(flight, ests, t_from=1.0)
    assert pos.max() < 0.015
    with pytest.raises(ValueError):
        sm.add_nvbm(7.0, np.array([1, 2]), np.zeros((3, 2)))


def test_total_failure_resets_to_pnp_and_recovers(flight):
    sm = FixedLagSmoother(flight.rig)
    new_smoother = sm._new_smoother
    broken = {"on": False}

    def failing_new():  # every fresh smoother fails too while "broken"
        inner = new_smoother()
        return _FailingOnce(inner) if broken["on"] else inner

    sm._new_smoother = failing_new
    ests = []
    i = 0
    for k, t in enumerate(flight.nv_t[:300]):
        while flight.imu_t[i] <= t:
            sm.add_imu(flight.imu_t[i], flight.acc[i], flight.gyro[i])
            i += 1
        broken["on"] = k == 150
        if k == 150:
            sm._smoother = _FailingOnce(sm._smoother)
        ests.append(sm.add_nvbm(t, *flight.nvbm(k)))
    assert sm.stats["resets"] == 1 and ests[150] is None
    assert all(e is not None for e in ests[151:])  # re-initialised from PnP at the next window
    pos, rot = errors(flight, [None] * 200 + ests[200:], t_from=0.0)
    assert pos.max() < 0.015 and rot.max() < 0.5


def test_imu_plus_between_factor_option():
    f = make_flight(3.0, seed=5)
    sm = FixedLagSmoother(f.rig, SmootherConfig(imu_factor="imu+between"))
    pos, rot = errors(f, f.feed(sm), t_from=1.0)
    assert sm.stats["reseeds"] == 0 and pos.mean() < 0.004 and pos.max() < 0.015 and rot.max() < 0.5


def test_imu_ahead_of_nvbm_gives_the_same_keyframes(flight):
    """Live, IMU samples arrive before the NVBM of their window; the buffer must make that harmless."""

    def run(ahead_s, n=200):
        sm, out, i, M = FixedLagSmoother(flight.rig), [], 0, flight.imu_t.size
        for k, t in enumerate(flight.nv_t[:n]):
            while i < M and flight.imu_t[i] <= t + ahead_s:
                sm.add_imu(flight.imu_t[i], flight.acc[i], flight.gyro[i])
                i += 1
            out.append(sm.add_nvbm(t, *flight.nvbm(k)))
        return sm, np.array([e.p_LB for e in out])

    sm0, p0 = run(0.0)
    sm6, p6 = run(0.006)  # the sample after each window end is known
    sm12, p12 = run(0.012)  # ... and one more: the factors must not change
    assert np.abs(p6 - p12).max() < 1e-9
    assert sm12.stats["imu_late"] == 0 and sm12.stats["keyframes"] == 200
    # in order, the last few ms before a window end hold the last sample: a tiny difference
    assert np.abs(p0 - p12).max() < 2e-4


def test_imu_dropout_is_bridged(flight):
    """0.2 s of IMU samples lost on the link: the last sample is held across the gap."""
    keep = ~((flight.imu_t >= 3.0) & (flight.imu_t < 3.2))
    f = Flight(flight.rig, flight.imu_t[keep], flight.acc[keep], flight.gyro[keep],
               flight.nv_t, flight.nv_uv, flight.R, flight.p, flight.v)
    sm = FixedLagSmoother(f.rig)
    ests = f.feed(sm)
    assert sm.stats["resets"] == 0 and sm.stats["reseeds"] == 0
    pos, rot = errors(f, ests, t_from=1.0)
    assert pos.max() < 0.015 and rot.max() < 0.5
    assert _no_jump(ests, f, 2.9, 3.5) < 0.005


def test_long_nvbm_gap_reinitialises(flight):
    # no NVBM at all for 0.7 s (> max_keyframe_gap_s; the IMU keeps coming): back to PnP, then
    # tracking as before
    sm = FixedLagSmoother(flight.rig, SmootherConfig(max_keyframe_gap_s=0.5))
    ests, i = [], 0
    for k, t in enumerate(flight.nv_t[:400]):
        while flight.imu_t[i] <= t:
            sm.add_imu(flight.imu_t[i], flight.acc[i], flight.gyro[i])
            i += 1
        ests.append(None if 200 <= k < 270 else sm.add_nvbm(t, *flight.nvbm(k)))
    assert sm.stats["resets"] == 1
    pos, rot = errors(flight, [None] * 290 + ests[290:], t_from=0.0)
    assert all(e is not None for e in ests[270:]) and pos.max() < 0.015 and rot.max() < 0.5


def test_skips_windows_closer_than_min_dt(flight):
    sm = FixedLagSmoother(flight.rig, SmootherConfig(keyframe_min_dt_s=0.02))
    ests = flight.feed(sm)
    n = sum(e is not None for e in ests)
    assert abs(n - len(ests) / 2) <= 1 and sm.stats["nvbm_skipped"] >= len(ests) // 2 - 1
    pos, rot = errors(flight, ests, t_from=1.0)
    assert pos.max() < 0.015 and rot.max() < 0.5


def test_config_validation():
    with pytest.raises(ValueError):
        SmootherConfig(robust="tukey")
    with pytest.raises(ValueError):
        SmootherConfig(imu_factor="fancy")
    with pytest.raises(ValueError):
        SmootherConfig(lag_s=-1.0)
    with pytest.raises(ValueError):
        SmootherConfig(min_landmarks_init=3)


def test_landmark_memory_segments(flight, fixed_lag_run):
    """Each ``landmark_memory_s`` of time gets new landmark variables from the survey priors; a
    finished segment's leave the fixed-lag window; no reset, no re-seed, no jump at a switch."""
    sm, ests = fixed_lag_run
    mem = sm.config.landmark_memory_s
    assert mem > 0
    duration = flight.nv_t[-1] - flight.nv_t[0]
    assert sm.stats["landmark_segments"] == int(duration // mem)
    assert sm.stats["resets"] == 0 and sm.stats["reseeds"] == 0
    values = sm._smoother.calculateEstimate()
    f = sm._f
    assert all(values.exists(k) for k in f.lm_keys(sm._seg))
    assert not any(values.exists(k) for k in f.lm_keys(0))  # marginalised with its keyframes
    # with white centroid noise, forgetting costs little against a map that learns for ever
    sm0 = FixedLagSmoother(flight.rig, SmootherConfig(landmark_memory_s=0.0))
    ests0 = flight.feed(sm0)
    assert sm0.stats["landmark_segments"] == 0
    e0 = errors(flight, ests0, t_from=1.0)[0].mean()
    e = errors(flight, ests, t_from=1.0)[0].mean()
    assert e < e0 + 0.0005, (e, e0)
    # no jump at a switch: the keyframe-to-keyframe change of the error there is no larger than
    # the for-ever map's anywhere (measured: 0.63 mm at switches, 1.36 mm max for both)
    switch_t = flight.nv_t[0] + mem * np.arange(2, int(duration // mem) + 1)
    at_switch = max(_no_jump(ests, flight, ts - 0.011, ts + 0.011) for ts in switch_t)
    assert at_switch < 0.001 and at_switch <= _no_jump(ests0, flight, 0.5, flight.nv_t[-1])


def test_deferred_marginalisation_gives_the_same_estimates(flight, fixed_lag_run):
    """The keyframe update leaves marginalisation to maintain() (run by add_nvbm if the caller does
    not): the estimates are those of the undeferred smoother, to numerical noise."""
    sm, ests = fixed_lag_run
    assert sm.config.defer_marginalisation
    ref = flight.feed(FixedLagSmoother(flight.rig, SmootherConfig(defer_marginalisation=False)))
    d = max(np.abs(a.p_LB - b.p_LB).max() for a, b in zip(ests, ref))
    assert d < 1e-5, d  # m
    # called explicitly between windows, as the back-end node does: the same again
    sm2 = FixedLagSmoother(flight.rig)
    out = flight.feed(sm2, after=sm2.maintain)
    assert sm2.stats["maintain_ms_max"] > 0 and sm2.stats["resets"] == 0
    assert max(np.abs(a.p_LB - b.p_LB).max() for a, b in zip(out, ests)) < 1e-9


def test_marginalisation_leaves_the_next_keyframe_cheap(flight):
    """Every keyframe's update re-eliminates only the top of the Bayes tree, and so does every
    marginalisation of a block: maintain() keeps the tree in time order
    (backend/smoother/ordering.py), so the block leaving the window is a set of leaves. Counted in
    variables re-eliminated (iSAM2's own figures, not timings): without the ordering a block now
    and then re-eliminates the whole window (~350 variables)."""
    sm = FixedLagSmoother(flight.rig)
    n = []

    def after():
        if sm._smoother is not None and sm._warm is None and sm._clock_due is not None:
            n.append(sm._smoother.getISAM2Result().getVariablesReeliminated())  # the keyframe's update
        sm.maintain()

    flight.feed(sm, after=after)
    n = np.array(n[50:])
    assert n.size > 400 and sm.stats["reseeds"] == 0 and sm.stats["resets"] == 0
    assert (n > 2.5 * np.median(n)).sum() <= 0.01 * n.size, (np.median(n), np.sort(n)[-20:])
    m = np.array(sm._marginal_reelim)  # (t, variables re-eliminated) per marginalisation
    window = len(sm._smoother.timestamps())
    steady = m[m[:, 0] > flight.nv_t[0] + 2.5]  # after the start-up's relinearisations settle
    assert steady.shape[0] >= 25 and window > 250, (steady.shape, window)  # 0.1 s blocks; ~10 in the window
    assert steady[:, 1].max() <= 0.2 * window, (steady[steady[:, 1] > 0.2 * window], window)


def test_imu_without_prediction_gives_the_same_keyframes(flight):
    """add_imu(..., predict=False) (the live node: only keyframes are published) returns nothing and
    leaves every keyframe estimate as it is with the IMU-rate prediction made."""
    a, b = FixedLagSmoother(flight.rig), FixedLagSmoother(flight.rig)
    out_a, out_b, i = [], [], 0
    for k, t in enumerate(flight.nv_t[:150]):
        while i < flight.imu_t.size and flight.imu_t[i] <= t:
            pa = a.add_imu(flight.imu_t[i], flight.acc[i], flight.gyro[i])
            assert b.add_imu(flight.imu_t[i], flight.acc[i], flight.gyro[i], predict=False) is None
            i += 1
        ids, uv = flight.nvbm(k)
        out_a.append(a.add_nvbm(t, ids, uv))
        out_b.append(b.add_nvbm(t, ids, uv))
    assert pa is not None and sum(e is not None for e in out_a) > 100
    for ea, eb in zip(out_a, out_b):
        assert (ea is None) == (eb is None)
        if ea is not None:
            assert np.array_equal(ea.p_LB, eb.p_LB) and np.array_equal(ea.R_LB, eb.R_LB)


class _RecordingProfiler:
    """A profiler that records every block it is asked for, and whether each one ended."""

    def __init__(self):
        self.entered: list[str] = []
        self.exited: list[str] = []

    def __call__(self, name):
        prof = self

        class _Block:
            def __enter__(self):
                prof.entered.append(name)

            def __exit__(self, *exc):
                prof.exited.append(name)

        return _Block()


def test_injected_profiler_sees_every_block_and_changes_nothing(flight, fixed_lag_run):
    """The smoother's calls run as named blocks of the injected profiler (as FrontEnd and BackEnd
    do); the estimates are those of the smoother without one, bit for bit."""
    prof = _RecordingProfiler()
    sm = FixedLagSmoother(flight.rig, profiler=prof)
    n_imu = int(np.searchsorted(flight.imu_t, flight.nv_t[-1], side="right"))
    maintained = []
    out = flight.feed(sm, after=lambda: maintained.append(sm._clock_due is not None))
    assert prof.entered == prof.exited  # every block ended, none nested in another
    assert prof.entered.count("smoother_predict") == n_imu
    assert prof.entered.count("smoother_keyframe") == flight.nv_t.size
    # maintain() is a block only when a keyframe left it work (add_nvbm runs it first)
    assert prof.entered.count("smoother_maintain") == sum(maintained[:-1]) > 400
    ref = fixed_lag_run[1]
    assert sum(e is not None for e in out) == sum(e is not None for e in ref) > 500
    for a, b in zip(out, ref):
        assert (a is None) == (b is None)
        if a is not None:
            assert np.array_equal(a.p_LB, b.p_LB) and np.array_equal(a.R_LB, b.R_LB)
            assert np.array_equal(a.cov_pose, b.cov_pose) and math.isfinite(a.update_ms)
    assert len(sm.stats["update_ms"]) == sum(e is not None for e in out)

    f = make_flight(1.0, seed=4)
    plain, profiled = BatchSmoother(f.rig), BatchSmoother(f.rig, profiler=(prof := _RecordingProfiler()))
    f.feed(plain)
    f.feed(profiled)
    a, b = plain.solve(), profiled.solve()
    assert prof.entered == prof.exited == ["smoother_batch"]
    assert len(a) == len(b) > 50 and all(np.array_equal(x.p_LB, y.p_LB) for x, y in zip(a, b))
    assert math.isfinite(profiled.stats["solve_ms"]) and b[0].update_ms == profiled.stats["solve_ms"] / len(b)
