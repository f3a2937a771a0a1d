"""The rig: camera, camera-IMU extrinsic and clock offset, IMU noise, landmark map.

Loaded from ``rig.toml`` exactly as DESIGN.md writes it and validated once, here, at the
boundary: a missing or unknown key, a non-finite number, a sensor size outside 1..4096 px, a
non-orthonormal ``R_CB``, duplicate landmark ids or frequencies, or a frequency under ``2 * f_d``
is a :class:`RigError` naming the file, the line and the key (``rig.toml:14 [camera.fx]: ...``;
tomllib gives no lines, so the key's line is looked up in the text). The file is UTF-8, with or
without a byte-order mark. When the rig has no ``[camera]`` table, an ECD ``calib.txt`` beside it
supplies the camera (``fx fy cx cy k1 k2 p1 p2 k3``).

Conventions: ``p_C = R_CB @ p_B + t_CB``; ``t_camera = t_imu + time_offset_s``. The optional
``[rover_imu]`` table (:class:`RoverImu`) describes a moving rover's own IMU: ``p_L = R_LR p_R +
t_LR``, ``t_camera = t_rover_imu + time_offset_s``; without it the rover is static.

The schema's dataclasses and their validation are here; reading the text and finding a key's line
(the TOML mechanics every rig error uses) are in :mod:`nvbm.messages.rig_toml`; the optional
``[uncertainty]`` and ``[rover_imu]`` tables in :mod:`nvbm.messages.rig_tables` (re-exported here).
"""

from __future__ import annotations

import logging
import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .errors import RigError
from .rig_toml import TomlChecker as _Checker
from .rig_tables import RoverImu, Uncertainty, _rover_imu_from_table, _uncertainty_from_table
from .rig_toml import read_text_file, toml_key_lines  # noqa: F401 (part of this module's interface)
from .rig_toml import toml_error as _toml_error

log = logging.getLogger(__name__)

#: Frequency detection resolution f_d = 1/tau of the paper (tau = 10 ms).
DEFAULT_FD_HZ = 100.0
#: Landmark position uncertainty used when a landmark has no ``position_sigma_m`` (metres).
DEFAULT_LANDMARK_SIGMA_M = 1e-3

#: Largest sensor side accepted (px). Event sensors are at most 1280 px wide today (Prophesee
#: IMX636 1280x720, Samsung Gen4 1280x960); the front end keeps ~90 bytes of state per pixel
#: (transition detector and blob labelling), so 4096x4096 is already ~1.5 GB: a larger size is
#: a typo (or a unit error), not a camera.
MAX_SENSOR_PX = 4096

#: Sensor sizes tried, smallest first, when only a calib.txt (no size) describes the camera.
KNOWN_SENSORS = ((240, 180), (320, 240), (346, 260), (640, 480), (1280, 720))


@dataclass(frozen=True)
class Camera:
    """Pinhole camera with OpenCV radial-tangential distortion ``k1 k2 p1 p2 k3``."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        """Distortion coefficients as OpenCV wants them, shape (5,)."""
        return np.asarray(self.distortion, dtype=np.float64)

    @property
    def has_distortion(self) -> bool:
        return any(d != 0.0 for d in self.distortion)

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.width / (2.0 * self.fx)))


@dataclass(frozen=True)
class CameraImu:
    """Extrinsic ``p_C = R_CB p_B + t_CB`` and clock offset ``t_camera = t_imu + time_offset_s``."""

    R_CB: np.ndarray
    t_CB: np.ndarray
    time_offset_s: float = 0.0

    @property
    def T_CB(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R_CB, self.t_CB
        return T

    @property
    def T_BC(self) -> np.ndarray:
        """Camera pose in B (``p_B = R_BC p_C + t_BC``): GTSAM's ``body_P_sensor``."""
        T = np.eye(4)
        T[:3, :3] = self.R_CB.T
        T[:3, 3] = -self.R_CB.T @ self.t_CB
        return T


