"""AEDAT4 recordings (iniVation DV: DVXplorer, DAVIS) through the ``aedat`` decoder.

``aedat`` (a maintained Rust decoder) streams the file packet by packet as numpy arrays, so events
are never all in memory, and a truncated file (a recording cut by a crash or a full disk) is
read up to its last complete packet -- with a ``UserWarning`` -- instead of being refused.
(dv-processing's reader needs the file's closing index and refuses such files; the tests use
dv-processing's ``MonoCameraWriter``, DV's own writer, to make the sample files.)

Units: event and IMU timestamps are integer microseconds -> seconds. DV stores the
accelerometer in g and the gyroscope in deg/s; they are converted to m/s^2 with
:data:`DV_G_MS2` (the constant dv-processing's ``IMU.getAccelerations`` uses) and to rad/s.

The event stream is the first stream of type ``events`` (or the one named ``events_topic``),
the IMU the first ``imus`` stream (or ``imu_topic``). The IMU and the time span need a pass
over the file (no index is read); they are scanned together once and cached.

An AEDAT4 file holds the streams of one DV camera (its events and its own IMU): it cannot hold a
second vehicle's IMU, so a moving rover's IMU is never read from one (:meth:`Aedat4Recording.rover_imu`
is None; asking for ``--rover-imu-topic`` is a RecordingError). Convert to an ECD folder or HDF5 and
add the rover's ``rover_imu.txt`` / ``rover_imu/`` there.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import RecordingError
from ..events import IMU_DTYPE
from ..rig import Rig
from .checks import EventChecker, check_batch_events, check_imu
from .common import US_PER_S, make_event_batch, rebatch, resolve_rig

__all__ = ["Aedat4Recording", "open_aedat4", "DV_G_MS2"]

#: m/s^2 per g in DV's IMU packets (dv-processing: ``IMU.getAccelerations() = accelerometer * 9.81007``).
DV_G_MS2 = 9.81007
_DEG = math.pi / 180.0


def _decoder(path: Path):
    import aedat

    try:
        return aedat.Decoder(str(path))
    except (RuntimeError, OSError) as exc:
        raise RecordingError(f"{path}: not a readable AEDAT4 file ({exc}); expected an AEDAT4 (DV) recording") from None


def _streams(path: Path) -> dict[int, dict]:
    return _decoder(path).id_to_stream()


def _pick(streams: dict[int, dict], kind: str, name: str | None, path: Path, what: str) -> int | None:
    """Stream id of type ``kind`` (``name`` = its id or its position among that kind)."""
    ids = sorted(i for i, s in streams.items() if s.get("type") == kind)
    if name is None:
        return ids[0] if ids else None
    if name.isdigit() and int(name) in ids:
        return int(name)
    have = ", ".join(f"{i} ({streams[i].get('type')})" for i in sorted(streams))
    raise RecordingError(f"{path}: no {what} stream {name!r}; expected one of the {kind} stream ids (streams: {have})")


def _packets(path: Path) -> Iterator[dict]:
    """The file's packets; a truncated tail ends the iteration with a warning."""
    it = iter(_decoder(path))
    n = 0
    while True:
        try:
            packet = next(it)
        except StopIteration:
            return
        except RuntimeError as exc:
            warnings.warn(f"{path}: unreadable after packet {n} ({exc}); using the {n} complete packets "
                          "before it (is the file truncated?)", stacklevel=3)
            return
        n += 1
        yield packet


