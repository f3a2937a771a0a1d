"""HDF5 event recordings (the common event-camera layout, as DSEC and its tools write it).

Layout read (``t`` integer microseconds; every dataset 1-D)::

    events/x  events/y       pixel column / row (integer)
    events/p                 polarity 0/1 (integer or bool)
    events/t                 integer microseconds (any integer dtype)
    t_offset                 optional scalar, integer microseconds added to every t (events, imu, groundtruth)

and, optionally, nvbm's own groups (what :func:`write_hdf5` writes, so ``nvbm convert`` round-trips)::

    imu/t                    integer microseconds, IMU clock (+ t_offset)
    imu/ax imu/ay imu/az     specific force in B, m/s^2 (float)
    imu/gx imu/gy imu/gz     angular rate in B, rad/s (float)
    groundtruth/t            integer microseconds, camera clock (+ t_offset)
    groundtruth/px .. /pz    position of T_LB, m;  groundtruth/qx .. /qw  quaternion, scalar last
    rover_imu/t .. /gz       the rover's own IMU, as imu/ (rover IMU clock + t_offset, frame R;
                             needs the rig's [rover_imu] table)

Events are read a batch at a time by slicing (h5py reads only that part of the file). Times are
``(t + t_offset) / 1e6`` seconds (a division: the exact decimal, as a text file of the same
microseconds reads), so sub-microsecond times are rounded by the writer.

Damage: a file h5py cannot open (truncated, not HDF5) is one RecordingError. A file whose event
datasets differ in length (a writer killed between appends) is read up to the shortest with a
``UserWarning``; a chunk that fails to read mid-stream ends the stream with a warning after the
events read so far (h5py cannot read past a damaged chunk).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import RecordingError, where
from ..events import IMU_DTYPE, POSE_DTYPE, ROVER_IMU_DTYPE
from ..rig import Rig
from .checks import EventChecker, check_batch_events, check_imu, check_poses
from .common import US_PER_S, make_event_batch, rebatch, resolve_rig

__all__ = ["Hdf5Recording", "open_hdf5", "Hdf5Writer", "write_hdf5", "EVENTS_GROUP", "IMU_GROUP", "GROUNDTRUTH_GROUP",
           "ROVER_IMU_GROUP"]

EVENTS_GROUP = "events"
IMU_GROUP = "imu"
GROUNDTRUTH_GROUP = "groundtruth"
ROVER_IMU_GROUP = "rover_imu"
_EVENT_FIELDS = ("x", "y", "p", "t")


def _h5py():
    import h5py

    return h5py


def _open_file(path: Path):
    h5py = _h5py()
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        msg = str(exc)
        hint = " (the file is truncated)" if "truncated" in msg else ""
        raise RecordingError(f"{path}: not a readable HDF5 file{hint} ({msg}); expected an HDF5 file") from None


def _t_offset_us(f, path: Path) -> int:
    if "t_offset" not in f:
        return 0
    d = f["t_offset"]
    try:
        v = np.asarray(d[()])
    except (OSError, TypeError) as exc:
        raise RecordingError(f"{where(path, key='t_offset')}: unreadable ({exc})") from None
    if v.size != 1 or v.dtype.kind not in "iu":
        raise RecordingError(f"{where(path, key='t_offset')}: {v.dtype} shape {v.shape}; expected one integer (microseconds)")
    return int(v.reshape(()))


def _dataset(f, path: Path, group: str, name: str, kinds: str, expected: str):
    key = f"{group}/{name}"
    if key not in f:
        raise RecordingError(f"{where(path, key=key)}: missing; expected a 1-D dataset of {expected}")
    d = f[key]
    h5py = _h5py()
    if not isinstance(d, h5py.Dataset) or d.ndim != 1 or d.dtype.kind not in kinds:
        dt = getattr(d, "dtype", "a group")
        raise RecordingError(f"{where(path, key=key)}: {dt} shape {getattr(d, 'shape', None)}; expected a 1-D dataset of {expected}")
    return d


def _event_datasets(f, path: Path, group: str) -> tuple[list, int]:
    specs = {"x": ("iu", "integer pixel columns"), "y": ("iu", "integer pixel rows"),
             "p": ("iub", "polarity 0/1"), "t": ("iu", "integer microseconds")}
    if group not in f:
        raise RecordingError(
            f"{path}: no '{group}' group; expected datasets {group}/x, {group}/y, {group}/p, {group}/t (t in µs)"
        )
    ds = [_dataset(f, path, group, n, *specs[n]) for n in _EVENT_FIELDS]
    lengths = [d.shape[0] for d in ds]
    n = min(lengths)
    if len(set(lengths)) > 1:
        desc = ", ".join(f"{k}={m}" for k, m in zip(_EVENT_FIELDS, lengths))
        warnings.warn(f"{path}: event datasets differ in length ({desc}); reading the first {n} events "
                      "(is the file truncated?)", stacklevel=3)
    return ds, n


def _read_table(f, path: Path, group: str, dtype: np.dtype, t_offset: int) -> np.ndarray | None:
    if group not in f:
        return None
    cols = {}
    for name in dtype.names:
        kinds = "iu" if name == "t" else "fiu"
        cols[name] = _dataset(f, path, group, name, kinds, "integer microseconds" if name == "t" else "numbers")
    n = min(d.shape[0] for d in cols.values())
    if len({d.shape[0] for d in cols.values()}) > 1:
        warnings.warn(f"{path} [{group}]: datasets differ in length; reading the first {n} rows", stacklevel=3)
    out = np.empty(n, dtype=dtype)
    try:
        for name, d in cols.items():
            v = d[:n]
            out[name] = (v.astype(np.int64) + t_offset) / US_PER_S if name == "t" else v
    except OSError as exc:
        raise RecordingError(f"{where(path, key=group)}: read failed ({exc})") from None
    return out


@dataclass
class Hdf5Recording:
    """An opened HDF5 recording (``Recording`` interface); the file is opened again on each read."""

    path: Path
    rig: Rig
    events_group: str = EVENTS_GROUP
    imu_group: str = IMU_GROUP
    n_events: int = field(default=0)
    rover_imu_group: str = ROVER_IMU_GROUP

    def events(self, batch_events: int = 1_000_000) -> Iterator[np.ndarray]:
        """Stream ``EVENT_DTYPE`` batches of exactly ``batch_events`` (the last fewer), validated."""
        batch_events = check_batch_events(batch_events)
        return rebatch(self._pieces(batch_events), batch_events)

    def _pieces(self, batch: int) -> Iterator[np.ndarray]:
        check = EventChecker(self.path, self.rig)
        with _open_file(self.path) as f:
            t_offset = _t_offset_us(f, self.path)
            ds, n = _event_datasets(f, self.path, self.events_group)
            for off in range(0, n, batch):
                end = min(off + batch, n)
                try:
                    x, y, p, t_us = (d[off:end] for d in ds)
                except OSError as exc:
                    warnings.warn(f"{where(self.path, key=f'event {off}')}: read failed ({exc}); the stream "
                                  f"ends after {off} events (is the file damaged?)", stacklevel=2)
                    return
                t = (t_us.astype(np.int64) + t_offset) / US_PER_S
                check(t, x, y, p)
                yield make_event_batch(t, x, y, p)

    def imu(self) -> np.ndarray:
        """All IMU samples of ``imu/`` (``IMU_DTYPE``); empty when the file has no such group."""
        with _open_file(self.path) as f:
            imu = _read_table(f, self.path, self.imu_group, IMU_DTYPE, _t_offset_us(f, self.path))
        return np.empty(0, IMU_DTYPE) if imu is None else check_imu(imu, self.path, f"{self.imu_group} sample")

    def rover_imu(self) -> np.ndarray | None:
        """The rover's own IMU from ``rover_imu/`` (``ROVER_IMU_DTYPE``, rover IMU clock), or None."""
        with _open_file(self.path) as f:
            imu = _read_table(f, self.path, self.rover_imu_group, ROVER_IMU_DTYPE, _t_offset_us(f, self.path))
        return None if imu is None else check_imu(imu, self.path, f"{self.rover_imu_group} sample")

    def groundtruth(self) -> np.ndarray | None:
        """``groundtruth/`` poses (``POSE_DTYPE``), or None."""
        with _open_file(self.path) as f:
            gt = _read_table(f, self.path, GROUNDTRUTH_GROUP, POSE_DTYPE, _t_offset_us(f, self.path))
        return None if gt is None else check_poses(gt, self.path, f"{GROUNDTRUTH_GROUP} row")

    def duration_s(self) -> tuple[float, float]:
        """(first, last) event time in seconds, from the two ends of ``events/t``."""
        with _open_file(self.path) as f:
            t_offset = _t_offset_us(f, self.path)
            ds, n = _event_datasets(f, self.path, self.events_group)
            if n == 0:
                raise RecordingError(f"{where(self.path, key=self.events_group + '/t')}: no events")
            t = ds[3]
            return (int(t[0]) + t_offset) / US_PER_S, (int(t[n - 1]) + t_offset) / US_PER_S


