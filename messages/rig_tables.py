"""The rig's optional tables: ``[uncertainty]`` (:class:`Uncertainty`, the declared calibration priors)
and ``[rover_imu]`` (:class:`RoverImu`, a moving rover's own IMU), with their validation.

Absent, each means what the rig did before it existed: a trusted calibration, a static rover.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .rig_toml import TomlChecker as _Checker

def _sigma3(v) -> np.ndarray | None:
    return None if v is None else np.broadcast_to(np.asarray(v, dtype=np.float64), (3,)).copy()


@dataclass(frozen=True)
class Uncertainty:
    """The rig's declared 1-sigma calibration uncertainty (``[uncertainty]``; DESIGN "Calibration").

    ``None`` means trusted exactly. A rig without the table has every field ``None`` and behaves as
    before, bit for bit. Landmark positions keep their own ``position_sigma_m`` (not here).

    Attributes:
        focal_rel: fx and fy, relative (0.003 = 0.3 %).
        principal_px: cx and cy, pixels.
        distortion: (5,) per coefficient ``k1 k2 p1 p2 k3`` (0 keeps one fixed).
        R_CB_deg: (3,) camera mount, about each axis of C, degrees (a scalar in the file is all three).
        t_CB_m: (3,) lever arm, each axis, metres.
        time_offset_s: camera-IMU clock offset, seconds.
        gravity_tilt_deg: gravity's direction in L may be this far from ``gravity_direction_L``.
    """

    focal_rel: float | None = None
    principal_px: float | None = None
    distortion: tuple[float, float, float, float, float] | None = None
    R_CB_deg: np.ndarray | None = None
    t_CB_m: np.ndarray | None = None
    time_offset_s: float | None = None
    gravity_tilt_deg: float | None = None

    FIELDS = ("focal_rel", "principal_px", "distortion", "R_CB_deg", "t_CB_m", "time_offset_s", "gravity_tilt_deg")

    def __post_init__(self) -> None:
        for name in ("R_CB_deg", "t_CB_m"):
            object.__setattr__(self, name, _sigma3(getattr(self, name)))
        if self.distortion is not None:
            object.__setattr__(self, "distortion", tuple(float(d) for d in self.distortion))

    @property
    def declared(self) -> bool:
        """The rig declares an ``[uncertainty]`` table (any field set)."""
        return any(getattr(self, n) is not None for n in self.FIELDS)

    def __eq__(self, other) -> bool:
        if not isinstance(other, Uncertainty):
            return NotImplemented
        for n in self.FIELDS:
            a, b = getattr(self, n), getattr(other, n)
            if (a is None) != (b is None) or (a is not None and not np.array_equal(a, b)):
                return False
        return True

    __hash__ = None  # type: ignore[assignment]

    def toml_lines(self) -> list[str]:
        """The ``[uncertainty]`` table's lines (none when nothing is declared)."""
        if not self.declared:
            return []
        out = ["[uncertainty]"]
        for n in self.FIELDS:
            v = getattr(self, n)
            if v is None:
                continue
            if isinstance(v, (tuple, np.ndarray)):
                out.append(f"{n} = [" + ", ".join(repr(float(x)) for x in v) + "]")
            else:
                out.append(f"{n} = {float(v)!r}")
        return out