#: Gravity's direction in L for a level rover (L's z up).
DOWN_L = (0.0, 0.0, -1.0)


@dataclass(frozen=True)
class ImuNoise:
    """IMU rate and noise (continuous-time densities), the local gravity magnitude and gravity's
    direction in L (a unit vector; straight down, ``[0, 0, -1]``, unless the rover stands on a
    slope)."""

    rate_hz: float
    gyro_noise_density: float  # rad/s/sqrt(Hz)
    accel_noise_density: float  # m/s^2/sqrt(Hz)
    gyro_random_walk: float  # rad/s^2/sqrt(Hz)
    accel_random_walk: float  # m/s^3/sqrt(Hz)
    gravity: float = 9.81  # m/s^2
    gravity_direction_L: tuple[float, float, float] = DOWN_L

    @property
    def gravity_L(self) -> np.ndarray:
        """Gravity in L, ``g * gravity_direction_L`` (``[0, 0, -g]`` exactly for a level rover)."""
        if self.gravity_direction_L == DOWN_L:
            return np.array([0.0, 0.0, -self.gravity])
        return self.gravity * np.asarray(self.gravity_direction_L, dtype=np.float64)

    @property
    def level(self) -> bool:
        """Gravity along L's -z exactly."""
        return self.gravity_direction_L == DOWN_L

    @property
    def tilt_deg(self) -> float:
        """Angle between gravity and L's -z, degrees."""
        return math.degrees(math.acos(max(-1.0, min(1.0, -float(self.gravity_direction_L[2])))))


@dataclass(frozen=True)
class Landmark:
    """One flickering LED: its id, frequency (Hz) and position in L (m)."""

    id: int
    frequency_hz: float
    position: np.ndarray
    position_sigma_m: float = DEFAULT_LANDMARK_SIGMA_M


@dataclass(frozen=True)
class Rig:
    camera: Camera
    camera_imu: CameraImu
    imu: ImuNoise
    landmarks: tuple[Landmark, ...]
    source: str = field(default="<memory>", compare=False)
    uncertainty: Uncertainty = field(default_factory=Uncertainty)
    #: The rover's own IMU (``[rover_imu]``), None for a static rover (the paper's assumption).
    rover_imu: RoverImu | None = None

    @property
    def landmark_ids(self) -> np.ndarray:
        return np.array([lm.id for lm in self.landmarks], dtype=np.int64)

    @property
    def frequencies_hz(self) -> np.ndarray:
        return np.array([lm.frequency_hz for lm in self.landmarks], dtype=np.float64)

    @property
    def landmark_positions(self) -> np.ndarray:
        """(N, 3) landmark positions in L, metres, in the rig's order."""
        return np.array([lm.position for lm in self.landmarks], dtype=np.float64).reshape(-1, 3)

    def landmark(self, landmark_id: int) -> Landmark:
        for lm in self.landmarks:
            if lm.id == landmark_id:
                return lm
        raise KeyError(landmark_id)

    def with_camera(self, camera: Camera) -> "Rig":
        return replace(self, camera=camera)

    def to_toml(self) -> str:
        """Serialise as ``rig.toml`` text that :func:`load_rig` reads back identically."""
        c, e, m = self.camera, self.camera_imu, self.imu

        def num(v: float) -> str:
            return repr(float(v))

        def vec(v) -> str:
            return "[" + ", ".join(num(x) for x in v) + "]"

        lines = [
            "[camera]",
            f"width = {c.width}",
            f"height = {c.height}",
            f"fx = {num(c.fx)}",
            f"fy = {num(c.fy)}",
            f"cx = {num(c.cx)}",
            f"cy = {num(c.cy)}",
            f"distortion = {vec(c.distortion)}   # OpenCV k1 k2 p1 p2 k3",
            "",
            "[camera_imu]",
            "R_CB = [" + ", ".join(vec(r) for r in e.R_CB) + "]",
            f"t_CB = {vec(e.t_CB)}",
            f"time_offset_s = {num(e.time_offset_s)}",
            "",
            "[imu]",
            f"rate_hz = {num(m.rate_hz)}",
            f"gyro_noise_density = {num(m.gyro_noise_density)}     # rad/s/sqrt(Hz)",
            f"accel_noise_density = {num(m.accel_noise_density)}    # m/s^2/sqrt(Hz)",
            f"gyro_random_walk = {num(m.gyro_random_walk)}",
            f"accel_random_walk = {num(m.accel_random_walk)}",
            f"gravity = {num(m.gravity)}",
        ]
        if not m.level:
            lines.append(f"gravity_direction_L = {vec(m.gravity_direction_L)}   # unit vector")
        if self.uncertainty.declared:
            lines += ["", *self.uncertainty.toml_lines()]
        if self.rover_imu is not None:
            lines += ["", *self.rover_imu.toml_lines()]
        for lm in self.landmarks:
            lines += [
                "",
                "[[landmark]]",
                f"id = {lm.id}",
                f"frequency_hz = {num(lm.frequency_hz)}",
                f"position = {vec(lm.position)}      # metres, in L",
                f"position_sigma_m = {num(lm.position_sigma_m)}",
            ]
        return "\n".join(lines) + "\n"

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_toml())


