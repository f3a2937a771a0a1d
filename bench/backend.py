"""Per-step cost of the back-end blocks (PnP, Madgwick, TDKF) beside the paper's Table II.

Prints mean and p99 microseconds per call, and the PnP accuracy of both methods on the
paper-like scene: 7 non-coplanar LEDs of a 3 m rover seen from 4-8 m, 0.3 px pixel noise,
K fx = fy = 772.5, 640 x 480, R_CB forward-looking with a lever arm.

    .venv/bin/python bench/backend.py [--poses 2000] [--steps 20000]
"""

from __future__ import annotations

import argparse
import math
import time

import sys
from pathlib import Path

import cv2
import numpy as np

# the repo root before bench/ (the script's folder, where this file would shadow the package)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nvbm.backend.geometry import look_at_R_LB, rotation_angle
from nvbm.backend.madgwick import Madgwick
from nvbm.backend.pnp import PnpSolver
from nvbm.backend.tdkf import Tdkf
from nvbm.messages.rig import Camera, CameraImu, ImuNoise, Landmark, Rig

PAPER_MS = {"PnP": 0.97, "Madgwick": 1.13, "TDKF": 0.24}  # Table II, Matlab on an i7-10750H

R_CB = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
T_CB = np.array([0.05, -0.03, 0.10])
LEDS_L = np.array(
    [[-1.0, -1.0, 0.5], [0.0, -1.0, 1.0], [1.0, -1.0, 0.5], [-1.0, 0.0, 1.5], [1.0, 0.0, 1.0], [0.0, 1.0, 0.5], [0.0, 0.0, 2.0]]
)


def make_rig() -> Rig:
    return Rig(
        camera=Camera(640, 480, 772.5, 772.5, 320.0, 240.0),
        camera_imu=CameraImu(R_CB, T_CB),
        imu=ImuNoise(200.0, 1.2e-4, 5.9e-4, 1e-5, 1e-4),
        landmarks=tuple(Landmark(1 + i, 200.0 + 50.0 * i, p) for i, p in enumerate(LEDS_L)),
    )


def views(rng, solver, n):
    out, ids = [], np.arange(1, 8)
    while len(out) < n:
        el, az, d = math.radians(rng.uniform(10, 35)), rng.uniform(-math.pi, math.pi), rng.uniform(4, 8)
        eye = np.array([0.0, 0.0, 1.0]) + d * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        R_LB = look_at_R_LB(eye, [0.0, 0.0, 1.0], roll=rng.normal(0.0, 0.1))
        t_LB = eye + R_LB @ (R_CB.T @ T_CB)
        uv = solver.project(ids, R_LB, t_LB)
        if np.all((uv > 5) & (uv < [635, 475])):
            out.append((R_LB, t_LB, uv + rng.normal(0.0, 0.3, uv.shape)))
    return ids, out


def stats_us(ns: list[int]) -> tuple[float, float]:
    a = np.asarray(ns, dtype=np.float64) / 1e3
    return float(a.mean()), float(np.percentile(a, 99))


