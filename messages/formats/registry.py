"""One reader interface for every recording format, chosen by what the path is.

``open_any(path, rig)`` looks at the path -- an ECD folder, an ``events.txt``/``events.npz`` file,
an ``.h5``/``.hdf5`` file, an ``.aedat4`` file, a ROS 1 ``.bag``, a ROS 2 bag folder
(``metadata.yaml`` with sqlite3 or mcap storage) -- and opens it with the backend in
:data:`FORMATS` (a registry like rosbags' ``STORAGE_PLUGINS``). Every backend returns an object
with the interface of :class:`messages.recording.Recording` (:class:`RecordingSource`).

A file's suffix chooses the backend, then its first bytes are checked against that format's
signature, so a mislabelled file is one clear RecordingError naming what it looks like instead.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from ..errors import RecordingError
from ..rig import Rig
from .checks import is_dir, is_file
from .ecd import EVENTS_TXT
from .npz import EVENTS_NPZ

__all__ = ["RecordingSource", "Opener", "FORMATS", "detect", "open_any", "sniff", "check_signature"]


@runtime_checkable
class RecordingSource(Protocol):
    """What the runner and the player read: the interface of :class:`messages.recording.Recording`."""

    path: Path
    rig: Rig

    def events(self, batch_events: int = 1_000_000) -> Iterator[np.ndarray]:
        """``EVENT_DTYPE`` batches, time-ordered, streamed (about one batch in memory)."""

    def imu(self) -> np.ndarray:
        """All IMU samples, ``IMU_DTYPE`` (IMU clock), empty when the recording has none."""

    def groundtruth(self) -> np.ndarray | None:
        """``POSE_DTYPE`` ground truth ``T_LB``, or None."""

    def rover_imu(self) -> np.ndarray | None:
        """The rover's own IMU, ``ROVER_IMU_DTYPE`` (rover IMU clock, frame R), or None (static rover)."""

    def duration_s(self) -> tuple[float, float]:
        """(first, last) event time, seconds."""


class Opener(Protocol):
    def __call__(
        self, path: Path, rig: Rig | str | Path | None, *, events_topic: str | None, imu_topic: str | None,
        rover_imu_topic: str | None = None,
    ) -> RecordingSource: ...


# ---------------------------------------------------------------------------------------------
# Signatures (first bytes) of the formats, to catch mislabelled files

_SIGNATURES: dict[str, tuple[bytes, ...]] = {
    "aedat4": (b"#!AER-DAT4.0",),
    "rosbag1": (b"#ROSBAG V2.0",),
    "hdf5": (b"\x89HDF\r\n\x1a\n",),
    "npz": (b"PK\x03\x04", b"PK\x05\x06"),
    "mcap": (b"\x89MCAP",),
    "sqlite3": (b"SQLite format 3\x00",),
}
_NAMES = {
    "aedat4": "an AEDAT4 file", "rosbag1": "a ROS 1 bag", "hdf5": "an HDF5 file", "npz": "a zip/.npz file",
    "mcap": "an MCAP file", "sqlite3": "an SQLite database", "ecd": "an ECD recording folder",
    "rosbag2": "a ROS 2 bag folder",
}
#: HDF5 allows a user block of 512 * 2^k bytes before its signature.
_HDF5_OFFSETS = (0, 512, 1024, 2048, 4096)


def sniff(path: Path) -> str | None:
    """The format a file's first bytes say it is ("aedat4", "rosbag1", "hdf5", ...), or None."""
    try:
        with open(path, "rb") as f:
            head = f.read(16)
            for kind, sigs in _SIGNATURES.items():
                if any(head.startswith(s) for s in sigs):
                    return kind
            for off in _HDF5_OFFSETS[1:]:
                f.seek(off)
                if f.read(8) == _SIGNATURES["hdf5"][0]:
                    return "hdf5"
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read ({exc.strerror})") from None
    return None


def check_signature(path: Path, kind: str) -> None:
    """Raise RecordingError unless ``path`` starts like a ``kind`` file (says what it looks like)."""
    got = sniff(path)
    if got == kind:
        return
    expected = _SIGNATURES[kind][0]
    seen = f"it looks like {_NAMES[got]}" if got else "its first bytes match no known format"
    raise RecordingError(
        f"{path}: not {_NAMES[kind]} ({seen}); expected a file starting with {expected!r}"
        + (" -- is it empty or truncated?" if path.stat().st_size < len(expected) else "")
    )


# ---------------------------------------------------------------------------------------------
# Backends


def _open_ecd(path: Path, rig, *, events_topic=None, imu_topic=None, rover_imu_topic=None) -> RecordingSource:
    """An ECD folder, or an ``events.txt``/``events.npz`` file (its folder's imu/groundtruth/rover_imu/rig)."""
    # Lazy like the other backends, and because messages.recording imports this package's format
    # modules (importing it here at the top would be a cycle through formats/__init__).
    from ..recording import open_recording

    if events_topic is not None or imu_topic is not None:
        raise RecordingError(f"{path}: an ECD recording has no topics; expected no --events-topic/--imu-topic")
    if rover_imu_topic is not None:
        raise RecordingError(f"{path}: an ECD recording has no topics (the rover's IMU is its rover_imu.txt); "
                             "expected no --rover-imu-topic")
    if path.is_dir():
        return open_recording(path, rig)
    rec = open_recording(path.parent, rig)
    rec.events_path = path
    return rec