def open_hdf5(path: str | Path, rig: Rig | str | Path | None = None, *, events_topic: str | None = None,
              imu_topic: str | None = None, rover_imu_topic: str | None = None) -> Hdf5Recording:
    """Open an HDF5 recording; ``events_topic``/``imu_topic``/``rover_imu_topic`` name other groups
    than events/imu/rover_imu.

    Raises:
        RecordingError: not HDF5, truncated, no events group or a malformed one, no rig, a
            ``rover_imu`` group with a rig that has no ``[rover_imu]`` table.
    """
    path = Path(path)
    rig = resolve_rig(path, rig, "HDF5 file")
    events_group = events_topic or EVENTS_GROUP
    imu_group = imu_topic or IMU_GROUP
    with _open_file(path) as f:
        _, n = _event_datasets(f, path, events_group)
        if imu_topic is not None and imu_group not in f:
            raise RecordingError(f"{path}: no IMU group '{imu_group}'; groups are {', '.join(sorted(f.keys()))}")
        rover_group = rover_imu_topic or ROVER_IMU_GROUP
        if rover_imu_topic is not None and rover_group not in f:
            raise RecordingError(
                f"{path}: no rover IMU group '{rover_group}'; groups are {', '.join(sorted(f.keys()))}"
            )
        if rover_group in f and rig.rover_imu is None:
            raise RecordingError(
                f"{where(path, key=rover_group)}: the rover's IMU is recorded but the rig ({rig.source}) has no "
                "[rover_imu] table; expected its mount R_LR/t_LR, clock offset and noise there"
            )
    return Hdf5Recording(path, rig, events_group, imu_group, n, rover_group)