def bench_pnp(n_poses: int, rows: list):
    rig = make_rig()
    rng = np.random.default_rng(0)
    ids, scenes = views(rng, PnpSolver(rig), n_poses)
    obj = np.ascontiguousarray(LEDS_L)
    K = rig.camera.K
    print(f"PnP accuracy, {n_poses} poses, 7 LEDs, 4-8 m, 0.3 px:")
    print(f"  {'variant':34s} {'pos RMS mm':>10s} {'rot RMS deg':>11s} {'mean us':>8s} {'p99 us':>7s}")

    def report(name, ns, pos_err, rot_err):
        m, p = stats_us(ns)
        print(f"  {name:34s} {1e3 * math.sqrt(np.mean(np.square(pos_err))):10.2f} "
              f"{math.degrees(math.sqrt(np.mean(np.square(rot_err)))):11.4f} {m:8.1f} {p:7.1f}")
        return m, p

    for method in ("sqpnp", "epnp_lm"):
        solver = PnpSolver(rig, method=method, sigma_px=0.3)
        ns, pe, re = [], [], []
        for R_LB, t_LB, uv in scenes:
            t0 = time.perf_counter_ns()
            res = solver.solve(ids, uv)
            ns.append(time.perf_counter_ns() - t0)
            pe.append(np.linalg.norm(res.t_LB - t_LB))
            re.append(rotation_angle(res.R_LB, R_LB))
        m, p = report(f"PnpSolver {method} (+cov)", ns, pe, re)
        rows.append((f"PnP {method}", m, p, "PnP"))
        ns = []
        for R_LB, t_LB, uv in scenes:  # with the previous pose as prior (tracking)
            prior = (R_LB, t_LB + 0.02)
            t0 = time.perf_counter_ns()
            solver.solve(ids, uv, prior)
            ns.append(time.perf_counter_ns() - t0)
        m, p = stats_us(ns)
        print(f"  {'  same, with a prior':34s} {'':10s} {'':11s} {m:8.1f} {p:7.1f}")

    # the raw OpenCV calls, for reference (camera-centre error)
    for name, flag, lm in (("cv2 SQPnP", cv2.SOLVEPNP_SQPNP, False), ("cv2 EPnP", cv2.SOLVEPNP_EPNP, False),
                           ("cv2 EPnP + RefineLM", cv2.SOLVEPNP_EPNP, True), ("cv2 SQPnP + RefineLM", cv2.SOLVEPNP_SQPNP, True)):
        ns, pe, re = [], [], []
        for R_LB, t_LB, uv in scenes:
            t0 = time.perf_counter_ns()
            _, rv, tv = cv2.solvePnP(obj, uv, K, None, flags=flag)
            if lm:
                rv, tv = cv2.solvePnPRefineLM(obj, uv, K, None, rv, tv)
            ns.append(time.perf_counter_ns() - t0)
            R_CL = cv2.Rodrigues(rv)[0]
            R_LB_hat = R_CL.T @ R_CB
            t_LB_hat = R_CL.T @ (T_CB - tv.ravel())
            pe.append(np.linalg.norm(t_LB_hat - t_LB))
            re.append(rotation_angle(R_LB_hat, R_LB))
        report(name, ns, pe, re)


def bench_filters(n_steps: int, rows: list):
    rng = np.random.default_rng(1)
    gyro = rng.normal(0.0, 0.2, (n_steps, 3))
    accel = np.array([0.0, 0.0, 9.81]) + rng.normal(0.0, 0.1, (n_steps, 3))
    m = Madgwick(q0_xyzw=[0.0, 0.0, 0.0, 1.0])
    ns_p, ns_y, ns_a = [], [], []
    for k in range(n_steps):
        g, a = gyro[k], accel[k]
        t0 = time.perf_counter_ns()
        m.predict(0.005, g, a)
        t1 = time.perf_counter_ns()
        m.update_yaw(0.01 * (k % 7))
        t2 = time.perf_counter_ns()
        m.accel_L(a, 9.81)
        t3 = time.perf_counter_ns()
        ns_p.append(t1 - t0)
        ns_y.append(t2 - t1)
        ns_a.append(t3 - t2)
    rows.append(("Madgwick predict", *stats_us(ns_p), "Madgwick"))
    rows.append(("Madgwick update_yaw", *stats_us(ns_y), None))
    rows.append(("Madgwick accel_L", *stats_us(ns_a), None))
    rows.append(("Madgwick predict+yaw+accel_L", *stats_us([a + b + c for a, b, c in zip(ns_p, ns_y, ns_a)]), "Madgwick"))

    f = Tdkf(accel_noise_density=5e-3, accel_bias_random_walk=1e-3)
    R = np.diag([1e-4, 2e-4, 1e-4])
    u = rng.normal(0.0, 0.05, (n_steps, 3))
    z = rng.normal(0.0, 0.01, (n_steps, 3))
    ns_p, ns_u = [], []
    for k in range(n_steps):
        t0 = time.perf_counter_ns()
        f.predict(0.005, u[k])
        t1 = time.perf_counter_ns()
        ns_p.append(t1 - t0)
        if k % 2:
            t1 = time.perf_counter_ns()
            f.update(z[k], R)
            ns_u.append(time.perf_counter_ns() - t1)
    rows.append(("TDKF predict", *stats_us(ns_p), "TDKF"))
    rows.append(("TDKF update", *stats_us(ns_u), None))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=2000)
    ap.add_argument("--steps", type=int, default=20000)
    args = ap.parse_args(argv)
    rows: list = []
    bench_pnp(args.poses, rows)
    bench_filters(args.steps, rows)
    print("\nPer-call cost vs the paper's Table II (Matlab, i7-10750H):")
    print(f"  {'block':30s} {'mean us':>8s} {'p99 us':>7s} {'paper us':>9s} {'paper/ours':>10s}")
    for name, mean, p99, key in rows:
        paper = f"{1e3 * PAPER_MS[key]:9.0f}" if key else f"{'':9s}"
        ratio = f"{1e3 * PAPER_MS[key] / mean:9.1f}x" if key else ""
        print(f"  {name:30s} {mean:8.1f} {p99:7.1f} {paper} {ratio:>10s}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