def _open_hdf5(path, rig, *, events_topic=None, imu_topic=None, rover_imu_topic=None):
    from .hdf5 import open_hdf5

    return open_hdf5(path, rig, events_topic=events_topic, imu_topic=imu_topic, rover_imu_topic=rover_imu_topic)


def _open_aedat4(path, rig, *, events_topic=None, imu_topic=None, rover_imu_topic=None):
    from .aedat4 import open_aedat4

    return open_aedat4(path, rig, events_topic=events_topic, imu_topic=imu_topic, rover_imu_topic=rover_imu_topic)


def _open_rosbag(path, rig, *, events_topic=None, imu_topic=None, rover_imu_topic=None):
    from .rosbag import open_rosbag

    return open_rosbag(path, rig, events_topic=events_topic, imu_topic=imu_topic, rover_imu_topic=rover_imu_topic)


#: Backends keyed by what the path is (see :func:`detect`); each imports its module when called, so
#: h5py, aedat and rosbags are loaded only for their formats.
FORMATS: dict[str, Opener] = {
    "ecd": _open_ecd,
    "hdf5": _open_hdf5,
    "aedat4": _open_aedat4,
    "rosbag1": _open_rosbag,
    "rosbag2": _open_rosbag,
}

_SUFFIXES = {".h5": "hdf5", ".hdf5": "hdf5", ".aedat4": "aedat4", ".bag": "rosbag1", ".txt": "ecd", ".npz": "ecd"}


def detect(path: str | Path) -> str:
    """The :data:`FORMATS` key for ``path``: by folder contents or file suffix, checked by signature.

    Raises:
        RecordingError: the path does not exist, is of no known kind, or a file's content does
            not match its suffix (a ``.bag`` that is really HDF5, ...).
    """
    path = Path(path)
    if is_dir(path):
        if is_file(path / "metadata.yaml"):
            return "rosbag2"
        if is_file(path / EVENTS_TXT) or is_file(path / EVENTS_NPZ):
            return "ecd"
        raise RecordingError(
            f"{path}: not a recording folder; expected {EVENTS_TXT} or {EVENTS_NPZ} (ECD folder) or "
            "metadata.yaml (ROS 2 bag)"
        )
    if not is_file(path):
        raise RecordingError(f"{path}: no such recording file or folder")
    suffix = path.suffix.lower()
    if suffix in (".mcap", ".db3"):
        if is_file(path.parent / "metadata.yaml"):
            return "rosbag2"
        raise RecordingError(
            f"{path}: a ROS 2 bag file without its metadata.yaml; expected the bag folder "
            "(the one holding metadata.yaml)"
        )
    kind = _SUFFIXES.get(suffix)
    if kind is None:
        got = sniff(path)
        hint = f" (its content looks like {_NAMES[got]}: rename it)" if got else ""
        raise RecordingError(
            f"{path}: unknown recording format {suffix!r}{hint}; expected an ECD folder, events.txt, "
            ".npz, .h5/.hdf5, .aedat4, .bag or a ROS 2 bag folder"
        )
    if suffix == ".npz":
        check_signature(path, "npz")
    elif kind != "ecd":
        check_signature(path, kind)
    return kind


def open_any(
    path: str | Path,
    rig: Rig | str | Path | None = None,
    *,
    events_topic: str | None = None,
    imu_topic: str | None = None,
    rover_imu_topic: str | None = None,
) -> RecordingSource:
    """Open any readable recording (see :func:`detect`) as a :class:`RecordingSource`.

    Args:
        path: ECD folder, events file, ``.h5``/``.hdf5``, ``.aedat4``, ``.bag``, ROS 2 bag folder.
        rig: a :class:`Rig` or the path of a ``rig.toml``; None takes the ``rig.toml`` beside
            the file (inside the folder for folders) -- an error when there is none.
        events_topic, imu_topic: ROS topic (bags), stream name (AEDAT4) or group (HDF5) to read
            instead of the one found by type; None finds it.
        rover_imu_topic: the rover's own IMU: a ROS topic (bags) or HDF5 group; never found by
            type in a bag. An ECD folder's is its ``rover_imu.txt``, an HDF5 file's its
            ``rover_imu/`` group; AEDAT4 cannot hold one (an error when given).
    """
    path = Path(path)
    kind = detect(path)
    if rover_imu_topic is None:  # openers registered before the rover IMU take no such keyword
        return FORMATS[kind](path, rig, events_topic=events_topic, imu_topic=imu_topic)
    return FORMATS[kind](path, rig, events_topic=events_topic, imu_topic=imu_topic, rover_imu_topic=rover_imu_topic)
