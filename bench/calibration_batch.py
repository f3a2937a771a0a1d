"""The batch smoother's self-calibration on simulated recordings, with seeded calibration errors.

The front end runs once per recording (its raw NVBM centroids and the IMU are cached beside it
as ``frontend_cache.npz``); each case then feeds the batch smoother with a rig: the truth, the
truth with an ``[uncertainty]`` table, or the truth miscalibrated by seeded errors of the sizes
of issue 16 (focal 0.3 %, principal point 0.5 px, mount 0.15 deg, lever arm 3 mm, clock 1 ms,
each LED N(0, 2 mm) per axis) with the table declared. The centroids are undistorted with the
given rig's camera and the IMU put on its clock, as the runner does.

    .venv/bin/python bench/calibration_batch.py REC [REC ...] --seeds 1 2 3 [--cases exact declared mis mis-fixed]
        [--only focal pp mount lever clock leds] [--floor] [--single-stage] [--focal on|off] [--correlation-s S]
        [--imu-noise-scale K] [--rig-sigma]

Prints per case: mean per-axis position error (mm, % of the mean range), and the calibration
errors (focal %, R_CB deg, clock ms, principal point px, lever arm mm, map rms mm, map shape mm:
rms after the best similarity), and where the position error lies (:func:`error_split`: its
mean along the line of sight as % of range -- the focal length's signature -- and what is left
after removing the estimated map's frame error; the focal length's posterior sigma). ``--only``: the mis cases get only these errors (an error budget,
one at a time; the draws are the same as all at once). ``--floor``: per seed, the survey's shape
error and the position error its frame error alone implies along the flight (the best rigid or
similarity transform of the true LEDs onto the surveyed ones, 6-DOF or yaw-only, applied to the
true trajectory): what an estimator that learns the map's shape perfectly still has.
``--single-stage``, ``--focal``, ``--correlation-s``: the batch form's one-graph calibration,
``ESTIMATE_FOCAL``, ``MAP_CORRELATION_S``, for comparison; ``--imu-noise-scale``: the smoother's
``imu_noise_scale`` (the IMU's information on metric scale, hence on the focal length);
``--rig-sigma``: the recording's own LED sigmas instead of 3 mm.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from nvbm.backend.smoother.calibration import align_points, map_shape_error as shape_error
from nvbm.messages.camera import undistort_pixels
from nvbm.messages.rig import CameraImu, Landmark, Rig, Uncertainty

DECLARED = Uncertainty(focal_rel=0.003, principal_px=0.5, R_CB_deg=0.15, t_CB_m=0.003, time_offset_s=0.001)
LED_SIGMA_M = 0.003


def _rot(axis_angle: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(axis_angle).as_matrix()


def with_sigma(rig: Rig, sigma: float = LED_SIGMA_M) -> Rig:
    return replace(rig, landmarks=tuple(replace(lm, position_sigma_m=sigma) for lm in rig.landmarks))


#: The error components of :func:`miscalibrate`.
COMPONENTS = ("focal", "pp", "mount", "lever", "clock", "leds")


def miscalibrate(rig: Rig, seed: int, only: tuple[str, ...] = COMPONENTS) -> Rig:
    """The rig with seeded errors of issue 16's sizes and the [uncertainty] table declared.

    ``only``: the components (:data:`COMPONENTS`) that get their error; the others stay true. The
    draws do not depend on ``only``: a component's error is the same alone as with all at once.
    """
    bad = set(only) - set(COMPONENTS)
    if bad:
        raise ValueError(f"miscalibrate: unknown components {sorted(bad)}, expected some of {COMPONENTS}")
    rng = np.random.default_rng(1000 + seed)
    s = lambda: rng.choice([-1.0, 1.0])  # noqa: E731
    on = lambda name: 1.0 if name in only else 0.0  # noqa: E731
    cam = rig.camera
    f = 1.0 + 0.003 * s() * on("focal")
    cx, cy = 0.5 * s() * on("pp"), 0.5 * s() * on("pp")
    cam = replace(cam, fx=cam.fx * f, fy=cam.fy * f, cx=cam.cx + cx, cy=cam.cy + cy)
    ax = rng.normal(size=3)
    ax /= np.linalg.norm(ax)
    lv = rng.normal(size=3)
    lv *= 0.003 / np.linalg.norm(lv) * on("lever")
    ci = rig.camera_imu
    ci = CameraImu(_rot(math.radians(0.15) * on("mount") * ax) @ ci.R_CB, np.asarray(ci.t_CB) + lv,
                   ci.time_offset_s + 0.001 * s() * on("clock"))
    lms = tuple(Landmark(lm.id, lm.frequency_hz,
                         np.asarray(lm.position) + rng.normal(0.0, 0.002, 3) * on("leds"), LED_SIGMA_M)
                for lm in rig.landmarks)
    return replace(rig, camera=cam, camera_imu=ci, landmarks=lms, uncertainty=DECLARED)


def frame_floor(data: dict, truth: Rig, survey: Rig, *, scale: bool, yaw_only: bool) -> float:
    """Mean per-axis position error (m) that the survey's frame error alone implies: the
    estimator with the map's shape learned perfectly places it where it best fits the survey
    (``align_points`` of the true LEDs onto the surveyed ones), and the trajectory moves with it."""
    o = np.argsort(truth.landmark_ids)
    s, R, t = align_points(truth.landmark_positions[o], survey.landmark_positions[np.argsort(survey.landmark_ids)],
                           scale=scale, yaw_only=yaw_only)
    gt = data["gt"]
    keep = gt["t"] >= gt["t"][0] + 1.0  # as position_error: after the first second
    p = np.stack([gt["px"], gt["py"], gt["pz"]], -1)[keep]
    return float(np.mean(np.abs(p @ R.T * s + t - p)))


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


def error_split(data: dict, est, cal, truth: Rig) -> dict:
    """Where the position error lies: ``radial_pct`` -- the mean error along the line of sight
    from L's origin, as % of range (a focal-length error is a range bias: ``r ∝ f`` for a given
    image); ``map_aligned_mm`` -- the mean per-axis error after moving the estimate by the rigid
    transform that best maps the estimated map onto the true one (what is left without the map's
    frame error, which the survey sets); ``map_vs_survey_mdeg`` -- the rotation between the
    estimated map and the survey it was given (the map's gauge follows the survey when ~0)."""
    te = np.array([e.t_s for e in est])
    pe = np.array([e.p_LB for e in est])
    gt = data["gt"]
    keep = te >= gt["t"][0] + 1.0  # as position_error: after the first second
    te, pe = te[keep], pe[keep]
    pg = np.stack([np.interp(te, gt["t"], gt[k]) for k in ("px", "py", "pz")], -1)
    r = np.linalg.norm(pg, axis=1)
    d = pe - pg
    o = np.argsort(truth.landmark_ids)
    _, R, t = align_points(cal.landmark_positions, truth.landmark_positions[o], scale=False)
    return {"radial_pct": 100.0 * float(np.mean(np.sum(d * pg, 1) / r ** 2)),
            "map_aligned_mm": 1e3 * float(np.mean(np.abs(pe @ R.T + t - pg)))}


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
        "map_shape_mm": 1e3 * shape_error(cal.landmark_positions, p_true),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recordings", nargs="+", type=Path)
    ap.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    ap.add_argument("--cases", nargs="*", default=["exact", "declared", "mis-fixed", "mis"])
    ap.add_argument("--only", nargs="+", default=list(COMPONENTS), choices=COMPONENTS,
                    help="the error components of the mis cases (default: all at once)")
    ap.add_argument("--floor", action="store_true",
                    help="per seed, the survey's frame-error floor and its shape error")
    ap.add_argument("--single-stage", action="store_true",
                    help="the batch form's one-graph calibration (MAP_TWO_STAGE off), for comparison")
    ap.add_argument("--focal", choices=("on", "off"), help="override calibration.ESTIMATE_FOCAL")
    ap.add_argument("--correlation-s", type=float, help="override calibration.MAP_CORRELATION_S")
    ap.add_argument("--imu-noise-scale", type=float, help="override SmootherConfig.imu_noise_scale")
    ap.add_argument("--rig-sigma", action="store_true", help="keep the recording's LED sigmas (default 3 mm)")
    args = ap.parse_args(argv)
    from nvbm.backend.smoother import batch, calibration

    if args.focal is not None:
        calibration.ESTIMATE_FOCAL = args.focal == "on"
    from nvbm.messages.rig import load_rig

    batch.MAP_TWO_STAGE = not args.single_stage
    if args.correlation_s is not None:
        batch.MAP_CORRELATION_S = args.correlation_s

    for rec in args.recordings:
        data = frontend_cache(rec)
        truth = load_rig(rec / "rig.toml") if args.rig_sigma else with_sigma(load_rig(rec / "rig.toml"))
        if args.floor:
            o = np.argsort(truth.landmark_ids)
            for seed in args.seeds:
                survey = miscalibrate(truth, seed, ("leds",))
                r = np.linalg.norm(np.stack([data["gt"][k] for k in ("px", "py", "pz")], -1), axis=1)
                rng_m = 0.5 * float(r.min() + r.max())  # as position_error: the mean of the range's ends
                fl = {f"{'sim' if sc else 'rigid'}{'-yaw' if yo else '-6dof'}": frame_floor(data, truth, survey, scale=sc, yaw_only=yo)
                      for sc in (False, True) for yo in (False, True)}
                print(f"{rec.name} floor seed={seed} survey_shape={1e3 * shape_error(survey.landmark_positions[o], truth.landmark_positions[o]):.3f} mm "
                      + " ".join(f"{k}={1e3 * v:.3f}mm/{100 * v / rng_m:.4f}%" for k, v in fl.items()), flush=True)
        for case in args.cases:
            seeds = args.seeds if case.startswith("mis") else [None]
            for seed in seeds:
                if case == "exact":
                    rig, mode = truth, "fixed"
                elif case == "declared":
                    rig, mode = replace(truth, uncertainty=DECLARED), "online"
                else:
                    rig, mode = miscalibrate(truth, seed, tuple(args.only)), ("fixed" if case == "mis-fixed" else "online")
                t0 = time.perf_counter()
                extra = {} if args.imu_noise_scale is None else {"imu_noise_scale": args.imu_noise_scale}
                est, sm = run_batch(data, rig, calibration=mode, **extra)
                e, pct = position_error(data, est)
                cal = sm.calibration()
                errs = calibration_errors(cal, truth)
                errs.update(error_split(data, est, cal, truth))
                if cal.sigma.focal_rel is not None:
                    errs["focal_sigma_pct"] = 100.0 * float(cal.sigma.focal_rel)
                print(f"{rec.name} {case:9s} seed={seed} pos={1e3 * e:6.2f} mm {pct:6.4f} % "
                      + " ".join(f"{k}={v:+.3f}" for k, v in errs.items())
                      + f" obs={','.join(sm.calibration().observed)} ({time.perf_counter() - t0:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
