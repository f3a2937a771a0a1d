"""``nvbm calibrate``: batch self-calibration over a short flight.

The front end runs over the recording (or the part ``--start-s``/``--duration-s`` picks) as in
``nvbm run`` (:func:`nvbm.runner.compute_run`, front end alone); its NVBMs, undistorted with the
input rig as the runner does, and the IMU (camera clock) go into a :class:`BatchSmoother` with
``SmootherConfig(calibration="online")``, whose :meth:`~BatchSmoother.calibration` is the
estimate. The output folder (:mod:`messages.outdir`: a ``.nvbm`` marker of kind
``"calibration"``, ``--force``, built beside its final name and renamed into place, never
overlapping an input) gets:

- ``rig.toml``: the refined rig (``Calibration.apply(rig)``: the estimated values, their
  posterior sigmas as ``[uncertainty]``, ``gravity_direction_L`` when the tilt was estimated);
  ``nvbm run`` takes it as it is.
- ``report.json`` / ``report.md``: each calibrated parameter's correction, posterior and prior
  sigma; the reprojection residuals of the NVBM centroids at the smoother's poses with the input
  rig and with the refined one; a warning for each parameter the flight did not excite
  (:func:`excitation`), for each the smoother reports as unobserved (``Calibration.observed``),
  and for each it reports observed although the flight did not excite it (``doubtful``).
- ``calibration.png``: the residual histograms and the corrections / sigmas, in prior sigmas.

A rig without ``[uncertainty]`` is refused (:class:`CalibrateError`): nothing would be estimated
but the landmark map, and a refined rig identical to the input would look like a calibration.

Ctrl-C leaves the folder with ``report.json`` saying ``"status": "interrupted"`` and how far it
got, and no ``rig.toml``, ``report.md`` or plot.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from nvbm.messages.calibration import Calibration
from nvbm.messages.camera import project_camera_points, undistort_pixels
from nvbm.messages.errors import NvbmError
from nvbm.messages.outdir import StagedDir, atomic_write, check_disjoint
from nvbm.messages.outputs import json_default
from nvbm.messages.rig import Rig


#: Kind of the output folder's ``.nvbm`` marker.
KIND = "calibration"

#: The flight's errors are treated as independent over this long (s) when the excitation test
#: sums a parameter's signal over the flight (the centroids' errors are correlated over about a
#: second: SmootherConfig's ``sigma_px`` and ``landmark_memory_s`` say why).
INDEPENDENT_S = 1.0

#: Relative range change below which focal length and the map's scale are reported as traded
#: against each other (the IMU's metric displacement separates them only as the range changes).
MIN_RANGE_CHANGE_REL = 0.2


class CalibrateError(NvbmError):
    """``nvbm calibrate`` cannot calibrate this input (no ``[uncertainty]``, an empty window, ...)."""


# ----------------------------------------------------------------------------- a part of a recording


class _Window:
    """A recording source restricted to camera times ``[t0, t1]`` (events, IMU, ground truth)."""

    def __init__(self, source, t0: float, t1: float):
        self.source, self.t0, self.t1 = source, t0, t1
        off = source.rig.camera_imu.time_offset_s
        imu = source.imu()
        m = (imu["t"] + off >= t0 - 0.05) & (imu["t"] + off <= t1 + 0.05)
        self._imu = imu[m]
        gt = source.groundtruth()
        self._gt = None if gt is None else gt[(gt["t"] >= t0 - 0.05) & (gt["t"] <= t1 + 0.05)]

    path = property(lambda self: self.source.path)
    rig = property(lambda self: self.source.rig)

    def imu(self) -> np.ndarray:
        return self._imu

    def groundtruth(self) -> np.ndarray | None:
        return self._gt

    def duration_s(self) -> tuple[float, float]:
        return self.t0, self.t1

    def events(self, batch_events: int = 1_000_000) -> Iterator[np.ndarray]:
        for batch in self.source.events(batch_events=batch_events):
            t = batch["t"]
            if t.shape[0] and t[-1] < self.t0:
                continue
            if t.shape[0] and t[0] > self.t1:
                return
            yield batch[(t >= self.t0) & (t <= self.t1)]


def pick_window(source, start_s: float | None, duration_s: float | None):
    """``source`` or the part of it from ``start_s`` after its first event, ``duration_s`` long."""
    if start_s is None and duration_s is None:
        return source
    t_first, t_last = source.duration_s()
    t0 = t_first + (start_s or 0.0)
    if t0 >= t_last:
        raise CalibrateError(f"--start-s {start_s:g}: the recording's events span only {t_last - t_first:.3f} s; "
                             "expected a start inside it")
    t1 = t_last if duration_s is None else min(t_last, t0 + duration_s)
    return _Window(source, t0, t1)


# ----------------------------------------------------------------------------- the solve


def _windows(rig: Rig, nvbms: np.ndarray):
    """NVBM rows -> ``(t, ids, uv_raw, uv_undist)`` per window, as the runner feeds the smoothers."""
    out = []
    for t_w in np.unique(nvbms["t"]):
        m = nvbms["t"] == t_w
        raw = np.stack([nvbms["u_px"][m], nvbms["v_px"][m]], -1).astype(np.float64)
        out.append((float(t_w), nvbms["landmark_id"][m].astype(np.int64), raw, undistort_pixels(rig.camera, raw)))
    return out


@dataclass
class CalibrationRun:
    """What :func:`compute_calibration` computed, before anything is written."""

    rig: Rig  # the input rig
    refined: Rig  # cal.apply(rig)
    calibration: Calibration
    keyframes: list  # SmootherEstimate per keyframe (the smoother's poses)
    windows: list  # (t, ids, uv_raw, uv_undist) per NVBM window
    imu: np.ndarray  # IMU_DTYPE rows of the part used (IMU clock)
    t_span: tuple[float, float]
    report: dict = field(default_factory=dict)


@dataclass
class Progress:
    """How far a calibration got (the report of an interrupted one)."""

    stage: str = "frontend"
    t_done_s: float = 0.0
    total_s: float = 0.0
    iterations: int = 0
    wall0: float = field(default_factory=time.perf_counter)


def compute_calibration(source, *, smoother_overrides: dict | None = None,
                        progress: Callable[[float, float], None] | None = None,
                        solve_progress: Callable[[float, float], None] | None = None,
                        sofar: Progress | None = None) -> CalibrationRun:
    """Front end over ``source`` (a checked recording or a part of one), then the batch smoother with
    calibration online; no file written.

    ``progress(t_done_s, t_total_s)`` after each event batch; ``solve_progress(done, total)``
    after each Levenberg-Marquardt iteration (in solver runs: one, four with the clock offset).
    """
    from nvbm.backend.smoother import BatchSmoother, SmootherConfig, SmootherError

    from .runner import compute_run

    sofar = sofar or Progress()
    rig = source.rig
    t0, t1 = source.duration_s()
    sofar.total_s = t1 - t0

    def fe_progress(done: float, total: float) -> None:
        sofar.t_done_s = done
        if progress is not None:
            progress(done, total)

    run = compute_run(source, estimators=(), progress=fe_progress)
    nvbms, _ = run.frontend_outputs()
    windows = _windows(rig, nvbms)
    if not windows:
        raise CalibrateError(f"{source.path}: the front end identified no landmark in t = {t0:.3f}..{t1:.3f} s; "
                             "nothing to calibrate on")
    cfg = SmootherConfig(calibration="online", **(smoother_overrides or {}))
    batch = BatchSmoother(rig, cfg)
    imu = source.imu()
    off = rig.camera_imu.time_offset_s
    acc = np.stack([imu["ax"], imu["ay"], imu["az"]], -1)
    gyr = np.stack([imu["gx"], imu["gy"], imu["gz"]], -1)
    for j in range(imu.shape[0]):
        batch.add_imu(float(imu["t"][j]) + off, acc[j], gyr[j])
    for t, ids, _, uv in windows:
        batch.add_nvbm(t, ids, uv)
    sofar.stage = "solve"

    # The solve is one Levenberg-Marquardt run, or four with the clock offset's profile likelihood
    # (the smoother re-solves at -sigma, +sigma and the optimum): the bar covers them all.
    runs = 4 if rig.uncertainty.time_offset_s else 1
    run_no = {"k": 0, "last": 0}

    def it_progress(it: int, n: int, err: float) -> None:
        if it <= run_no["last"]:
            run_no["k"] = min(run_no["k"] + 1, runs - 1)
        run_no["last"] = it
        sofar.iterations += 1
        if solve_progress is not None:
            solve_progress(run_no["k"] + it / n, runs)

    wall_solve = time.perf_counter()
    try:
        keyframes = batch.solve(progress=it_progress)
    except SmootherError as exc:
        raise CalibrateError(f"{source.path} (t = {t0:.3f}..{t1:.3f} s): {exc}") from None
    wall_solve = time.perf_counter() - wall_solve
    try:
        cal = batch.calibration()
    except SmootherError as exc:
        raise CalibrateError(f"{source.path} (t = {t0:.3f}..{t1:.3f} s): {exc}") from None
    refined = cal.apply(rig)
    out = CalibrationRun(rig, refined, cal, keyframes, windows, imu, (t0, t1))
    out.report = _report(out, run, batch, cfg, wall_solve, time.perf_counter() - sofar.wall0)
    return out


# ----------------------------------------------------------------------------- residuals


def reprojection_residuals(rig: Rig, keyframes, windows) -> np.ndarray:
    """(N,) pixel distance between each NVBM centroid (raw) and its landmark projected with ``rig``
    (camera, distortion, R_CB, t_CB, landmark map) at the keyframe pose of its window."""
    at = {float(t): (ids, raw) for t, ids, raw, _ in windows}
    pos = {int(i): p for i, p in zip(rig.landmark_ids, rig.landmark_positions)}
    R_CB, t_CB = np.asarray(rig.camera_imu.R_CB), np.asarray(rig.camera_imu.t_CB)
    res = []
    for e in keyframes:
        w = at.get(float(e.t_s))
        if w is None:
            continue
        ids, raw = w
        keep = np.array([int(i) in pos for i in ids], bool)
        if not keep.any():
            continue
        X = np.stack([pos[int(i)] for i in ids[keep]])
        p_C = (X - e.p_LB) @ np.asarray(e.R_LB) @ R_CB.T + t_CB  # R_CB R_LB^T (X - p)
        uv = project_camera_points(rig.camera, p_C)
        res.append(np.linalg.norm(uv - raw[keep], axis=1))
    r = np.concatenate(res) if res else np.empty(0)
    return r[np.isfinite(r)]


def _residual_summary(r: np.ndarray) -> dict:
    if r.size == 0:
        return {"n": 0, "rms_px": None, "median_px": None, "p95_px": None}
    return {"n": int(r.size), "rms_px": float(np.sqrt(np.mean(r * r))), "median_px": float(np.median(r)),
            "p95_px": float(np.percentile(r, 95))}


# ----------------------------------------------------------------------------- parameters


def _rotvec_deg(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return np.degrees(Rotation.from_matrix(R).as_rotvec())


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def parameters(rig: Rig, cal: Calibration) -> list[dict]:
    """One row per calibrated scalar (a parameter the rig's ``[uncertainty]`` declares, sigma > 0):
    name, group (the ``[uncertainty]`` key), unit, input value, refined value (``None`` for the
    rotations, which have only a correction), correction,
    posterior and prior sigma (in the unit shown). Rotations are about the axes of C (``R_CB``:
    the rotation vector of ``R_new R_old^T``); the gravity tilt is the angle between the two
    directions."""
    prior, post = rig.uncertainty, cal.sigma
    c0, c1 = rig.camera, cal.camera
    rows: list[dict] = []

    def add(name, group, unit, v0, v1, s_post, s_prior, corr=None):
        rel = corr is not None  # a rotation: no absolute value to show, only the correction
        rows.append({"name": name, "group": group, "unit": unit, "input": None if rel else float(v0),
                     "refined": None if rel else float(v1),
                     "correction": float(v1 - v0 if corr is None else corr),
                     "sigma_posterior": None if s_post is None else float(s_post), "sigma_prior": float(s_prior)})

    def g(v, i=None):
        return None if v is None else (v if i is None else v[i])

    if prior.focal_rel:
        add("fx", "focal_rel", "px", c0.fx, c1.fx, _mul(g(post.focal_rel), c0.fx), prior.focal_rel * c0.fx)
        add("fy", "focal_rel", "px", c0.fy, c1.fy, _mul(g(post.focal_rel), c0.fy), prior.focal_rel * c0.fy)
    if prior.principal_px:
        add("cx", "principal_px", "px", c0.cx, c1.cx, g(post.principal_px), prior.principal_px)
        add("cy", "principal_px", "px", c0.cy, c1.cy, g(post.principal_px), prior.principal_px)
    if prior.distortion is not None:
        for i, n in enumerate(("k1", "k2", "p1", "p2", "k3")):
            if prior.distortion[i] > 0:
                add(n, "distortion", "", c0.distortion[i], c1.distortion[i], g(post.distortion, i), prior.distortion[i])
    if prior.R_CB_deg is not None:
        d = _rotvec_deg(np.asarray(cal.R_CB) @ np.asarray(rig.camera_imu.R_CB).T)
        for i, a in enumerate("xyz"):
            if prior.R_CB_deg[i] > 0:
                add(f"R_CB about C.{a}", "R_CB_deg", "deg", 0.0, d[i], g(post.R_CB_deg, i), prior.R_CB_deg[i], d[i])
    if prior.t_CB_m is not None:
        for i, a in enumerate("xyz"):
            if prior.t_CB_m[i] > 0:
                add(f"t_CB.{a}", "t_CB_m", "mm", 1e3 * rig.camera_imu.t_CB[i], 1e3 * cal.t_CB[i],
                    _mul(g(post.t_CB_m, i), 1e3), 1e3 * prior.t_CB_m[i])
    if prior.time_offset_s:
        add("time_offset", "time_offset_s", "ms", 1e3 * rig.camera_imu.time_offset_s, 1e3 * cal.time_offset_s,
            _mul(g(post.time_offset_s), 1e3), 1e3 * prior.time_offset_s)
    if prior.gravity_tilt_deg:
        g0 = np.asarray(rig.imu.gravity_direction_L, float)
        g1 = np.asarray(cal.gravity_direction_L, float)
        tilt = _angle_deg(g0, g1)
        add("gravity tilt", "gravity_tilt_deg", "deg", 0.0, tilt, g(post.gravity_tilt_deg), prior.gravity_tilt_deg, tilt)
    return rows


def _mul(v, k):
    return None if v is None else float(v) * k


def landmark_rows(rig: Rig, cal: Calibration) -> list[dict]:
    """Per landmark: id, correction (mm, 3), its norm, posterior sigma (mm, 3), prior sigma (mm)."""
    index = {int(i): n for n, i in enumerate(cal.landmark_ids)}
    rows = []
    for lm in rig.landmarks:
        n = index.get(int(lm.id))
        if n is None:
            continue
        d = 1e3 * (np.asarray(cal.landmark_positions[n]) - np.asarray(lm.position))
        s = None if cal.landmark_sigma_m is None else (1e3 * np.asarray(cal.landmark_sigma_m[n])).tolist()
        rows.append({"id": int(lm.id), "correction_mm": d.tolist(), "correction_norm_mm": float(np.linalg.norm(d)),
                     "sigma_posterior_mm": s, "sigma_prior_mm": 1e3 * lm.position_sigma_m})
    return rows


# ----------------------------------------------------------------------------- excitation


def excitation(rig: Rig, keyframes, windows, imu: np.ndarray, *, sigma_px: float, imu_noise_scale: float,
               bias_rw_scale: float) -> tuple[dict, list[dict]]:
    """Whether the flight excites each declared parameter, from the IMU and the smoother's poses.

    A parameter counts as excited when one prior sigma of it moves what is measured by one noise
    sigma, summed over the flight's independent stretches (``n = duration / INDEPENDENT_S``; the
    test is ``sqrt(n) * rms(signal) >= noise``):

    - clock offset: the landmarks' image speed x the offset (px) against ``sigma_px``; reported
      also as the equivalent rotation rate (image speed / f).
    - lever arm: the accelerometer difference between B and C, ``|alpha| + |omega|^2`` times the
      lever arm (m/s^2), against the accelerometer's noise (its density x ``imu_noise_scale``,
      over one second).
    - principal point: rotation about the optical axis (the image turns about the true centre)
      x the offset (px) against ``sigma_px``.
    - mount rotation, per axis of C: gravity constrains the two axes not along it (the
      accelerometer sees it in B, the landmarks in C); about the axis along gravity only the
      rotations about the other axes do (hand-eye): their attitude excursion x f (px).
    - distortion: the pixel shift of one prior sigma of the coefficient at the observed
      centroids (``f r^3``, ``f r^5``, ``f 3 r^2``, ... in normalised radius).
    - focal length: trades against the range (and the map's scale): the range must change by
      :data:`MIN_RANGE_CHANGE_REL` of its mean (a heuristic, not the sigma test).
    - gravity tilt: separates from the accelerometer bias only as the body turns: attitude
      excursion x g x the tilt (m/s^2) against the accelerometer's noise and bias drift.

    Returns:
        ``(stats, warnings)``: the flight's motion figures, and one ``{"parameter", "message",
        "signal", "needed"}`` per parameter not excited.
    """
    from scipy.spatial.transform import Rotation

    prior = rig.uncertainty
    cam = rig.camera
    f = 0.5 * (cam.fx + cam.fy)
    R_CB = np.asarray(rig.camera_imu.R_CB)
    t = np.array([e.t_s for e in keyframes])
    R_LB = np.stack([np.asarray(e.R_LB) for e in keyframes])
    p_LB = np.stack([np.asarray(e.p_LB) for e in keyframes])
    duration = float(t[-1] - t[0]) if t.size > 1 else 0.0
    n_ind = max(duration / INDEPENDENT_S, 1.0)
    root_n = math.sqrt(n_ind)
    stats: dict = {"duration_s": duration, "keyframes": int(t.size)}
    warnings: list[dict] = []

    def warn(param, message, signal, needed):
        warnings.append({"parameter": param, "message": message, "signal": float(signal), "needed": float(needed)})

    # IMU: rates smoothed over 50 ms (motor vibration is not the flight's rotation)
    if imu.shape[0] > 3:
        ti = imu["t"]
        w = np.stack([imu["gx"], imu["gy"], imu["gz"]], -1)
        dt = float(np.median(np.diff(ti)))
        k = max(1, int(round(0.05 / dt)))
        ker = np.ones(k) / k
        ws = np.stack([np.convolve(w[:, a], ker, mode="valid") for a in range(3)], -1)
        alpha = np.gradient(ws, dt, axis=0)
        rate = np.linalg.norm(ws, axis=1)
        acc_ang = np.linalg.norm(alpha, axis=1)
    else:
        rate = acc_ang = np.zeros(1)
    stats["rotation_rate_deg_s"] = {"rms": float(np.degrees(np.sqrt(np.mean(rate ** 2)))),
                                    "max": float(np.degrees(rate.max()))}
    stats["angular_acceleration_rad_s2"] = {"rms": float(np.sqrt(np.mean(acc_ang ** 2))), "max": float(acc_ang.max())}

    # the landmarks' image speed at the smoother's poses (undistorted px)
    X = rig.landmark_positions
    p_C = np.einsum("nji,nmj->nmi", R_LB, X[None] - p_LB[:, None]) @ R_CB.T + rig.camera_imu.t_CB
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = f * p_C[..., :2] / p_C[..., 2:3]
    speed = np.linalg.norm(np.gradient(uv, t, axis=0), axis=2) if t.size > 2 else np.zeros((1, 1))
    speed = speed[np.isfinite(speed)]
    speed_rms = float(np.sqrt(np.mean(speed ** 2))) if speed.size else 0.0
    stats["image_speed_px_s"] = {"rms": speed_rms, "max": float(speed.max()) if speed.size else 0.0}
    rng = np.linalg.norm(X.mean(0)[None] - (p_LB + np.einsum("nij,j->ni", R_LB, -R_CB.T @ rig.camera_imu.t_CB)), axis=1)
    stats["range_m"] = {"min": float(rng.min()), "max": float(rng.max()), "mean": float(rng.mean())}

    # attitude excursion about each axis of C (rotation vectors from the mean attitude)
    rot = Rotation.from_matrix(R_LB)
    mean = rot.mean()
    rv_B = (mean.inv() * rot).as_rotvec()  # body frame
    rv_C = rv_B @ R_CB.T
    exc_C = np.sqrt(np.mean(rv_C ** 2, axis=0))  # rms excursion per C axis, rad
    att_rms = float(np.sqrt(np.mean(np.sum(rv_B ** 2, axis=1))))
    stats["attitude_excursion_deg"] = {"about_C": np.degrees(exc_C).tolist(), "total_rms": math.degrees(att_rms)}
    g_C = (R_CB @ mean.as_matrix().T @ np.asarray(rig.imu.gravity_direction_L, float))

    noise_a = rig.imu.accel_noise_density * imu_noise_scale / math.sqrt(max(duration, 1.0))

    if prior.time_offset_s:
        need = sigma_px / (prior.time_offset_s * root_n)  # px/s
        if speed_rms < need:
            rr = stats["rotation_rate_deg_s"]
            warn("time_offset_s",
                 f"clock offset: the landmarks moved only {speed_rms:.0f} px/s RMS in the image (rotation "
                 f"{rr['rms']:.0f} deg/s RMS, max {rr['max']:.0f}); needs ~{need:.0f} px/s RMS, about "
                 f"{math.degrees(need / f):.0f} deg/s RMS of rotation, for a {1e3 * prior.time_offset_s:g} ms prior "
                 "sigma", speed_rms, need)
    if prior.t_CB_m is not None and np.max(prior.t_CB_m) > 0:
        s_t = float(np.max(prior.t_CB_m))
        sig = (stats["angular_acceleration_rad_s2"]["rms"] + np.sqrt(np.mean(rate ** 4))) * s_t
        need_alpha = noise_a / (s_t * root_n)
        if sig * root_n < noise_a:
            warn("t_CB_m", f"lever arm: angular acceleration too small ({stats['angular_acceleration_rad_s2']['rms']:.2f} "
                           f"rad/s^2 RMS, max {stats['angular_acceleration_rad_s2']['max']:.2f}); needs ~{need_alpha:.2f} "
                           f"rad/s^2 RMS for a {1e3 * s_t:g} mm prior sigma to show above the accelerometer's noise",
                 sig / s_t, need_alpha)
    if prior.principal_px:
        sig = exc_C[2] * prior.principal_px
        need = sigma_px / root_n
        if sig < need:
            warn("principal_px", f"principal point: the flight turned only {math.degrees(exc_C[2]):.1f} deg RMS about the "
                                 f"optical axis; needs ~{math.degrees(need / prior.principal_px):.0f} deg to separate a "
                                 f"{prior.principal_px:g} px offset from the mount's rotation", math.degrees(exc_C[2]),
                 math.degrees(need / prior.principal_px))
    if prior.R_CB_deg is not None:
        for i, a in enumerate("xyz"):
            s_r = math.radians(prior.R_CB_deg[i])
            if s_r <= 0 or abs(g_C[i]) < 0.9:  # not along gravity: the accelerometer observes it
                continue
            other = math.sqrt(sum(exc_C[j] ** 2 for j in range(3) if j != i))
            need = sigma_px / (f * s_r * root_n)  # rad of excursion
            if other < need:
                warn("R_CB_deg", f"mount rotation about C.{a} (along gravity): the flight turned only "
                                 f"{math.degrees(other):.1f} deg RMS about the other axes; needs ~{math.degrees(need):.1f} "
                                 f"deg for a {prior.R_CB_deg[i]:g} deg prior sigma", math.degrees(other), math.degrees(need))
    if prior.distortion is not None and any(s > 0 for s in prior.distortion):
        raw = np.concatenate([w[3] for w in windows])
        xy = (raw - [cam.cx, cam.cy]) / [cam.fx, cam.fy]
        r2 = np.sum(xy * xy, axis=1)
        stats["centroid_radius_norm"] = {"rms": float(np.sqrt(r2.mean())), "max": float(np.sqrt(r2.max()))}
        shape = {"k1": r2 ** 1.5, "k2": r2 ** 2.5, "p1": 3 * r2, "p2": 3 * r2, "k3": r2 ** 3.5}
        for i, n in enumerate(("k1", "k2", "p1", "p2", "k3")):
            s_d = prior.distortion[i]
            if s_d <= 0:
                continue
            sig = f * s_d * float(np.sqrt(np.mean(shape[n] ** 2)))
            need = sigma_px / root_n
            if sig < need:
                warn("distortion", f"distortion {n}: the landmarks stayed within {stats['centroid_radius_norm']['max']:.2f} "
                                   f"of the focal length from the image centre, where a {s_d:g} prior sigma moves them only "
                                   f"{sig:.2f} px RMS; needs ~{need:.2f} px (landmarks nearer the image's edges)", sig, need)
    if prior.focal_rel:
        r = stats["range_m"]
        change = (r["max"] - r["min"]) / r["mean"] if r["mean"] > 0 else 0.0
        if change < MIN_RANGE_CHANGE_REL:
            warn("focal_rel", f"focal length vs map scale: range varied only {r['min']:.2f}..{r['max']:.2f} m "
                              f"({100 * change:.0f} % of its mean); needs ~{100 * MIN_RANGE_CHANGE_REL:.0f} % to separate "
                              "the focal length from the range", change, MIN_RANGE_CHANGE_REL)
    if prior.gravity_tilt_deg:
        s_g = math.radians(prior.gravity_tilt_deg) * rig.imu.gravity
        drift = rig.imu.accel_random_walk * bias_rw_scale * math.sqrt(max(duration, 1.0))
        noise = math.hypot(noise_a, drift)
        need = noise / s_g  # rad of attitude excursion
        if att_rms < need:
            warn("gravity_tilt_deg", f"gravity tilt: the attitude varied only {math.degrees(att_rms):.1f} deg RMS; needs "
                                     f"~{math.degrees(need):.1f} deg to separate a {prior.gravity_tilt_deg:g} deg tilt from "
                                     "the accelerometer's bias", math.degrees(att_rms), math.degrees(need))
    return stats, warnings


# ----------------------------------------------------------------------------- report


_GROUP_NAMES = {"focal_rel": "focal length", "principal_px": "principal point", "distortion": "distortion",
                "R_CB_deg": "mount rotation R_CB", "t_CB_m": "lever arm t_CB", "time_offset_s": "clock offset",
                "gravity_tilt_deg": "gravity tilt", "landmarks": "landmark map"}


def _report(c: CalibrationRun, run, batch, cfg, wall_solve: float, wall: float) -> dict:
    rig, cal = c.rig, c.calibration
    before = reprojection_residuals(rig, c.keyframes, c.windows)
    after = reprojection_residuals(c.refined, c.keyframes, c.windows)
    stats, warnings = excitation(rig, c.keyframes, c.windows, c.imu, sigma_px=cfg.sigma_px,
                                 imu_noise_scale=cfg.imu_noise_scale, bias_rw_scale=cfg.bias_rw_scale)
    declared = [n for n in rig.uncertainty.FIELDS if _declared(rig.uncertainty, n)] + ["landmarks"]
    unobserved = [n for n in declared if n not in cal.observed]
    # the smoother's posterior says "observed" where the motion says "not excited": a sigma the
    # flight cannot have earned (correlated centroid errors, a prior-dominated profile) -- say so
    doubtful = sorted({w["parameter"] for w in warnings} & set(cal.observed))
    return {
        "status": "complete",
        "recording": str(run.report.get("recording")),
        "rig": rig.source,
        "t_span_s": list(c.t_span),
        "keyframes": len(c.keyframes),
        "nvbm_windows": len(c.windows),
        "smoother": {k: v for k, v in batch.stats.items() if isinstance(v, (int, float, str))},
        "wall_s": wall,
        "solve_s": wall_solve,
        "frontend": run.report.get("frontend"),
        "parameters": parameters(rig, cal),
        "landmarks": landmark_rows(rig, cal),
        "residuals": {"before": _residual_summary(before), "after": _residual_summary(after),
                      "at": "the calibrated smoother's keyframe poses; raw centroids vs the landmarks projected "
                            "with the input rig (before) and the refined rig (after)"},
        "excitation": stats,
        "warnings": warnings,
        "declared": declared,
        "observed": list(cal.observed),
        "unobserved": unobserved,
        "doubtful": doubtful,
        "calibration": cal.to_dict(),
        "_residuals_px": {"before": before, "after": after},  # for the plot; dropped from report.json
    }


def _declared(u, name: str) -> bool:
    v = getattr(u, name)
    return v is not None and bool(np.any(np.asarray(v) > 0))


def _fmt(v, nd=4) -> str:
    return "—" if v is None else f"{v:.{nd}g}"


def report_md(rep: dict) -> str:
    """``report.md``: the corrections, residuals and warnings of ``report.json`` as text."""
    lines = [f"# nvbm calibrate: {rep['recording']}", "",
             f"rig: `{rep['rig']}`, t = {rep['t_span_s'][0]:.3f}..{rep['t_span_s'][1]:.3f} s, "
             f"{rep['keyframes']} keyframes, {rep['smoother'].get('iterations', 0)} iterations, "
             f"{rep['wall_s']:.1f} s", ""]
    lines += ["## Parameters", "", "| parameter | unit | input | refined | correction | posterior σ | prior σ |",
              "|---|---|---|---|---|---|---|"]
    for p in rep["parameters"]:
        lines.append(f"| {p['name']} | {p['unit']} | {_fmt(p['input'], 7)} | {_fmt(p['refined'], 7)} | "
                     f"{p['correction']:+.4g} | {_fmt(p['sigma_posterior'])} | {_fmt(p['sigma_prior'])} |")
    if rep["landmarks"]:
        lines += ["", "| landmark | correction (mm) | posterior σ (mm) | prior σ (mm) |", "|---|---|---|---|"]
        for lm in rep["landmarks"]:
            s = lm["sigma_posterior_mm"]
            lines.append(f"| {lm['id']} | {', '.join(f'{x:+.2f}' for x in lm['correction_mm'])} | "
                         f"{'—' if s is None else ', '.join(f'{x:.2f}' for x in s)} | {lm['sigma_prior_mm']:.2f} |")
    b, a = rep["residuals"]["before"], rep["residuals"]["after"]
    lines += ["", "## Reprojection residuals", "", f"At {rep['residuals']['at']}.", "",
              "| rig | centroids | RMS (px) | median (px) | 95 % (px) |", "|---|---|---|---|---|",
              f"| input | {b['n']} | {_fmt(b['rms_px'])} | {_fmt(b['median_px'])} | {_fmt(b['p95_px'])} |",
              f"| refined | {a['n']} | {_fmt(a['rms_px'])} | {_fmt(a['median_px'])} | {_fmt(a['p95_px'])} |", ""]
    lines += ["## Warnings", ""]
    ws = [w["message"] for w in rep["warnings"]]
    ws += [f"{_GROUP_NAMES.get(n, n)}: the smoother reports it unobserved (it stayed at its prior)"
           for n in rep["unobserved"]]
    ws += [f"{_GROUP_NAMES.get(n, n)}: the smoother reports it observed, but the flight did not excite it (above): "
           "its posterior sigma is likely optimistic; calibrate on a flight that does" for n in rep["doubtful"]]
    lines += [f"- {w}" for w in ws] if ws else ["none"]
    e = rep["excitation"]
    lines += ["", "## The flight", "",
              f"- rotation rate: {e['rotation_rate_deg_s']['rms']:.1f} deg/s RMS, max {e['rotation_rate_deg_s']['max']:.1f}",
              f"- angular acceleration: {e['angular_acceleration_rad_s2']['rms']:.2f} rad/s² RMS, "
              f"max {e['angular_acceleration_rad_s2']['max']:.2f}",
              f"- image speed of the landmarks: {e['image_speed_px_s']['rms']:.0f} px/s RMS",
              f"- range: {e['range_m']['min']:.2f}..{e['range_m']['max']:.2f} m",
              f"- attitude excursion: {e['attitude_excursion_deg']['total_rms']:.1f} deg RMS"]
    if rep.get("plot"):
        lines += ["", f"![residuals and corrections]({rep['plot']})"]
    return "\n".join(lines) + "\n"


def plot(rep: dict, path: Path) -> Path:
    """``calibration.png``: residual histograms (input vs refined rig) and each parameter's correction
    with its posterior sigma, both in prior sigmas."""
    from nvbm.evaluation.plots import _plt

    plt = _plt()
    res = rep["_residuals_px"]
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 4.5))
    allr = np.concatenate([res["before"], res["after"]]) if res["before"].size + res["after"].size else np.zeros(1)
    hi = max(float(np.percentile(allr, 99)), 1e-3)
    bins = np.linspace(0, hi, 60)
    ax0.hist(res["before"], bins=bins, alpha=0.6, label=f"input rig (RMS {_fmt(rep['residuals']['before']['rms_px'], 3)} px)")
    ax0.hist(res["after"], bins=bins, alpha=0.6, label=f"refined rig (RMS {_fmt(rep['residuals']['after']['rms_px'], 3)} px)")
    ax0.set_xlabel("reprojection residual (px)"), ax0.set_ylabel("centroids"), ax0.legend(fontsize=8)
    ax0.grid(alpha=0.3)
    ax0.set_title("NVBM centroids at the smoother's poses")
    ps = rep["parameters"]
    if ps:
        y = np.arange(len(ps))
        corr = [p["correction"] / p["sigma_prior"] for p in ps]
        post = [(p["sigma_posterior"] if p["sigma_posterior"] is not None else p["sigma_prior"]) / p["sigma_prior"]
                for p in ps]
        ax1.barh(y, corr, xerr=post, color="tab:blue", alpha=0.7, ecolor="k", capsize=3,
                 label="correction ± posterior σ")
        ax1.set_yticks(y, [p["name"] for p in ps], fontsize=8)
        ax1.axvline(-1, color="0.5", ls=":"), ax1.axvline(1, color="0.5", ls=":")
        ax1.invert_yaxis(), ax1.legend(fontsize=8), ax1.grid(alpha=0.3, axis="x")
    ax1.set_xlabel("in prior sigmas (dotted: ±1 prior σ)")
    ax1.set_title("Corrections")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------- the command's work


def calibrate(source, out_dir: str | Path, *, start_s: float | None = None, duration_s: float | None = None,
              allow_gaps: bool = False, overwrite: bool = False, plots: bool = True,
              smoother_overrides: dict | None = None,
              progress: Callable[[float, float], None] | None = None,
              solve_progress: Callable[[float, float], None] | None = None) -> tuple[Path, dict]:
    """Calibrate over ``source`` (an opened recording; its rig is the one refined) into ``out_dir``.

    Returns ``(final folder, report dict)``.

    Raises:
        CalibrateError: the rig declares no ``[uncertainty]``; the window is empty; no landmark.
        OutputError: ``out_dir`` may not be written (see :mod:`messages.outdir`).
        KeyboardInterrupt: after the interrupted folder is in place (its message says where).
    """
    from nvbm.messages.validate import check_for_run

    rig = source.rig
    if not rig.uncertainty.declared:
        raise CalibrateError(
            f"{rig.source}: the rig declares no [uncertainty] table, so nothing would be calibrated; add one "
            "with the 1-sigma of what to estimate, e.g. [uncertainty] focal_rel = 0.003, R_CB_deg = 0.15, "
            "time_offset_s = 0.001 (DESIGN 'Calibration')")
    out_dir = Path(out_dir)
    rig_file = Path(rig.source)
    check_disjoint([source.path, rig_file if rig_file.is_file() else None], [out_dir])
    rec = check_for_run(source, ("batch",), allow_gaps=allow_gaps)
    part = pick_window(rec, start_s, duration_s)
    sofar = Progress()
    with StagedDir(out_dir, kind=KIND, force=overwrite) as stage:
        try:
            c = compute_calibration(part, smoother_overrides=smoother_overrides, progress=progress,
                                    solve_progress=solve_progress, sofar=sofar)
            rep = c.report
            write_calibration(c, stage.path, plots=plots)
        except KeyboardInterrupt:
            _write_interrupted(stage.path, source, sofar)
            final = stage.commit()
            raise KeyboardInterrupt(f'the calibration so far is in {final} (report.json: "status": '
                                    '"interrupted"; no rig.toml)') from None
        final = stage.commit()
    rep = {k: v for k, v in rep.items() if not k.startswith("_")}
    return final, rep


def write_calibration(c: CalibrationRun, out_dir: Path, *, plots: bool = True) -> dict[str, Path]:
    """Write rig.toml, report.json, report.md (and calibration.png) into ``out_dir``."""
    files = {}
    rep = c.report
    if plots:
        files["plot"] = plot(rep, out_dir / "calibration.png")
        rep["plot"] = "calibration.png"
    with atomic_write(out_dir / "rig.toml") as fh:
        fh.write(f"# refined by nvbm calibrate from {c.rig.source}\n" + c.refined.to_toml())
    files["rig"] = out_dir / "rig.toml"
    body = {k: v for k, v in rep.items() if not k.startswith("_")}
    with atomic_write(out_dir / "report.json") as fh:
        fh.write(json.dumps(body, indent=2, default=json_default) + "\n")
    files["report"] = out_dir / "report.json"
    with atomic_write(out_dir / "report.md") as fh:
        fh.write(report_md(rep))
    files["report_md"] = out_dir / "report.md"
    return files


def _write_interrupted(out_dir: Path, source, sofar: Progress) -> None:
    for name in ("rig.toml", "report.md", "calibration.png"):
        (out_dir / name).unlink(missing_ok=True)
    report = {"status": "interrupted", "recording": str(source.path), "rig": source.rig.source,
              "stage": sofar.stage, "duration_s": sofar.total_s, "processed_s": sofar.t_done_s,
              "iterations": sofar.iterations, "wall_s": time.perf_counter() - sofar.wall0}
    with atomic_write(out_dir / "report.json") as fh:
        fh.write(json.dumps(report, indent=2, default=json_default) + "\n")