# ---------------------------------------------------------------------------------------------
# Loading and validation


_CAMERA_KEYS = {"width", "height", "fx", "fy", "cx", "cy", "distortion"}
_CAMERA_REQUIRED = {"width", "height", "fx", "fy", "cx", "cy"}
_CAMIMU_KEYS = {"R_CB", "t_CB", "time_offset_s"}
_CAMIMU_REQUIRED = {"R_CB", "t_CB"}
_IMU_KEYS = {
    "rate_hz",
    "gyro_noise_density",
    "accel_noise_density",
    "gyro_random_walk",
    "accel_random_walk",
    "gravity",
    "gravity_direction_L",
}
_IMU_REQUIRED = _IMU_KEYS - {"gravity", "gravity_direction_L"}
_LANDMARK_KEYS = {"id", "frequency_hz", "position", "position_sigma_m"}
_LANDMARK_REQUIRED = {"id", "frequency_hz", "position"}
_TOP_KEYS = {"camera", "camera_imu", "imu", "landmark", "uncertainty", "rover_imu"}


def _camera_from_table(ck: _Checker, t: dict) -> Camera:
    ck.keys(t, "camera", _CAMERA_KEYS, _CAMERA_REQUIRED)
    width = ck.integer(t, "camera", "width", positive=True)
    height = ck.integer(t, "camera", "height", positive=True)
    for key, v in (("width", width), ("height", height)):
        if v > MAX_SENSOR_PX:
            raise ck.fail(
                f"camera.{key}",
                f"expected a sensor size in 1..{MAX_SENSOR_PX} px, got {v} (event sensors are at most 1280 px "
                "wide; the front end keeps ~90 bytes of state per pixel)",
            )
    fx = ck.number(t, "camera", "fx", positive=True)
    fy = ck.number(t, "camera", "fy", positive=True)
    cx = ck.number(t, "camera", "cx")
    cy = ck.number(t, "camera", "cy")
    if not (0 <= cx <= width and 0 <= cy <= height):
        raise ck.fail("camera.cx", f"principal point ({cx}, {cy}) lies outside the {width}x{height} sensor")
    dist = (0.0,) * 5
    if "distortion" in t:
        dist = tuple(float(d) for d in ck.array(t, "camera", "distortion", (5,)))
    return Camera(width, height, fx, fy, cx, cy, dist)  # type: ignore[arg-type]


