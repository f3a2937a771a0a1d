"""Recording folders: nvbm's interchange format, in the Event-Camera-Dataset layout.

A recording is a folder (DESIGN.md, "Recording folder")::

    events.txt       t x y p                    seconds, pixel column, pixel row, polarity 0/1
      or events.npz  arrays t (float64 s), x, y (uint16), p (uint8 0/1), as np.savez writes them
    imu.txt          t ax ay az gx gy gz        IMU clock; m/s^2 specific force in B; rad/s
    groundtruth.txt  t px py pz qx qy qz qw     T_LB (B in L), camera clock; optional
    rover_imu.txt    t ax ay az gx gy gz        optional: the rover's own IMU (its clock, frame R)
    rig.toml         the rig (calib.txt beside it supplies the camera when it has no [camera])

This module holds the folder: :func:`open_recording` finds its files and rig, :class:`Recording`
reads its streams on demand, :func:`read_events` streams either events file in fixed-size
batches, :func:`write_recording` writes a whole folder. The file formats are
:mod:`messages.formats.ecd` (the text tables) and :mod:`messages.formats.npz`, their shared
checks :mod:`messages.formats.checks`; any other format is opened through
:func:`messages.formats.open_any`. Events are streamed and never held whole in memory; every
violation is one :class:`RecordingError` ``"file:line: what was wrong; expected ..."``
(``"file [event i]: ..."`` for ``.npz``, 0-based).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import RecordingError
from .events import IMU_DTYPE
from .formats.checks import UINT16_LIMIT, check_batch_events, is_dir, is_file, is_int
from .formats.common import RIG_TOML, rebatch
from .formats.ecd import (
    CALIB_TXT,
    EVENTS_TXT,
    GROUNDTRUTH_TXT,
    IMU_TXT,
    ROVER_IMU_TXT,
    EventsTxtWriter,
    iter_events_txt,
    read_groundtruth,
    read_imu,
    read_rover_imu,
    txt_time_span,
    write_groundtruth_txt,
    write_imu_txt,
    write_rover_imu_txt,
)
from .formats.npz import EVENTS_NPZ, EventsNpzWriter, iter_events_npz, npz_time_span
from .rig import Rig, load_rig

__all__ = ["Recording", "open_recording", "read_events", "write_recording"]


def read_events(
    path: str | Path, *, width: int | None = None, height: int | None = None, batch_events: int = 1_000_000
) -> Iterator[np.ndarray]:
    """Stream the events of an ``events.txt`` or ``events.npz`` (chosen by suffix), validated.

    Args:
        path: the events file.
        width, height: sensor size in pixels; when given, every ``x < width`` and ``y < height``
            (otherwise they only have to fit uint16).
        batch_events: events per yielded batch (every batch has exactly this many but the last).

    Yields:
        ``EVENT_DTYPE`` arrays, time-ordered (non-decreasing t, checked across batches too).
        Memory stays at about one batch (plus one text block of at most 8 MiB).

    Raises:
        RecordingError: ``"file:line: ...; expected ..."`` (``"file [event i]: ..."`` for .npz)
        at the first bad line/event, when the file is missing, or has an unknown suffix. A
        missing file or bad suffix raises at the call; content errors while iterating.
    """
    path = Path(path)
    batch_events = check_batch_events(batch_events)
    for name, v in (("width", width), ("height", height)):
        if v is not None and (not is_int(v) or not 0 < v <= UINT16_LIMIT):
            raise ValueError(f"{name} must be a positive integer pixel count, got {v!r}")
    suffix = path.suffix.lower()
    if suffix not in (".txt", ".npz"):
        raise RecordingError(f"{path}: unknown events format {suffix!r}; expected .txt (t x y p) or .npz")
    if not is_file(path):
        raise RecordingError(f"{path}: no such events file")
    pieces = (iter_events_txt if suffix == ".txt" else iter_events_npz)(path, width, height, batch_events)
    return rebatch(pieces, batch_events)


# ---------------------------------------------------------------------------------------------
# The folder


@dataclass
class Recording:
    """An opened recording folder: its rig and where its streams are. Files are read on demand."""

    path: Path
    rig: Rig
    events_path: Path
    imu_path: Path | None
    groundtruth_path: Path | None
    rover_imu_path: Path | None = None

    def events(self, batch_events: int = 1_000_000) -> Iterator[np.ndarray]:
        """Stream the events (``EVENT_DTYPE`` batches), validated against the rig's sensor size."""
        cam = self.rig.camera
        return read_events(self.events_path, width=cam.width, height=cam.height, batch_events=batch_events)

    def imu(self) -> np.ndarray:
        """All IMU samples (``IMU_DTYPE``, IMU clock); an empty array when there is no imu.txt."""
        if self.imu_path is None:
            return np.empty(0, dtype=IMU_DTYPE)
        return read_imu(self.imu_path)

    def rover_imu(self) -> np.ndarray | None:
        """The rover's own IMU (``ROVER_IMU_DTYPE``, rover IMU clock, frame R), or None without
        ``rover_imu.txt`` (a static rover)."""
        if self.rover_imu_path is None:
            return None
        return read_rover_imu(self.rover_imu_path)

    def groundtruth(self) -> np.ndarray | None:
        """Ground-truth ``T_LB`` poses (``POSE_DTYPE``, camera clock), or None without groundtruth.txt."""
        if self.groundtruth_path is None:
            return None
        return read_groundtruth(self.groundtruth_path)

    def duration_s(self) -> tuple[float, float]:
        """(first, last) event time in seconds, read from the file's ends only.

        For text, the last line that reads as an event counts; a malformed tail is reported by
        :meth:`events`, not here.
        """
        if self.events_path.suffix.lower() == ".npz":
            return npz_time_span(self.events_path)
        return txt_time_span(self.events_path)


