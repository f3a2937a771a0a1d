"""Seeded calibration errors: the rig a real calibration gives, drawn from declared 1-sigma priors.

:func:`miscalibrate` takes the true rig (what the simulation runs on) and returns the rig a user
would write after calibrating it (``rig.toml``) together with the errors it drew (written minus
true, JSON-friendly, units in the key names). The simulation itself always runs on the truth;
``nvbm sim --miscalibrate`` writes the drawn rig as ``rig.toml`` and the truth, with the same
``[uncertainty]`` table and landmark sigmas (:func:`declared_truth`), as ``rig_true.toml``.

Draws, each a standard normal ``e`` times the declared sigma times ``scale``:

- focal length: fx and fy scaled by **one common factor** ``1 + e * focal_rel`` (a focal-length
  error with square pixels; the pixel aspect ratio of a real sensor is known far better);
- principal point: ``cx + e * principal_px``, ``cy + e' * principal_px`` (independent);
- distortion: ``k_i + e_i * sigma_i`` per coefficient (a zero sigma keeps one exact);
- camera mount: ``R_CB <- Exp(e) R_CB`` with ``e`` a rotation vector in C's axes, per-axis sigma
  ``R_CB_deg``;
- lever arm: ``t_CB + e * t_CB_m`` per axis; clock: ``time_offset_s + e * time_offset_s``;
- landmark map: every position ``+ e * sigma`` per axis, ``sigma`` the landmark's
  ``position_sigma_m`` (the declared survey);
- gravity: no draw. When ``gravity_tilt_deg`` is declared the written rig says level (straight
  down, what a rig says before the tilt is known); the truth keeps its tilt (the physics').

Each quantity has its own random stream of ``seed``, so declaring or dropping one sigma leaves
the others' draws unchanged, and a sigma of 0 or ``scale = 0`` writes that value exactly (``scale
= 0``: the exact rig, with the ``[uncertainty]`` table declared).

Default priors: the rig's own ``[uncertainty]`` (and its landmarks' ``position_sigma_m``) when it
declares one, else :data:`REAL_CALIBRATION` (what a real calibration gives: focal length 0.3 %,
principal point 0.5 px, mount 0.15 deg, lever arm 3 mm, clock 1 ms, distortion only for a lens
that has distortion) with ``position_sigma_m = 0.003`` for every landmark.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np

from nvbm.messages.rig import DOWN_L, Rig, Uncertainty

from .errors import SimError

#: What a real calibration gives, 1 sigma (issue 16): e2vid + Kalibr intrinsics and mount, a
#: measured lever arm, a take-off step test for the clock, a hand survey of the LEDs.
REAL_CALIBRATION = Uncertainty(
    focal_rel=0.003,
    principal_px=0.5,
    distortion=(0.01, 0.002, 5e-4, 5e-4, 0.0),
    R_CB_deg=0.15,
    t_CB_m=0.003,
    time_offset_s=0.001,
)
#: The survey's 1 sigma per axis and landmark with :data:`REAL_CALIBRATION`, metres.
REAL_LANDMARK_SIGMA_M = 0.003

#: Schema name of the errors' JSON form (``scenario.json``'s ``calibration_errors``).
SCHEMA = "nvbm.sim.calibration_errors/1"

# one random stream per quantity (seed, stream)
_STREAMS = {"focal": 401, "principal": 402, "distortion": 403, "R_CB": 404, "t_CB": 405, "offset": 406,
            "landmarks": 407}


def _exp_so3(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th == 0.0:
        return np.eye(3)
    k = w / th
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(th) * K + (1.0 - math.cos(th)) * (K @ K)


def _log_so3(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec()


def _normals(seed: int, stream: str, shape) -> np.ndarray:
    return np.random.default_rng([seed, _STREAMS[stream]]).standard_normal(shape)


def _priors(rig: Rig, uncertainty: Uncertainty | None, landmark_sigma_m: float | None):
    """(uncertainty, per-landmark sigma (N,)) the draws use and the written rig declares."""
    if uncertainty is None:
        if rig.uncertainty.declared:
            unc, lm = rig.uncertainty, np.array([l.position_sigma_m for l in rig.landmarks], dtype=np.float64)
        else:
            unc = REAL_CALIBRATION if rig.camera.has_distortion else replace(REAL_CALIBRATION, distortion=None)
            lm = np.full(len(rig.landmarks), REAL_LANDMARK_SIGMA_M)
    elif isinstance(uncertainty, Uncertainty):
        unc, lm = uncertainty, np.array([l.position_sigma_m for l in rig.landmarks], dtype=np.float64)
    else:
        raise SimError(f"miscalibrate: uncertainty: expected an Uncertainty or None, got {type(uncertainty).__name__}")
    if landmark_sigma_m is not None:
        v = landmark_sigma_m
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise SimError(f"miscalibrate: landmark_sigma_m: expected a finite number of metres >= 0, got {v!r}")
        lm = np.full(len(rig.landmarks), float(v))
    return unc, lm


def _check(seed, scale) -> None:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise SimError(f"miscalibrate: seed: expected an integer >= 0, got {seed!r}")
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not math.isfinite(scale) or scale < 0:
        raise SimError(f"miscalibrate: scale: expected a finite number >= 0 (1: the declared sigmas), got {scale!r}")


def _check_valid(written: Rig, scale: float) -> None:
    """The drawn rig must be one ``load_rig`` accepts (a huge ``scale`` can push the principal point
    off the sensor or the clock offset past 1 s): SimError saying which value and why."""
    import tomllib

    from nvbm.messages.errors import RigError
    from nvbm.messages.rig import rig_from_dict

    text = written.to_toml()
    try:
        rig_from_dict(tomllib.loads(text), source="<miscalibrated rig>", text=text)
    except RigError as exc:
        raise SimError(f"miscalibrate: the drawn rig is not a valid rig ({exc}); scale {scale:g} times the "
                       "declared sigmas is too large") from None


def declared_truth(rig: Rig, *, uncertainty: Uncertainty | None = None, landmark_sigma_m: float | None = None) -> Rig:
    """The true rig declaring the same ``[uncertainty]`` and landmark sigmas as :func:`miscalibrate`'s
    written rig (``rig_true.toml``): the truth's values, the written rig's claims about them."""
    unc, lm_sigma = _priors(rig, uncertainty, landmark_sigma_m)
    lms = tuple(replace(lm, position_sigma_m=float(s)) for lm, s in zip(rig.landmarks, lm_sigma))
    return replace(rig, uncertainty=unc, landmarks=lms)


def miscalibrate(rig: Rig, seed: int, *, uncertainty: Uncertainty | None = None, scale: float = 1.0,
                 landmark_sigma_m: float | None = None) -> tuple[Rig, dict[str, Any]]:
    """Draw calibration errors for the true ``rig`` (see the module docstring).

    Args:
        rig: the truth (what the simulation runs on).
        seed: integer >= 0; the same seed draws the same errors.
        uncertainty: the 1-sigma priors (default: the rig's own ``[uncertainty]`` when declared,
            else :data:`REAL_CALIBRATION`); ``None`` fields are trusted (no error drawn).
        scale: multiplies every drawn error (0: exact values; the written table keeps the declared
            sigmas either way).
        landmark_sigma_m: every landmark's survey sigma (default: 0.003 m with
            :data:`REAL_CALIBRATION`, else each landmark's own ``position_sigma_m``).

    Returns:
        ``(rig_written, errors)``: the rig with the drawn values, the priors as its
        ``[uncertainty]`` table and landmark ``position_sigma_m``; ``errors`` the written-minus-true
        differences (JSON-friendly dict, units in the names, schema :data:`SCHEMA`).
    """
    _check(seed, scale)
    seed, scale = int(seed), float(scale)
    truth = declared_truth(rig, uncertainty=uncertainty, landmark_sigma_m=landmark_sigma_m)
    unc = truth.uncertainty
    lm_sigma = np.array([lm.position_sigma_m for lm in truth.landmarks])
    cam, ci = truth.camera, truth.camera_imu

    def sig(v) -> float:
        return 0.0 if v is None else float(v)

    # camera
    k = 1.0 + scale * sig(unc.focal_rel) * float(_normals(seed, "focal", ()))
    dc = scale * sig(unc.principal_px) * _normals(seed, "principal", 2)
    d_sig = np.zeros(5) if unc.distortion is None else np.asarray(unc.distortion, dtype=np.float64)
    dist = np.asarray(cam.distortion, dtype=np.float64) + scale * d_sig * _normals(seed, "distortion", 5)
    camera = replace(cam, fx=cam.fx * k, fy=cam.fy * k, cx=cam.cx + float(dc[0]), cy=cam.cy + float(dc[1]),
                     distortion=tuple(float(x) for x in dist))
    # camera-IMU
    r_sig = np.zeros(3) if unc.R_CB_deg is None else np.radians(unc.R_CB_deg)
    e_R = scale * r_sig * _normals(seed, "R_CB", 3)
    R_CB = _exp_so3(e_R) @ ci.R_CB
    t_sig = np.zeros(3) if unc.t_CB_m is None else unc.t_CB_m
    t_CB = ci.t_CB + scale * t_sig * _normals(seed, "t_CB", 3)
    offset = ci.time_offset_s + scale * sig(unc.time_offset_s) * float(_normals(seed, "offset", ()))
    camera_imu = replace(ci, R_CB=R_CB, t_CB=t_CB, time_offset_s=float(offset))
    # landmarks
    n = len(truth.landmarks)
    dP = scale * lm_sigma[:, None] * _normals(seed, "landmarks", (n, 3))
    landmarks = tuple(replace(lm, position=lm.position + dP[i]) for i, lm in enumerate(truth.landmarks))
    # gravity: the written rig says level when the tilt is declared unknown
    imu = truth.imu if unc.gravity_tilt_deg is None else replace(truth.imu, gravity_direction_L=DOWN_L)
    written = replace(truth, camera=camera, camera_imu=camera_imu, imu=imu, landmarks=landmarks)
    _check_valid(written, scale)
    return written, calibration_errors(written, truth, seed=seed, scale=scale)


def _vec(v) -> list[float] | None:
    return None if v is None else [float(x) for x in np.ravel(v)]


def calibration_errors(written: Rig, truth: Rig, *, seed: int | None = None, scale: float | None = None) -> dict:
    """Written minus true for every calibrated value of two rigs with the same landmarks (JSON form).

    Keys: ``camera`` (``focal_rel`` = fx_w / fx_t - 1, ``fx_px``, ``fy_px``, ``cx_px``, ``cy_px``,
    ``distortion``), ``camera_imu`` (``R_CB_rotvec_deg``: ``e`` in C's axes with
    ``R_CB_w = Exp(e) R_CB_t``, ``R_CB_angle_deg``, ``t_CB_m``, ``time_offset_s``), ``landmarks``
    (``ids``, ``position_m`` (N, 3), ``norm_m`` (N,)), ``gravity`` (``written_direction_L``,
    ``true_direction_L``, ``angle_deg`` between them), ``uncertainty`` (the written rig's declared
    sigmas, ``landmark_position_sigma_m`` per landmark), ``seed``, ``scale``, ``schema``.
    """
    cw, ct = written.camera, truth.camera
    ew, et = written.camera_imu, truth.camera_imu
    e = _log_so3(ew.R_CB @ et.R_CB.T)
    dP = written.landmark_positions - truth.landmark_positions
    gw = np.asarray(written.imu.gravity_direction_L)
    gt = np.asarray(truth.imu.gravity_direction_L)
    unc = written.uncertainty
    return {
        "schema": SCHEMA,
        "seed": seed,
        "scale": scale,
        "uncertainty": {
            **{n: (_vec(getattr(unc, n)) if n in ("distortion", "R_CB_deg", "t_CB_m") else getattr(unc, n))
               for n in Uncertainty.FIELDS},
            "landmark_position_sigma_m": [lm.position_sigma_m for lm in written.landmarks],
        },
        "camera": {
            "focal_rel": cw.fx / ct.fx - 1.0,
            "fx_px": cw.fx - ct.fx,
            "fy_px": cw.fy - ct.fy,
            "cx_px": cw.cx - ct.cx,
            "cy_px": cw.cy - ct.cy,
            "distortion": _vec(np.asarray(cw.distortion) - np.asarray(ct.distortion)),
        },
        "camera_imu": {
            "R_CB_rotvec_deg": _vec(np.degrees(e)),
            "R_CB_angle_deg": float(np.degrees(np.linalg.norm(e))),
            "t_CB_m": _vec(ew.t_CB - et.t_CB),
            "time_offset_s": ew.time_offset_s - et.time_offset_s,
        },
        "landmarks": {
            "ids": [int(i) for i in written.landmark_ids],
            "position_m": dP.tolist(),
            "norm_m": np.linalg.norm(dP, axis=1).tolist(),
        },
        "gravity": {
            "written_direction_L": _vec(gw),
            "true_direction_L": _vec(gt),
            "angle_deg": float(np.degrees(math.acos(max(-1.0, min(1.0, float(gw @ gt)))))),
        },
    }


__all__ = ["REAL_CALIBRATION", "REAL_LANDMARK_SIGMA_M", "SCHEMA", "miscalibrate", "declared_truth",
           "calibration_errors"]
