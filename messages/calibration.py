"""The calibration the estimators currently believe: the rig's calibratable values and their sigmas.

A rig's camera, camera-IMU pose, clock offset, gravity direction and landmark map are
measurements (DESIGN "Calibration"). The smoother estimates them under the rig's declared
``[uncertainty]``; a :class:`Calibration` is one such estimate, versioned so that a consumer (the
TDKF and PnP on the rover, the LTKF on the UAV) can say which calibration it used. Version 0 is
the rig file itself (:meth:`Calibration.from_rig`); :meth:`Calibration.apply` gives the rig with
these values, their posterior sigmas in ``[uncertainty]``, which ``nvbm calibrate`` writes as the
refined ``rig.toml``.

``to_dict``/``from_dict`` is the JSON form (``report.json``, the calibration message), schema
:data:`SCHEMA`; ``from_dict`` validates it and raises :class:`NvbmError` naming the field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from .errors import NvbmError
from .rig import Camera, CameraImu, Landmark, Rig, Uncertainty

#: Version of the dict / message layout below.
SCHEMA = "nvbm.calibration/1"


@dataclass(frozen=True)
class Calibration:
    """One calibration estimate (values in the rig's conventions, sigmas 1-sigma).

    Attributes:
        version: 0 for the rig file, then increasing with each published estimate.
        t_s: camera time of the estimate (NaN for the rig file).
        camera: intrinsics (``fx fy cx cy`` and distortion).
        R_CB, t_CB, time_offset_s: camera-IMU pose and clock (``p_C = R_CB p_B + t_CB``,
            ``t_camera = t_imu + time_offset_s``).
        gravity_direction_L: (3,) unit vector.
        landmark_ids: (N,) int64; landmark_positions: (N, 3) metres in L.
        sigma: posterior 1-sigma of the values above as an :class:`Uncertainty` (``None`` where
            the value is not estimated: trusted).
        landmark_sigma_m: (N, 3) posterior 1-sigma of each landmark's position, metres.
        observed: names of the parameters the data constrained beyond their prior (the others
            stayed at their prior; a report says so).
    """

    version: int
    t_s: float
    camera: Camera
    R_CB: np.ndarray
    t_CB: np.ndarray
    time_offset_s: float
    gravity_direction_L: np.ndarray
    landmark_ids: np.ndarray
    landmark_positions: np.ndarray
    sigma: Uncertainty = field(default_factory=Uncertainty)
    landmark_sigma_m: np.ndarray | None = None
    observed: tuple[str, ...] = ()

    @classmethod
    def from_rig(cls, rig: Rig, *, version: int = 0, t_s: float = math.nan) -> "Calibration":
        """The rig file's values, its declared uncertainty as the sigmas."""
        sig = np.array([[lm.position_sigma_m] * 3 for lm in rig.landmarks], dtype=np.float64).reshape(-1, 3)
        return cls(
            version=version,
            t_s=t_s,
            camera=rig.camera,
            R_CB=np.array(rig.camera_imu.R_CB, dtype=np.float64),
            t_CB=np.array(rig.camera_imu.t_CB, dtype=np.float64),
            time_offset_s=float(rig.camera_imu.time_offset_s),
            gravity_direction_L=np.array(rig.imu.gravity_direction_L, dtype=np.float64),
            landmark_ids=rig.landmark_ids,
            landmark_positions=rig.landmark_positions,
            sigma=rig.uncertainty,
            landmark_sigma_m=sig,
        )

    def apply(self, rig: Rig, *, with_sigmas: bool = True) -> Rig:
        """``rig`` with these values (landmarks matched by id; a landmark this calibration does not
        know keeps the rig's position). ``with_sigmas``: the posterior sigmas become the rig's
        ``[uncertainty]`` and each landmark's ``position_sigma_m`` (the largest axis)."""
        g = tuple(float(x) for x in self.gravity_direction_L)
        if g == (0.0, 0.0, -1.0) or np.allclose(g, (0.0, 0.0, -1.0), atol=0.0, rtol=0.0):
            g = (0.0, 0.0, -1.0)
        index = {int(i): n for n, i in enumerate(self.landmark_ids)}
        lms = []
        for lm in rig.landmarks:
            n = index.get(int(lm.id))
            if n is None:
                lms.append(lm)
                continue
            sigma = lm.position_sigma_m
            if with_sigmas and self.landmark_sigma_m is not None:
                sigma = float(np.max(self.landmark_sigma_m[n]))
            lms.append(Landmark(lm.id, lm.frequency_hz, np.array(self.landmark_positions[n], dtype=np.float64), sigma))
        return replace(
            rig,
            camera=replace(self.camera, width=rig.camera.width, height=rig.camera.height),
            camera_imu=CameraImu(np.array(self.R_CB), np.array(self.t_CB), float(self.time_offset_s)),
            imu=replace(rig.imu, gravity_direction_L=g),
            landmarks=tuple(lms),
            uncertainty=self.sigma if with_sigmas else rig.uncertainty,
        )

    # ---------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (schema :data:`SCHEMA`)."""
        c = self.camera
        sig = {}
        for n in Uncertainty.FIELDS:
            v = getattr(self.sigma, n)
            if v is not None:
                sig[n] = [float(x) for x in v] if isinstance(v, (tuple, np.ndarray)) else float(v)
        return {
            "schema": SCHEMA,
            "version": int(self.version),
            "t_s": None if not math.isfinite(self.t_s) else float(self.t_s),
            "camera": {"fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy, "distortion": [float(d) for d in c.distortion],
                       "width": c.width, "height": c.height},
            "R_CB": np.asarray(self.R_CB, dtype=float).tolist(),
            "t_CB": np.asarray(self.t_CB, dtype=float).tolist(),
            "time_offset_s": float(self.time_offset_s),
            "gravity_direction_L": np.asarray(self.gravity_direction_L, dtype=float).tolist(),
            "landmarks": {
                "ids": [int(i) for i in self.landmark_ids],
                "positions": np.asarray(self.landmark_positions, dtype=float).tolist(),
                "sigma_m": None if self.landmark_sigma_m is None else np.asarray(self.landmark_sigma_m, float).tolist(),
            },
            "sigma": sig,
            "observed": list(self.observed),
        }

    @classmethod
    def from_dict(cls, d: Any, *, where: str = "calibration") -> "Calibration":
        """Validate and build from :meth:`to_dict`'s form; an :class:`NvbmError` names the field."""

        def fail(key: str, msg: str) -> NvbmError:
            return NvbmError(f"{where} [{key}]: {msg}")

        if not isinstance(d, dict):
            raise fail("", f"expected an object, got {type(d).__name__}")
        if d.get("schema") != SCHEMA:
            raise fail("schema", f"expected {SCHEMA!r}, got {d.get('schema')!r}")

        def arr(obj: Any, key: str, shape: tuple[int, ...]) -> np.ndarray:
            try:
                a = np.array(obj, dtype=np.float64)
            except (TypeError, ValueError):
                raise fail(key, f"expected numbers of shape {shape}") from None
            if a.shape != shape or not np.all(np.isfinite(a)):
                raise fail(key, f"expected finite numbers of shape {shape}, got shape {a.shape}")
            return a

        def num(obj: Any, key: str) -> float:
            if isinstance(obj, bool) or not isinstance(obj, (int, float)) or not math.isfinite(obj):
                raise fail(key, f"expected a finite number, got {obj!r}")
            return float(obj)

        try:
            cam, lms = d["camera"], d["landmarks"]
            version = d["version"]
            if isinstance(version, bool) or not isinstance(version, int) or version < 0:
                raise fail("version", f"expected an integer >= 0, got {version!r}")
            if not isinstance(cam, dict) or not isinstance(lms, dict):
                raise fail("camera", "expected objects 'camera' and 'landmarks'")
            w, h = cam["width"], cam["height"]
            if isinstance(w, bool) or not isinstance(w, int) or isinstance(h, bool) or not isinstance(h, int) \
                    or w <= 0 or h <= 0:
                raise fail("camera.width", f"expected positive integers, got {w!r} x {h!r}")
            fx, fy = num(cam["fx"], "camera.fx"), num(cam["fy"], "camera.fy")
            if fx <= 0 or fy <= 0:
                raise fail("camera.fx", f"expected focal lengths > 0, got {fx}, {fy}")
            camera = Camera(w, h, fx, fy, num(cam["cx"], "camera.cx"), num(cam["cy"], "camera.cy"),
                            tuple(float(x) for x in arr(cam["distortion"], "camera.distortion", (5,))))  # type: ignore[arg-type]
            R = arr(d["R_CB"], "R_CB", (3, 3))
            if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
                raise fail("R_CB", "expected a rotation matrix")
            g = arr(d["gravity_direction_L"], "gravity_direction_L", (3,))
            if abs(np.linalg.norm(g) - 1.0) > 1e-6:
                raise fail("gravity_direction_L", f"expected a unit vector, got length {np.linalg.norm(g):.6f}")
            ids = lms["ids"]
            if not isinstance(ids, list) or any(isinstance(i, bool) or not isinstance(i, int) for i in ids):
                raise fail("landmarks.ids", "expected a list of integers")
            n = len(ids)
            pos = arr(lms["positions"], "landmarks.positions", (n, 3)).reshape(n, 3)
            lsig = None if lms.get("sigma_m") is None else arr(lms["sigma_m"], "landmarks.sigma_m", (n, 3)).reshape(n, 3)
            sig_in = d.get("sigma", {})
            if not isinstance(sig_in, dict) or set(sig_in) - set(Uncertainty.FIELDS):
                raise fail("sigma", f"expected an object with keys among {Uncertainty.FIELDS}")
            sig: dict[str, Any] = {}
            for key, v in sig_in.items():
                shape = {"distortion": (5,), "R_CB_deg": (3,), "t_CB_m": (3,)}.get(key)
                a = arr(v, f"sigma.{key}", shape) if shape else np.float64(num(v, f"sigma.{key}"))
                if np.any(a < 0):
                    raise fail(f"sigma.{key}", "expected sigmas >= 0")
                sig[key] = tuple(float(x) for x in a) if key == "distortion" else (a if shape else float(a))
            observed = d.get("observed", [])
            if not isinstance(observed, list) or not all(isinstance(o, str) for o in observed):
                raise fail("observed", "expected a list of names")
            t = d.get("t_s")
            return cls(
                version=version,
                t_s=math.nan if t is None else num(t, "t_s"),
                camera=camera,
                R_CB=R,
                t_CB=arr(d["t_CB"], "t_CB", (3,)),
                time_offset_s=num(d["time_offset_s"], "time_offset_s"),
                gravity_direction_L=g,
                landmark_ids=np.array(ids, dtype=np.int64),
                landmark_positions=pos,
                sigma=Uncertainty(**sig),
                landmark_sigma_m=lsig,
                observed=tuple(observed),
            )
        except KeyError as exc:
            raise fail(str(exc.args[0]), "missing") from None
        except TypeError:
            raise fail("", "malformed calibration object") from None