def load_calib_txt(path: str | Path, width: int | None = None, height: int | None = None) -> Camera:
    """Read an ECD ``calib.txt`` (``fx fy cx cy k1 k2 p1 p2 k3``; ``k3`` may be absent).

    The file does not give the sensor size: pass ``width``/``height``, or the smallest known
    sensor (DAVIS240, DVXplorer Lite, DAVIS346, DVXplorer, Gen4) whose centre lies near the
    principal point is taken, with a log message saying so.
    """
    path = Path(path)
    text = read_text_file(path, "calibration")
    tokens = text.split()
    try:
        vals = [float(v) for v in tokens]
    except ValueError:
        raise RigError(f"{path}:1: expected numbers 'fx fy cx cy k1 k2 p1 p2 k3', got {text.strip()[:80]!r}") from None
    if len(vals) not in (4, 8, 9) or not all(math.isfinite(v) for v in vals):
        raise RigError(
            f"{path}:1: expected 4, 8 or 9 finite numbers 'fx fy cx cy [k1 k2 p1 p2 [k3]]', got {len(vals)}"
        )
    fx, fy, cx, cy = vals[:4]
    dist = tuple((vals[4:] + [0.0] * 5)[:5])
    if fx <= 0 or fy <= 0:
        raise RigError(f"{path}:1: focal lengths must be > 0, got fx={fx}, fy={fy}")
    for name, v in (("width", width), ("height", height)):
        if v is not None and not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and 0 < v <= MAX_SENSOR_PX):
            raise RigError(f"{path}: sensor {name} {v!r}; expected an integer in 1..{MAX_SENSOR_PX} px")
    if width is None or height is None:
        for w, h in KNOWN_SENSORS:
            if abs(cx - w / 2) < 0.25 * w and abs(cy - h / 2) < 0.25 * h:
                width, height = w, h
                break
        else:
            raise RigError(f"{path}: cannot infer the sensor size from cx={cx}, cy={cy}; give width and height")
        log.info("%s: no sensor size given, assuming %dx%d from the principal point", path, width, height)
    return Camera(int(width), int(height), fx, fy, cx, cy, dist)  # type: ignore[arg-type]


def load_rig(path: str | Path, *, fd_hz: float = DEFAULT_FD_HZ, calib: str | Path | None = None) -> Rig:
    """Load and validate a ``rig.toml``.

    Args:
        path: the rig file.
        fd_hz: the front end's frequency detection resolution; every landmark frequency must be
            at least ``2 * fd_hz`` (so it is separable from what the detector rejects).
        calib: an ECD ``calib.txt`` for the camera when the rig has no ``[camera]`` table
            (default: ``calib.txt`` beside the rig).
    """
    path = Path(path)
    text = read_text_file(path, "rig")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigError(_toml_error(path, exc)) from None
    return rig_from_dict(data, source=str(path), fd_hz=fd_hz, calib=calib or path.with_name("calib.txt"), text=text)