@dataclass(frozen=True)
class RoverImu:
    """The rover's own IMU (``[rover_imu]``; DESIGN "Calibration"): mount, clock and noise.

    Mount ``p_L = R_LR p_R + t_LR`` (R is the rover IMU's body frame, L the rover's landmark frame);
    clock ``t_camera = t_rover_imu + time_offset_s``. Noise as in ``[imu]`` (continuous-time
    densities). Its samples are ``IMU_DTYPE`` arrays (``rover_imu.txt``: ``t ax ay az gx gy gz``,
    rover IMU clock, specific force and rate in R). A rig without the table is a static rover.
    """

    R_LR: np.ndarray
    t_LR: np.ndarray
    rate_hz: float
    gyro_noise_density: float  # rad/s/sqrt(Hz)
    accel_noise_density: float  # m/s^2/sqrt(Hz)
    gyro_random_walk: float  # rad/s^2/sqrt(Hz)
    accel_random_walk: float  # m/s^3/sqrt(Hz)
    time_offset_s: float = 0.0

    FIELDS = ("R_LR", "t_LR", "time_offset_s", "rate_hz", "gyro_noise_density", "accel_noise_density",
              "gyro_random_walk", "accel_random_walk")

    def __post_init__(self) -> None:
        object.__setattr__(self, "R_LR", np.array(self.R_LR, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "t_LR", np.array(self.t_LR, dtype=np.float64).reshape(3))

    @property
    def T_LR(self) -> np.ndarray:
        """The rover IMU's pose in L (4x4)."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R_LR, self.t_LR
        return T

    def __eq__(self, other) -> bool:
        if not isinstance(other, RoverImu):
            return NotImplemented
        return all(np.array_equal(getattr(self, n), getattr(other, n)) for n in self.FIELDS)

    __hash__ = None  # type: ignore[assignment]

    def toml_lines(self) -> list[str]:
        """The ``[rover_imu]`` table's lines."""
        def vec(v) -> str:
            return "[" + ", ".join(repr(float(x)) for x in v) + "]"

        return [
            "[rover_imu]",
            "R_LR = [" + ", ".join(vec(r) for r in self.R_LR) + "]",
            f"t_LR = {vec(self.t_LR)}",
            f"time_offset_s = {float(self.time_offset_s)!r}   # t_camera = t_rover_imu + time_offset_s",
            f"rate_hz = {float(self.rate_hz)!r}",
            f"gyro_noise_density = {float(self.gyro_noise_density)!r}     # rad/s/sqrt(Hz)",
            f"accel_noise_density = {float(self.accel_noise_density)!r}    # m/s^2/sqrt(Hz)",
            f"gyro_random_walk = {float(self.gyro_random_walk)!r}",
            f"accel_random_walk = {float(self.accel_random_walk)!r}",
        ]

_UNCERTAINTY_KEYS = set(Uncertainty.FIELDS)
_ROVER_IMU_KEYS = set(RoverImu.FIELDS)
_ROVER_IMU_REQUIRED = _ROVER_IMU_KEYS - {"time_offset_s"}


def _uncertainty_from_table(ck: _Checker, t: dict) -> Uncertainty:
    ck.keys(t, "uncertainty", _UNCERTAINTY_KEYS, set())
    vals: dict[str, Any] = {}
    for key in ("focal_rel", "principal_px", "time_offset_s", "gravity_tilt_deg"):
        if key in t:
            vals[key] = ck.number(t, "uncertainty", key, nonneg=True)
    for key in ("R_CB_deg", "t_CB_m"):
        if key in t:
            v = t[key]
            a = ck.array(t, "uncertainty", key, (3,)) if isinstance(v, list) else \
                np.full(3, ck.number(t, "uncertainty", key, nonneg=True))
            if np.any(a < 0):
                raise ck.fail(f"uncertainty.{key}", f"expected sigmas >= 0, got {v!r}")
            vals[key] = a
    if "distortion" in t:
        d = ck.array(t, "uncertainty", "distortion", (5,))
        if np.any(d < 0):
            raise ck.fail("uncertainty.distortion", f"expected sigmas >= 0, got {t['distortion']!r}")
        vals["distortion"] = tuple(float(x) for x in d)
    limits = {"focal_rel": 0.2, "principal_px": 50.0, "time_offset_s": 0.1, "gravity_tilt_deg": 45.0}
    for key, hi in limits.items():
        if key in vals and vals[key] > hi:
            raise ck.fail(f"uncertainty.{key}", f"sigma {vals[key]} is implausibly large (at most {hi})")
    if "R_CB_deg" in vals and vals["R_CB_deg"].max() > 20.0:
        raise ck.fail("uncertainty.R_CB_deg", "sigma above 20 deg: calibrate the mount roughly first")
    if "t_CB_m" in vals and vals["t_CB_m"].max() > 0.5:
        raise ck.fail("uncertainty.t_CB_m", "sigma above 0.5 m: measure the lever arm roughly first")
    return Uncertainty(**vals)


def _check_rotation(ck: _Checker, key: str, R: np.ndarray) -> None:
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > 1e-6 or np.linalg.det(R) < 0:
        raise ck.fail(
            key, f"expected a rotation matrix (orthonormal, det +1); |R R^T - I| = {err:.2e}, det = {np.linalg.det(R):.6f}"
        )


def _rover_imu_from_table(ck: _Checker, t: dict) -> RoverImu:
    name = "rover_imu"
    ck.keys(t, name, _ROVER_IMU_KEYS, _ROVER_IMU_REQUIRED)
    R_LR = ck.array(t, name, "R_LR", (3, 3))
    _check_rotation(ck, f"{name}.R_LR", R_LR)
    t_LR = ck.array(t, name, "t_LR", (3,))
    if np.abs(t_LR).max() > 100.0:
        raise ck.fail(f"{name}.t_LR", f"expected metres (|t_LR| <= 100 m on the rover), got {t_LR.tolist()}")
    offset = ck.number(t, name, "time_offset_s") if "time_offset_s" in t else 0.0
    if abs(offset) > 1.0:
        raise ck.fail(f"{name}.time_offset_s", f"expected seconds (|offset| <= 1 s), got {offset}")
    return RoverImu(
        R_LR=R_LR,
        t_LR=t_LR,
        rate_hz=ck.number(t, name, "rate_hz", positive=True),
        gyro_noise_density=ck.number(t, name, "gyro_noise_density", positive=True),
        accel_noise_density=ck.number(t, name, "accel_noise_density", positive=True),
        gyro_random_walk=ck.number(t, name, "gyro_random_walk", positive=True),
        accel_random_walk=ck.number(t, name, "accel_random_walk", positive=True),
        time_offset_s=offset,
    )