def open_recording(path: str | Path, rig: Rig | str | Path | None = None) -> Recording:
    """Open a recording folder.

    Args:
        path: the folder.
        rig: a :class:`Rig`, or the path of a ``rig.toml`` (a rig without ``[camera]`` takes the
            camera from the recording's ``calib.txt`` if there is one, else from a ``calib.txt``
            beside the rig file), or None for ``path/rig.toml``.

    Raises:
        RecordingError: the folder or its events are missing, or there is no rig (a folder with
            only a ``calib.txt`` needs a rig given: the landmarks are unknown).
            A ``rover_imu.txt`` with a rig that has no ``[rover_imu]`` table is an error too.
        RigError: the rig fails validation.
    """
    folder = Path(path)
    if not is_dir(folder):
        raise RecordingError(f"{folder}: no such recording folder")
    calib = folder / CALIB_TXT
    has_calib = is_file(calib)
    if rig is None:
        if is_file(folder / RIG_TOML):
            rig = load_rig(folder / RIG_TOML)
        elif has_calib:
            raise RecordingError(
                f"{folder}: has a {CALIB_TXT} but no {RIG_TOML}; the camera is known but the landmarks are "
                f"not: give a rig (--rig RIG.toml; one without [camera] uses this {CALIB_TXT})"
            )
        else:
            raise RecordingError(f"{folder}: no {RIG_TOML}; expected the rig beside the events (or --rig RIG.toml)")
    elif not isinstance(rig, Rig):
        rig = load_rig(Path(rig), calib=calib if has_calib else None)
    for name in (EVENTS_TXT, EVENTS_NPZ):
        if is_file(folder / name):
            events_path = folder / name
            break
    else:
        raise RecordingError(f"{folder}: no events; looked for {EVENTS_TXT} and {EVENTS_NPZ}")
    imu_path = folder / IMU_TXT
    if is_file(folder / ROVER_IMU_TXT) and rig.rover_imu is None:
        raise RecordingError(
            f"{folder / ROVER_IMU_TXT}: the rover's IMU is recorded but the rig ({rig.source}) has no [rover_imu] "
            "table; expected its mount R_LR/t_LR, clock offset and noise there (DESIGN.md, Calibration)"
        )
    gt_path = folder / GROUNDTRUTH_TXT
    rover_path = folder / ROVER_IMU_TXT
    return Recording(
        path=folder,
        rig=rig,
        events_path=events_path,
        imu_path=imu_path if is_file(imu_path) else None,
        groundtruth_path=gt_path if is_file(gt_path) else None,
        rover_imu_path=rover_path if is_file(rover_path) else None,
    )


