"""Helpers shared by the format readers and writers: the rig beside a file, batching, units.

Every reader yields the project's ``EVENT_DTYPE`` batches (t float64 seconds, x/y uint16,
p uint8 0/1) of a fixed size (:func:`rebatch`), validated with the checks in
:mod:`messages.formats.checks`: pixels inside the rig's sensor, polarity 0/1, finite
non-decreasing times across batches. The streaming events writers (``events.txt``,
``events.npz``) share their validation and bookkeeping (:class:`EventsWriterBase`).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..errors import RecordingError, where
from ..events import EVENT_DTYPE
from ..rig import Rig, load_rig
from .checks import as_structured, check_events, is_dir, is_file

__all__ = ["RIG_TOML", "EVENT_COLUMNS", "US_PER_S", "resolve_rig", "make_event_batch", "rebatch", "EventsWriterBase"]

#: The rig file of a recording: inside an ECD folder, or beside any other recording file.
RIG_TOML = "rig.toml"

EVENT_COLUMNS = ("t", "x", "y", "p")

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


def make_event_batch(t_s, x, y, p) -> np.ndarray:
    """``EVENT_DTYPE`` array from columns already validated (t seconds, p 0/1 or bool)."""
    ev = np.empty(len(t_s), dtype=EVENT_DTYPE)
    ev["t"], ev["x"], ev["y"], ev["p"] = t_s, x, y, p
    return ev


def rebatch(pieces: Iterator[np.ndarray], batch_events: int) -> Iterator[np.ndarray]:
    """Regroup a stream of event arrays into batches of exactly ``batch_events`` (last: fewer)."""
    buf: list[np.ndarray] = []
    n = 0
    for piece in pieces:
        buf.append(piece)
        n += piece.shape[0]
        if n < batch_events:
            continue
        merged = np.concatenate(buf) if len(buf) > 1 else buf[0]
        full = (n // batch_events) * batch_events
        for s in range(0, full, batch_events):
            yield merged[s : s + batch_events]
        buf, n = ([merged[full:]], n - full) if n > full else ([], 0)
    if n:
        yield np.concatenate(buf) if len(buf) > 1 else buf[0]


class EventsWriterBase:
    """Validation and bookkeeping common to the streaming events writers."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.n_events = 0
        self._last_t = -math.inf
        self._closed = False

    def _validated(self, events) -> np.ndarray:
        if self._closed:
            raise RecordingError(f"{self.path}: write after close")
        ev = as_structured(events, EVENT_DTYPE, self.path, "events")
        n0 = self.n_events

        def loc(i: int) -> tuple[str, str]:
            return f"writing {where(self.path, key=f'event {n0 + i}')}", f"event {n0 + i}"

        check_events(ev["t"], ev["x"], ev["y"], ev["p"], self._last_t, loc, None, None)
        if ev.dtype != EVENT_DTYPE:
            conv = np.empty(ev.shape[0], dtype=EVENT_DTYPE)
            for name in EVENT_COLUMNS:
                conv[name] = ev[name]
            ev = conv
        if ev.shape[0]:
            self._last_t = float(ev["t"][-1])
        self.n_events += ev.shape[0]
        return ev

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        # Always finalise: what was written so far is a valid, time-ordered recording.
        self.close()
