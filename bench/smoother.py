"""Benchmark of the GTSAM smoother (backend/smoother/): bounded cost per update, memory, batch cost.

    python bench/smoother.py [--minutes 10] [--batch-seconds 60] [--imu-factor imu+between|combined]
                             [--marginalise-every-s 0.1] [--no-defer] [--no-covariance]
                             [--calibration fixed|online]

A synthetic 100 Hz keyframe stream (a smooth flight 5-8 m in front of the paper's 7 LEDs, exact
IMU at 200 Hz + white noise + bias, centroids + 0.3 px noise) is fed to the fixed-lag smoother in
time order. Printed per minute of the run: keyframe update time (mean / p50 / p99 / max, ms), IMU
prediction time, the resident memory, and the position error against the truth -- flat columns
are the proof of bounded cost. Then the batch smoother on a shorter run: solve time per keyframe.

``--calibration online``: the rig declares the real-calibration ``[uncertainty]`` (focal 0.3 %,
principal point 0.5 px, mount 0.15 deg, lever arm 3 mm, clock 1 ms, gravity tilt 10 deg; LEDs
3 mm) and the smoother estimates them all (``backend/smoother/calibration.py``), the values being
exact: the cost of the calibration variables, not their accuracy (``bench/smoother_calibration.py``).

Timings are wall time on a shared machine: run it when the machine is otherwise idle (the load
average is printed with the figures).
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nvbm.backend.smoother import BatchSmoother, FixedLagSmoother, SmootherConfig  # noqa: E402
from nvbm.messages.rig import Camera, CameraImu, ImuNoise, Landmark, Rig, Uncertainty  # noqa: E402

#: ``--calibration online``'s declared uncertainty (the issue's real calibration) and LED survey sigma.
ONLINE_UNCERTAINTY = Uncertainty(focal_rel=0.003, principal_px=0.5, R_CB_deg=0.15, t_CB_m=0.003,
                                 time_offset_s=0.001, gravity_tilt_deg=10.0)
ONLINE_LANDMARK_SIGMA_M = 0.003

LEDS = np.array(
    [[0.0, 0.0, 0.5], [0.0, 1.0, 1.0], [1.0, -1.0, 1.5], [-1.0, 0.5, 2.0],
     [0.5, 1.2, 2.5], [-0.8, -1.2, 0.8], [1.2, 0.3, 2.2]]
)
R_CB = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
T_CB = np.array([0.04, -0.06, 0.08])
BIAS_ACC = np.array([0.04, -0.03, 0.05])
BIAS_GYRO = np.array([0.003, -0.002, 0.0025])
# c + sum A sin(w t + phi) per axis: position (m) and ZYX Euler angles roll, pitch, yaw (rad)
POS = (np.array([-6.2, 0.0, 1.5]), [(0.3, 0.9, 0.3), (0.2, 0.7, 1.9)], [(0.3, 0.5, 0.2), (0.4, 1.3, 0.4)],
       [(0.15, 0.3, 1.1), (0.05, 0.9, 2.2)])
ANG = (np.array([0.0, 0.0, -0.04]), [(0.04, 0.7, 0.3), (0.02, 1.9, 1.0)], [(0.03, 0.8, 1.2), (0.015, 2.3, 0.1)],
       [(0.06, 0.5, 2.0), (0.02, 1.7, 0.5)])


def make_rig(online: bool = False) -> Rig:
    if online:
        lms = tuple(Landmark(i + 1, 200.0 + 50.0 * i, p, ONLINE_LANDMARK_SIGMA_M) for i, p in enumerate(LEDS))
    else:
        lms = tuple(Landmark(i + 1, 200.0 + 50.0 * i, p) for i, p in enumerate(LEDS))
    return Rig(
        camera=Camera(640, 480, 772.5, 772.5, 320.0, 240.0),
        camera_imu=CameraImu(R_CB, T_CB, 0.0),
        imu=ImuNoise(200.0, 1.2e-4, 5.9e-4, 1.0e-5, 1.0e-4, 9.81),
        landmarks=lms,
        uncertainty=ONLINE_UNCERTAINTY if online else Uncertainty(),
    )


def _sines(t, spec):
    c, *chans = spec
    x = np.zeros((t.size, 3)) + c
    dx, ddx = np.zeros((t.size, 3)), np.zeros((t.size, 3))
    for ax, terms in enumerate(chans):
        for A, w, ph in terms:
            s, co = np.sin(w * t + ph), np.cos(w * t + ph)
            x[:, ax] += A * s
            dx[:, ax] += A * w * co
            ddx[:, ax] -= A * w * w * s
    return x, dx, ddx


def truth(t):
    """R_LB (N,3,3), p_LB, v_L, a_L, omega_B (N,3) at times t (N,)."""
    p, v, a = _sines(t, POS)
    e, de, _ = _sines(t, ANG)
    phi, th, psi = e.T
    R = Rotation.from_euler("ZYX", np.column_stack([psi, th, phi])).as_matrix()
    dphi, dth, dpsi = de.T
    w = np.column_stack([dphi - dpsi * np.sin(th), dth * np.cos(phi) + dpsi * np.sin(phi) * np.cos(th),
                         -dth * np.sin(phi) + dpsi * np.cos(phi) * np.cos(th)])
    return R, p, v, a, w


def make_stream(seconds: float, seed: int = 0, online: bool = False):
    """IMU (t, acc, gyro) at 200 Hz and NVBMs (t, uv (K, 7, 2)) at 100 Hz, plus the truth at the NVBMs."""
    rng = np.random.default_rng(seed)
    rig = make_rig(online)
    imu_t = 0.0032 + np.arange(int(seconds * 200) + 1) / 200.0
    R, _, _, a, w = truth(imu_t)
    f_B = np.einsum("nji,nj->ni", R, a + [0.0, 0.0, 9.81])
    acc = f_B + BIAS_ACC + rng.normal(0.0, rig.imu.accel_noise_density * math.sqrt(200.0), f_B.shape)
    gyro = w + BIAS_GYRO + rng.normal(0.0, rig.imu.gyro_noise_density * math.sqrt(200.0), w.shape)
    nv_t = 0.01 * np.arange(1, int(seconds * 100))
    Rn, pn, _, _, _ = truth(nv_t)
    R_CL = np.einsum("ij,nkj->nik", R_CB, Rn)
    t_CL = T_CB - np.einsum("nij,nj->ni", R_CL, pn)
    pc = np.einsum("nij,lj->nli", R_CL, LEDS) + t_CL[:, None, :]
    uv = 772.5 * pc[..., :2] / pc[..., 2:3] + [320.0, 240.0] + rng.normal(0.0, 0.3, (nv_t.size, 7, 2))
    return rig, (imu_t, acc, gyro), (nv_t, uv), pn


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def bench_fixed_lag(minutes: float, cfg: SmootherConfig, seed: int) -> None:
    rig, (imu_t, acc, gyro), (nv_t, uv), p_true = make_stream(minutes * 60.0, seed, cfg.calibration == "online")
    ids = rig.landmark_ids
    sm = FixedLagSmoother(rig, cfg)
    print(f"fixed-lag: {minutes:g} min, {nv_t.size} keyframes at 100 Hz, lag {cfg.lag_s} s, calibration={cfg.calibration}, "
          f"imu_factor={cfg.imu_factor}, robust={cfg.robust}, covariance={cfg.compute_covariance}, "
          f"blocks {cfg.marginalise_every_s} s, deferred={cfg.defer_marginalisation}")
    print("kf: the keyframe update, up to its estimate; maint: the deferred marginalisation after it")
    print(f"{'minute':>6} {'kf mean':>8} {'p50':>6} {'p99':>6} {'max':>6} {'maint p99':>9} {'max':>6} {'imu mean':>9} "
          f"{'RSS MB':>7} {'pos RMS mm':>10} {'pos max mm':>10}")
    i, M = 0, imu_t.size
    kf_ms, imu_ms, err, maint_ms = [], [], [], []
    all_ms, all_maint = [], []
    minute = 1
    t_wall = time.perf_counter()
    for k, t in enumerate(nv_t):
        while i < M and imu_t[i] <= t:
            e = sm.add_imu(imu_t[i], acc[i], gyro[i])
            if e is not None:
                imu_ms.append(e.update_ms)
            i += 1
        e = sm.add_nvbm(t, ids, uv[k])
        if e is not None:
            kf_ms.append(e.update_ms)
            maint_ms.append(sm.maintain())  # the deferred marginalisation, as the back-end node runs it
            if t >= 1.0:
                err.append(np.linalg.norm(e.p_LB - p_true[k]))
        if t >= 60.0 * minute or k == nv_t.size - 1:
            a = np.array(kf_ms)
            mt = np.array(maint_ms)
            all_ms.append(a)
            all_maint.append(mt)
            er = np.array(err) if err else np.array([np.nan])
            print(f"{minute:>6} {a.mean():8.2f} {np.median(a):6.2f} {np.percentile(a, 99):6.2f} {a.max():6.2f} "
                  f"{np.percentile(mt, 99):9.2f} {mt.max():6.2f} {np.mean(imu_ms) * 1e3:7.0f}us {rss_mb():7.1f} "
                  f"{1e3 * math.sqrt(np.nanmean(er**2)):10.2f} {1e3 * np.nanmax(er):10.2f}")
            kf_ms, imu_ms, err, maint_ms = [], [], [], []
            minute += 1
    a = np.concatenate(all_ms)
    mt = np.concatenate(all_maint)
    both = a + mt
    wall = time.perf_counter() - t_wall
    print(f"all: keyframe update mean {a.mean():.2f} ms, p50 {np.median(a):.2f}, p99 {np.percentile(a, 99):.2f}, "
          f"max {a.max():.2f} ms; {wall:.0f} s wall for {nv_t.size / 100:.0f} s of data "
          f"({wall / (nv_t.size / 100):.2f}x real time)")
    print(f"     deferred marginalisation p99 {np.percentile(mt, 99):.2f}, max {mt.max():.2f} ms; keyframe update + it: "
          f"mean {both.mean():.2f}, p99 {np.percentile(both, 99):.2f}, max {both.max():.2f} ms (all within the 10 ms "
          f"between windows: {100.0 * np.mean(both < 10.0):.2f} %)")
    s = sm.stats
    print(f"stats: keyframes {s['keyframes']}, reseeds {s['reseeds']}, resets {s['resets']}, "
          f"skipped {s['nvbm_skipped']}; "
          f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")


def bench_batch(seconds: float, cfg: SmootherConfig, seed: int) -> None:
    rig, (imu_t, acc, gyro), (nv_t, uv), p_true = make_stream(seconds, seed + 1, cfg.calibration == "online")
    ids = rig.landmark_ids
    bs = BatchSmoother(rig, cfg)
    i, M = 0, imu_t.size
    for k, t in enumerate(nv_t):
        while i < M and imu_t[i] <= t:
            bs.add_imu(imu_t[i], acc[i], gyro[i])
            i += 1
        bs.add_nvbm(t, ids, uv[k])
    rss0 = rss_mb()
    t0 = time.perf_counter()
    ests = bs.solve()
    dt = time.perf_counter() - t0
    err = np.array([np.linalg.norm(e.p_LB - p) for e, p in zip(ests, p_true)])
    print(f"batch: {seconds:g} s, {len(ests)} keyframes: solve {dt:.2f} s = "
          f"{1e3 * dt / len(ests):.2f} ms per keyframe, "
          f"{bs.stats['iterations']} LM iterations, RSS +{rss_mb() - rss0:.0f} MB; "
          f"pos RMS {1e3 * math.sqrt(np.mean(err**2)):.2f} mm, max {1e3 * err.max():.2f} mm")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="fixed-lag run length (default 10)")
    ap.add_argument("--batch-seconds", type=float, default=60.0, help="batch run length (0: skip)")
    ap.add_argument("--imu-factor", choices=("imu+between", "combined"), default=SmootherConfig.imu_factor)
    ap.add_argument("--bias-rw-scale", type=float, default=SmootherConfig.bias_rw_scale)
    ap.add_argument("--no-covariance", action="store_true", help="skip the per-keyframe marginal covariance")
    ap.add_argument("--marginalise-every-s", type=float, default=SmootherConfig.marginalise_every_s,
                    help="keyframes leave the window in blocks of this length (0: one at every update)")
    ap.add_argument("--no-defer", action="store_true",
                    help="marginalise inside the keyframe update instead of in maintain() after it")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--calibration", choices=("fixed", "online"), default="fixed",
                    help="online: the rig declares the real-calibration [uncertainty], estimated (see above)")
    args = ap.parse_args(argv)
    cfg = SmootherConfig(imu_factor=args.imu_factor, bias_rw_scale=args.bias_rw_scale, calibration=args.calibration,
                         compute_covariance=not args.no_covariance, marginalise_every_s=args.marginalise_every_s,
                         defer_marginalisation=not args.no_defer)
    print(f"load average at start: {' '.join(f'{x:.2f}' for x in os.getloadavg())} ({os.cpu_count()} cores)")
    if args.minutes > 0:
        bench_fixed_lag(args.minutes, cfg, args.seed)
    if args.batch_seconds > 0:
        bench_batch(args.batch_seconds, cfg, args.seed)
    print(f"load average at end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
