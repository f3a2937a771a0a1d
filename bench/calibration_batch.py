"""The batch smoother's self-calibration on simulated recordings, with seeded calibration errors.

The front end runs once per recording (its raw NVBM centroids and the IMU are cached beside it
as ``frontend_cache.npz``); each case then feeds the batch smoother with a rig: the truth, the
truth with an ``[uncertainty]`` table, or the truth miscalibrated by seeded errors of the sizes
of issue 16 (focal 0.3 %, principal point 0.5 px, mount 0.15 deg, lever arm 3 mm, clock 1 ms,
each LED N(0, 2 mm) per axis) with the table declared. The centroids are undistorted with the
given rig's camera and the IMU put on its clock, as the runner does.

    .venv/bin/python bench/calibration_batch.py REC [REC ...] --seeds 1 2 3 [--cases exact declared mis mis-fixed]

Prints per case: mean per-axis position error (mm, % of the mean range), and the calibration
errors (focal %, R_CB deg, clock ms, principal point px, lever arm mm, map rms mm).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from nvbm.messages.camera import undistort_pixels
from nvbm.messages.rig import CameraImu, Landmark, Rig, Uncertainty

DECLARED = Uncertainty(focal_rel=0.003, principal_px=0.5, R_CB_deg=0.15, t_CB_m=0.003, time_offset_s=0.001)
LED_SIGMA_M = 0.003


def _rot(axis_angle: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(axis_angle).as_matrix()


def with_sigma(rig: Rig, sigma: float = LED_SIGMA_M) -> Rig:
    return replace(rig, landmarks=tuple(replace(lm, position_sigma_m=sigma) for lm in rig.landmarks))


def miscalibrate(rig: Rig, seed: int) -> Rig:
    """The rig with seeded errors of issue 16's sizes and the [uncertainty] table declared."""
    rng = np.random.default_rng(1000 + seed)
    s = lambda: rng.choice([-1.0, 1.0])  # noqa: E731
    cam = rig.camera
    f = 1.0 + 0.003 * s()
    cam = replace(cam, fx=cam.fx * f, fy=cam.fy * f, cx=cam.cx + 0.5 * s(), cy=cam.cy + 0.5 * s())
    ax = rng.normal(size=3)
    ax /= np.linalg.norm(ax)
    lv = rng.normal(size=3)
    lv *= 0.003 / np.linalg.norm(lv)
    ci = rig.camera_imu
    ci = CameraImu(_rot(math.radians(0.15) * ax) @ ci.R_CB, np.asarray(ci.t_CB) + lv, ci.time_offset_s + 0.001 * s())
    lms = tuple(Landmark(lm.id, lm.frequency_hz, np.asarray(lm.position) + rng.normal(0.0, 0.002, 3), LED_SIGMA_M)
                for lm in rig.landmarks)
    return replace(rig, camera=cam, camera_imu=ci, landmarks=lms, uncertainty=DECLARED)


def frontend_cache(rec_dir: Path) -> dict:
    """The recording's raw NVBM rows, IMU and ground truth (front end run once, cached)."""
    cache = rec_dir / "frontend_cache.npz"
    if cache.is_file():
        d = np.load(cache)
        return {k: d[k] for k in d.files}
    from nvbm.messages.recording import open_recording
    from nvbm.runner import compute_run

    rec = open_recording(rec_dir)
    run = compute_run(rec, estimators=())
    nv, _ = run.sink.rows()
    imu = rec.imu()
    gt = rec.groundtruth()
    d = {"nv_t": nv["t"], "nv_id": nv["landmark_id"].astype(np.int64), "nv_u": nv["u_px"], "nv_v": nv["v_px"],
         "imu_t": imu["t"], "imu_a": np.stack([imu[k] for k in ("ax", "ay", "az")], -1),
         "imu_w": np.stack([imu[k] for k in ("gx", "gy", "gz")], -1), "gt": gt}
    np.savez(cache, **d)
    return d


def run_batch(data: dict, rig: Rig, **config):
    """(estimates, smoother) of the batch smoother on the cached front-end output with ``rig``."""
    from nvbm.backend.smoother import BatchSmoother, SmootherConfig

    sm = BatchSmoother(rig, SmootherConfig(**config))
    off = rig.camera_imu.time_offset_s
    for t, a, w in zip(data["imu_t"] + off, data["imu_a"], data["imu_w"]):
        sm.add_imu(float(t), a, w)
    t = data["nv_t"]
    uv_raw = np.stack([data["nv_u"], data["nv_v"]], -1)
    uv = undistort_pixels(rig.camera, uv_raw)
    bounds = np.flatnonzero(np.diff(t)) + 1
    for s in np.split(np.arange(t.size), bounds):
        if s.size:
            sm.add_nvbm(float(t[s[0]]), data["nv_id"][s], uv[s])
    return sm.solve(), sm


def position_error(data: dict, est) -> tuple[float, float]:
    """(mean per-axis |error| averaged over the axes, m; the same as % of the mean range)."""
    from nvbm.evaluation.metrics import pose_metrics
    from nvbm.messages.events import estimates_to_poses
    from nvbm.runner import _smoother_rows

    m = pose_metrics(data["gt"], estimates_to_poses(_smoother_rows(est)))
    e = float(np.mean(m["position_mean_m"]))
    return e, 100.0 * e / float(np.mean(m["range_m"]))


def calibration_errors(cal, truth: Rig) -> dict:
    """Errors of a Calibration against the true rig."""
    cam, tc = cal.camera, truth.camera
    dR = cal.R_CB @ np.asarray(truth.camera_imu.R_CB).T
    ang = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(dR) - 1.0) / 2.0))))
    order = np.argsort(truth.landmark_ids)
    p_true = truth.landmark_positions[order]
    return {
        "focal_pct": 100.0 * (cam.fx / tc.fx - 1.0),
        "pp_px": float(np.hypot(cam.cx - tc.cx, cam.cy - tc.cy)),
        "R_CB_deg": ang,
        "t_CB_mm": 1e3 * float(np.linalg.norm(cal.t_CB - np.asarray(truth.camera_imu.t_CB))),
        "clock_ms": 1e3 * (cal.time_offset_s - truth.camera_imu.time_offset_s),
        "map_rms_mm": 1e3 * float(np.sqrt(np.mean((cal.landmark_positions - p_true) ** 2))),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recordings", nargs="+", type=Path)
    ap.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    ap.add_argument("--cases", nargs="+", default=["exact", "declared", "mis-fixed", "mis"])
    args = ap.parse_args(argv)
    from nvbm.messages.rig import load_rig

    for rec in args.recordings:
        data = frontend_cache(rec)
        truth = with_sigma(load_rig(rec / "rig.toml"))
        for case in args.cases:
            seeds = args.seeds if case.startswith("mis") else [None]
            for seed in seeds:
                if case == "exact":
                    rig, mode = truth, "fixed"
                elif case == "declared":
                    rig, mode = replace(truth, uncertainty=DECLARED), "online"
                else:
                    rig, mode = miscalibrate(truth, seed), ("fixed" if case == "mis-fixed" else "online")
                t0 = time.perf_counter()
                est, sm = run_batch(data, rig, calibration=mode)
                e, pct = position_error(data, est)
                errs = calibration_errors(sm.calibration(), truth)
                print(f"{rec.name} {case:9s} seed={seed} pos={1e3 * e:6.2f} mm {pct:6.4f} % "
                      + " ".join(f"{k}={v:+.3f}" for k, v in errs.items())
                      + f" obs={','.join(sm.calibration().observed)} ({time.perf_counter() - t0:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