def write_recording(
    path: str | Path,
    rig: Rig,
    events: np.ndarray | Iterable[np.ndarray],
    imu: np.ndarray | None,
    groundtruth: np.ndarray | None,
    *,
    fmt: str = "txt",
    overwrite: bool = False,
    rover_imu: np.ndarray | None = None,
) -> Path:
    """Write a recording folder: ``rig.toml``, events (``fmt`` "txt" or "npz"), ``imu.txt``, ``groundtruth.txt``.

    Args:
        path: the folder (created with its parents).
        rig: saved as ``rig.toml``.
        events: one ``EVENT_DTYPE`` array, or an iterable of time-ordered chunks (streamed to disk).
        imu: ``IMU_DTYPE`` array, or None for no ``imu.txt``.
        groundtruth: ``POSE_DTYPE`` array of ``T_LB``, or None for no ``groundtruth.txt``.
        fmt: "txt" (``events.txt``) or "npz" (``events.npz``).
        rover_imu: ``ROVER_IMU_DTYPE`` array of the rover's own IMU, or None for no ``rover_imu.txt``.
        overwrite: replace an existing recording in ``path``; its recording files that are not
            rewritten (the other events format, imu.txt, groundtruth.txt, rover_imu.txt) are removed so no stale
            stream is mixed in. Without it, a folder already holding any of them is an error.

    Returns:
        The folder.
    """
    if fmt not in ("txt", "npz"):
        raise ValueError(f"fmt must be 'txt' or 'npz', got {fmt!r}")
    folder = Path(path)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RecordingError(f"{folder}: cannot create the recording folder ({exc.strerror})") from None
    ours = (EVENTS_TXT, EVENTS_NPZ, IMU_TXT, GROUNDTRUTH_TXT, ROVER_IMU_TXT, RIG_TOML)
    existing = [name for name in ours if (folder / name).exists()]
    if existing and not overwrite:
        raise RecordingError(
            f"{folder}: already holds a recording ({', '.join(existing)}); expected an empty folder "
            "(or overwrite=True)"
        )
    events_name = EVENTS_TXT if fmt == "txt" else EVENTS_NPZ
    written = {RIG_TOML, events_name}
    if imu is not None:
        written.add(IMU_TXT)
    if groundtruth is not None:
        written.add(GROUNDTRUTH_TXT)
    if rover_imu is not None:
        written.add(ROVER_IMU_TXT)
    try:
        for name in existing:
            if name not in written:
                (folder / name).unlink()
        rig.save(folder / RIG_TOML)
    except OSError as exc:
        raise RecordingError(f"{folder}: cannot write ({exc.strerror})") from None
    writer_cls = EventsTxtWriter if fmt == "txt" else EventsNpzWriter
    with writer_cls(folder / events_name) as w:
        if isinstance(events, np.ndarray):
            w.write(events)
        else:
            for chunk in events:
                w.write(chunk)
    if imu is not None:
        write_imu_txt(folder / IMU_TXT, imu)
    if groundtruth is not None:
        write_groundtruth_txt(folder / GROUNDTRUTH_TXT, groundtruth)
    if rover_imu is not None:
        write_rover_imu_txt(folder / ROVER_IMU_TXT, rover_imu)
    return folder
