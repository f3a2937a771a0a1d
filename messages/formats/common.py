"""Helpers shared by the format readers: the rig beside a file, batch validation, units.

Every reader yields the project's ``EVENT_DTYPE`` batches (t float64 seconds, x/y uint16,
p uint8 0/1), validated with the same checks as the ECD reader (:mod:`messages.recording`):
pixels inside the rig's sensor, polarity 0/1, finite non-decreasing times across batches.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import RecordingError, where
from ..events import EVENT_DTYPE, IMU_DTYPE, POSE_DTYPE
from ..recording import RIG_TOML, check_events, check_timed_rows, is_dir, is_file, is_int, rebatch
from ..rig import Rig, load_rig

__all__ = ["resolve_rig", "EventChecker", "make_event_batch", "rebatch", "check_batch_events", "check_imu", "check_poses", "US_PER_S"]

#: Microseconds per second (AEDAT4 and HDF5 times are integer µs). Readers divide by it: the
#: quotient is the double nearest the exact decimal, as parsing the same time from text gives.
US_PER_S = 1e6


def resolve_rig(path: Path, rig: Rig | str | Path | None, what: str) -> Rig:
    """The rig for a recording file: ``rig`` if given, else a ``rig.toml`` beside ``path``.

    For a folder (ROS 2 bag) ``path/rig.toml`` is looked for first, then the one beside the folder.

    Raises:
        RecordingError: no rig given and none beside the file.
        RigError: the rig fails validation.
    """
    if isinstance(rig, Rig):
        return rig
    if rig is not None:
        return load_rig(Path(rig))
    candidates = ([path / RIG_TOML] if is_dir(path) else []) + [path.parent / RIG_TOML]
    for c in candidates:
        if is_file(c):
            return load_rig(c)
    raise RecordingError(
        f"{path}: no rig for this {what}; expected --rig RIG.toml, or a {RIG_TOML} beside it "
        f"(looked for {', '.join(str(c) for c in candidates)})"
    )


def check_batch_events(batch_events) -> int:
    if not is_int(batch_events) or batch_events < 1:
        raise ValueError(f"batch_events must be an integer >= 1, got {batch_events!r}")
    return int(batch_events)


class EventChecker:
    """Validate successive event batches of one stream against the rig's sensor size.

    Call it on each ``EVENT_DTYPE`` batch in order; it raises RecordingError at the first bad
    event (``"file [event i]: ..."``, i 0-based over the whole stream).
    """

    def __init__(self, path: Path, rig: Rig, stream: str = "event"):
        self.path = path
        self.width, self.height = rig.camera.width, rig.camera.height
        self.stream = stream
        self.n = 0
        self.prev_t = -math.inf

    def __call__(self, t, x, y, p) -> None:
        n0 = self.n

        def loc(i: int) -> tuple[str, str]:
            ref = f"{self.stream} {n0 + i}"
            return where(self.path, key=ref), ref

        check_events(t, x, y, p, self.prev_t, loc, self.width, self.height)
        if len(t):
            self.prev_t = float(t[-1])
        self.n += len(t)


def make_event_batch(t_s, x, y, p) -> np.ndarray:
    """``EVENT_DTYPE`` array from columns already validated (t seconds, p 0/1 or bool)."""
    ev = np.empty(len(t_s), dtype=EVENT_DTYPE)
    ev["t"], ev["x"], ev["y"], ev["p"] = t_s, x, y, p
    return ev



def _check_table(arr: np.ndarray, dtype: np.dtype, path: Path, key: str, quat: bool) -> np.ndarray:
    rows = np.stack([np.asarray(arr[n], dtype=np.float64) for n in dtype.names], axis=-1).reshape(-1, len(dtype.names))

    def loc(i: int) -> tuple[str, str]:
        return where(path, key=f"{key} {i}"), f"{key} {i}"

    check_timed_rows(rows, dtype.names, -math.inf, loc, quat=quat)
    out = np.empty(rows.shape[0], dtype=dtype)
    if quat and rows.shape[0]:
        rows[:, -4:] /= np.linalg.norm(rows[:, -4:], axis=1, keepdims=True)
    for j, n in enumerate(dtype.names):
        out[n] = rows[:, j]
    return out


def check_imu(imu: np.ndarray, path: Path, key: str = "imu") -> np.ndarray:
    """Validated ``IMU_DTYPE`` copy of ``imu`` (finite, strictly increasing t) or RecordingError."""
    return _check_table(imu, IMU_DTYPE, path, key, quat=False)


def check_poses(poses: np.ndarray, path: Path, key: str = "pose") -> np.ndarray:
    """Validated, normalised ``POSE_DTYPE`` copy of ``poses`` or RecordingError."""
    return _check_table(poses, POSE_DTYPE, path, key, quat=True)