def rig_from_dict(
    data: dict, *, source: str = "<memory>", fd_hz: float = DEFAULT_FD_HZ, calib: str | Path | None = None,
    text: str | None = None,
) -> Rig:
    """Validate a parsed rig (the structure of ``rig.toml``) and build a :class:`Rig`.

    ``text``: the TOML text ``data`` was parsed from, so that errors give the key's line.
    """
    ck = _Checker(source, text)
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise ck.fail(unknown[0], f"unknown table (allowed: {', '.join(sorted(_TOP_KEYS))})")
    for name in ("camera_imu", "imu", "landmark"):
        if name not in data:
            raise ck.fail(name, "missing required table")

    if "camera" in data:
        camera = _camera_from_table(ck, data["camera"])
    elif calib is not None and Path(calib).exists():
        camera = load_calib_txt(calib)
    else:
        raise ck.fail("camera", f"missing required table (and no calib.txt at {calib})")

    t = ck.keys(data["camera_imu"], "camera_imu", _CAMIMU_KEYS, _CAMIMU_REQUIRED)
    R_CB = ck.array(t, "camera_imu", "R_CB", (3, 3))
    err = np.abs(R_CB @ R_CB.T - np.eye(3)).max()
    if err > 1e-6 or np.linalg.det(R_CB) < 0:
        raise ck.fail(
            "camera_imu.R_CB",
            f"expected a rotation matrix (orthonormal, det +1); |R R^T - I| = {err:.2e}, det = {np.linalg.det(R_CB):.6f}",
        )
    t_CB = ck.array(t, "camera_imu", "t_CB", (3,))
    offset = ck.number(t, "camera_imu", "time_offset_s") if "time_offset_s" in t else 0.0
    if abs(offset) > 1.0:
        raise ck.fail("camera_imu.time_offset_s", f"expected seconds (|offset| <= 1 s), got {offset}")
    camera_imu = CameraImu(R_CB, t_CB, offset)

    t = ck.keys(data["imu"], "imu", _IMU_KEYS, _IMU_REQUIRED)
    imu = ImuNoise(
        rate_hz=ck.number(t, "imu", "rate_hz", positive=True),
        gyro_noise_density=ck.number(t, "imu", "gyro_noise_density", positive=True),
        accel_noise_density=ck.number(t, "imu", "accel_noise_density", positive=True),
        gyro_random_walk=ck.number(t, "imu", "gyro_random_walk", positive=True),
        accel_random_walk=ck.number(t, "imu", "accel_random_walk", positive=True),
        gravity=ck.number(t, "imu", "gravity", positive=True) if "gravity" in t else 9.81,
        gravity_direction_L=_gravity_direction(ck, t),
    )
    uncertainty = _uncertainty_from_table(ck, data["uncertainty"]) if "uncertainty" in data else Uncertainty()
    rover_imu = _rover_imu_from_table(ck, data["rover_imu"]) if "rover_imu" in data else None

    lms = data["landmark"]
    if not isinstance(lms, list) or not lms:
        raise ck.fail("landmark", "expected one or more [[landmark]] tables")
    landmarks: list[Landmark] = []
    seen_ids: dict[int, int] = {}
    seen_f: dict[float, int] = {}
    for i, t in enumerate(lms):
        name = f"landmark[{i}]"
        ck.keys(t, name, _LANDMARK_KEYS, _LANDMARK_REQUIRED)
        lid = ck.integer(t, name, "id")
        f = ck.number(t, name, "frequency_hz", positive=True)
        pos = ck.array(t, name, "position", (3,))
        sigma = (
            ck.number(t, name, "position_sigma_m", positive=True)
            if "position_sigma_m" in t
            else DEFAULT_LANDMARK_SIGMA_M
        )
        if lid in seen_ids:
            raise ck.fail(f"{name}.id", f"duplicate landmark id {lid} (also landmark[{seen_ids[lid]}])")
        if f in seen_f:
            raise ck.fail(
                f"{name}.frequency_hz", f"duplicate frequency {f} Hz (also landmark[{seen_f[f]}])"
            )
        if f < 2.0 * fd_hz:
            raise ck.fail(
                f"{name}.frequency_hz",
                f"{f} Hz is under 2 x f_d = {2 * fd_hz:g} Hz: it cannot be told from low-frequency clutter",
            )
        seen_ids[lid], seen_f[f] = i, i
        landmarks.append(Landmark(lid, f, pos, sigma))
    return Rig(camera, camera_imu, imu, tuple(landmarks), source=source, uncertainty=uncertainty,
               rover_imu=rover_imu)


#: How far a declared gravity direction may be from unit length (it is normalised).
_UNIT_TOL = 1e-3


def _gravity_direction(ck: _Checker, t: dict) -> tuple[float, float, float]:
    if "gravity_direction_L" not in t:
        return DOWN_L
    g = ck.array(t, "imu", "gravity_direction_L", (3,))
    n = float(np.linalg.norm(g))
    if abs(n - 1.0) > _UNIT_TOL:
        raise ck.fail("imu.gravity_direction_L", f"expected a unit vector, got length {n:.6f}")
    if g[2] / n > -0.5:
        raise ck.fail(
            "imu.gravity_direction_L",
            f"gravity {g.tolist()} is more than 60 deg from L's -z: L's z must point up (is the sign flipped?)",
        )
    g = g / n
    return (float(g[0]), float(g[1]), float(g[2]))