@dataclass
class Aedat4Recording:
    """An opened AEDAT4 recording (``Recording`` interface)."""

    path: Path
    rig: Rig
    events_stream: int
    imu_stream: int | None
    _scan: tuple[np.ndarray, float, float] | None = field(default=None, repr=False)

    def events(self, batch_events: int = 1_000_000) -> Iterator[np.ndarray]:
        """Stream ``EVENT_DTYPE`` batches of exactly ``batch_events`` (the last fewer), validated."""
        batch_events = check_batch_events(batch_events)
        return rebatch(self._pieces(), batch_events)

    def _pieces(self) -> Iterator[np.ndarray]:
        check = EventChecker(self.path, self.rig)
        for packet in _packets(self.path):
            if packet["stream_id"] != self.events_stream or "events" not in packet:
                continue
            ev = packet["events"]
            t = ev["t"].astype(np.float64) / US_PER_S
            x, y, p = ev["x"], ev["y"], ev["on"].view(np.uint8)
            check(t, x, y, p)
            yield make_event_batch(t, x, y, p)

    def _scanned(self) -> tuple[np.ndarray, float, float]:
        if self._scan is None:
            imus, first, last = [], math.nan, math.nan
            for packet in _packets(self.path):
                sid = packet["stream_id"]
                if sid == self.events_stream and "events" in packet and packet["events"].shape[0]:
                    t = packet["events"]["t"]
                    first = float(t[0]) / US_PER_S if math.isnan(first) else first
                    last = float(t[-1]) / US_PER_S
                elif sid == self.imu_stream and "imus" in packet:
                    imus.append(packet["imus"])
            raw = np.concatenate(imus) if imus else None
            imu = np.empty(0 if raw is None else raw.shape[0], IMU_DTYPE)
            if raw is not None:
                imu["t"] = raw["t"].astype(np.float64) / US_PER_S
                for k, src in zip(("ax", "ay", "az"), ("accelerometer_x", "accelerometer_y", "accelerometer_z")):
                    imu[k] = raw[src].astype(np.float64) * DV_G_MS2
                for k, src in zip(("gx", "gy", "gz"), ("gyroscope_x", "gyroscope_y", "gyroscope_z")):
                    imu[k] = raw[src].astype(np.float64) * _DEG
                imu = check_imu(imu, self.path, "imu sample")
            self._scan = (imu, first, last)
        return self._scan

    def imu(self) -> np.ndarray:
        """All IMU samples (``IMU_DTYPE``: m/s^2, rad/s, seconds); empty without an IMU stream."""
        return self._scanned()[0].copy()

    def groundtruth(self) -> None:
        """AEDAT4 files carry no ground truth here: None."""
        return None

    def rover_imu(self) -> None:
        """An AEDAT4 file cannot hold the rover's IMU: None."""
        return None

    def duration_s(self) -> tuple[float, float]:
        """(first, last) event time, seconds (one pass over the file, cached)."""
        _, first, last = self._scanned()
        if math.isnan(first):
            raise RecordingError(f"{self.path}: no events in stream {self.events_stream}")
        return first, last


def open_aedat4(path: str | Path, rig: Rig | str | Path | None = None, *, events_topic: str | None = None,
                imu_topic: str | None = None, rover_imu_topic: str | None = None) -> Aedat4Recording:
    """Open an AEDAT4 file. ``events_topic``/``imu_topic`` select a stream by its id.

    Raises:
        RecordingError: not AEDAT4, no event stream, a sensor size that differs from the rig's,
            no rig; any ``rover_imu_topic`` (AEDAT4 cannot hold the rover's IMU).
    """
    path = Path(path)
    if rover_imu_topic is not None:
        raise RecordingError(
            f"{path}: an AEDAT4 file holds one camera's streams and cannot hold the rover's IMU "
            f"(--rover-imu-topic {rover_imu_topic!r}); expected an ECD folder with rover_imu.txt, an HDF5 file "
            "with a rover_imu/ group or a ROS bag (nvbm convert the AEDAT4 file, then add the rover's IMU)"
        )
    streams = _streams(path)
    rig = resolve_rig(path, rig, "AEDAT4 file")
    ev_id = _pick(streams, "events", events_topic, path, "event")
    if ev_id is None:
        have = ", ".join(f"{i} ({s.get('type')})" for i, s in sorted(streams.items())) or "none"
        raise RecordingError(f"{path}: no event stream (streams: {have}); expected an 'events' stream")
    s = streams[ev_id]
    cam = rig.camera
    if (s.get("width"), s.get("height")) != (cam.width, cam.height):
        raise RecordingError(
            f"{path}: event stream {ev_id} is {s.get('width')}x{s.get('height')} but the rig's camera is "
            f"{cam.width}x{cam.height} ({rig.source}); expected the rig of this sensor"
        )
    imu_id = _pick(streams, "imus", imu_topic, path, "IMU")
    return Aedat4Recording(path, rig, ev_id, imu_id)