# ---------------------------------------------------------------------------------------------
# Writer


class Hdf5Writer:
    """Stream events into an HDF5 file in the layout above (resizable, chunked datasets).

    ``t`` is stored as int64 microseconds (rounded to the nearest), ``x``/``y`` uint16,
    ``p`` uint8; ``t_offset`` = 0. IMU and ground truth are written whole with
    :meth:`write_imu` / :meth:`write_groundtruth`.
    """

    def __init__(self, path: str | Path, *, chunk: int = 1 << 16, compression: str | None = None):
        h5py = _h5py()
        self.path = Path(path)
        try:
            self._f = h5py.File(self.path, "w")
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot write ({exc})") from None
        g = self._f.create_group(EVENTS_GROUP)
        types = {"x": np.uint16, "y": np.uint16, "p": np.uint8, "t": np.int64}
        self._ds = {k: g.create_dataset(k, shape=(0,), maxshape=(None,), dtype=types[k], chunks=(chunk,),
                                        compression=compression) for k in _EVENT_FIELDS}
        self._f.create_dataset("t_offset", data=np.int64(0))
        self.n_events = 0
        self._last_us = None

    def write(self, events: np.ndarray) -> None:
        """Append a time-ordered ``EVENT_DTYPE`` chunk."""
        n = events.shape[0]
        if n == 0:
            return
        t_us = np.rint(np.asarray(events["t"], np.float64) * US_PER_S).astype(np.int64)
        if np.any(np.diff(t_us) < 0) or (self._last_us is not None and t_us[0] < self._last_us):
            raise RecordingError(f"writing {self.path}: events go back in time; expected non-decreasing t")
        cols = {"x": events["x"], "y": events["y"], "p": events["p"], "t": t_us}
        for k, d in self._ds.items():
            d.resize((self.n_events + n,))
            d[self.n_events :] = cols[k]
        self.n_events += n
        self._last_us = int(t_us[-1])

    def _write_table(self, group: str, arr: np.ndarray, dtype: np.dtype) -> None:
        g = self._f.create_group(group)
        for name in dtype.names:
            v = np.rint(arr["t"] * US_PER_S).astype(np.int64) if name == "t" else np.asarray(arr[name], np.float64)
            g.create_dataset(name, data=v)

    def write_imu(self, imu: np.ndarray) -> None:
        """Write ``IMU_DTYPE`` samples as ``imu/`` (t rounded to µs)."""
        self._write_table(IMU_GROUP, imu, IMU_DTYPE)

    def write_rover_imu(self, imu: np.ndarray) -> None:
        """Write ``ROVER_IMU_DTYPE`` samples as ``rover_imu/`` (t rounded to µs)."""
        self._write_table(ROVER_IMU_GROUP, imu, ROVER_IMU_DTYPE)

    def write_groundtruth(self, poses: np.ndarray) -> None:
        """Write ``POSE_DTYPE`` poses as ``groundtruth/`` (t rounded to µs)."""
        self._write_table(GROUNDTRUTH_GROUP, poses, POSE_DTYPE)

    def close(self) -> None:
        if self._f.id.valid:
            self._f.close()

    def __enter__(self) -> "Hdf5Writer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_hdf5(path: str | Path, events, imu: np.ndarray | None = None, groundtruth: np.ndarray | None = None,
               rover_imu: np.ndarray | None = None) -> Path:
    """Write events (one array or an iterable of chunks), IMU, ground truth and the rover's IMU to an HDF5 file."""
    with Hdf5Writer(path) as w:
        for chunk in ([events] if isinstance(events, np.ndarray) else events):
            w.write(chunk)
        if imu is not None:
            w.write_imu(imu)
        if groundtruth is not None:
            w.write_groundtruth(groundtruth)
        if rover_imu is not None:
            w.write_rover_imu(rover_imu)
    return Path(path)
