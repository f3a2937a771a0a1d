"""The ``events.npz`` format: events as the arrays t, x, y, p of a zip that plain ``np.load`` reads.

nvbm's compact alternative to ``events.txt`` in a recording folder (the IMU and ground truth stay
text): ``t`` float64 seconds, ``x``/``y`` integer pixels (uint16), ``p`` integer polarity 0/1
(uint8), as ``np.savez`` writes them. The reader streams each ``.npy`` member incrementally out of
the zip (stored or deflated; ``.npy`` format 1.0 or 2.0), a batch at a time, and the first/last
time is read from the member's ends only. The writer appends chunks to raw part files and
assembles the zip on close, so memory stays at one chunk either way. Everything read or written
is checked with :mod:`messages.formats.checks`; a violation is one RecordingError
``"file [event i]: ..."`` (0-based) or ``"file [x]: ..."`` for a member. It shares nothing with
the text parser of :mod:`messages.formats.ecd` but the writers' common base, hence its own module.
"""

from __future__ import annotations

import math
import os
import shutil
import struct
import tempfile
import zipfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import RecordingError, where
from ..events import EVENT_DTYPE
from .checks import check_events
from .common import EVENT_COLUMNS, EventsWriterBase

EVENTS_NPZ = "events.npz"


#: What reading a damaged zip member raises besides BadZipFile: a corrupt deflate stream
#: (zlib.error), a cut archive (EOFError, struct.error), an unknown compression method
#: (NotImplementedError), an encrypted member (RuntimeError), a bad .npy header (ValueError).
_ZIP_ERRORS = (OSError, zipfile.BadZipFile, EOFError, zlib.error, struct.error, NotImplementedError, RuntimeError,
               ValueError)


@dataclass
class _NpyMember:
    """An opened ``.npy`` member of a zip, positioned at its data."""

    name: str
    file: object
    dtype: np.dtype
    n: int


def _open_npy_member(zf: zipfile.ZipFile, path: Path, name: str) -> _NpyMember:
    member = f"{name}.npy"
    try:
        f = zf.open(member)
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _fortran, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, _fortran, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise ValueError(f"unsupported .npy format version {version}")
    except KeyError:
        raise RecordingError(
            f"{where(path, key=name)}: array missing; expected arrays {', '.join(EVENT_COLUMNS)} "
            "(np.savez(path, t=..., x=..., y=..., p=...))"
        ) from None
    except _ZIP_ERRORS as exc:
        raise RecordingError(f"{where(path, key=name)}: not a readable .npy array ({exc})") from None
    if len(shape) != 1 or dtype.hasobject:
        raise RecordingError(f"{where(path, key=name)}: shape {shape} dtype {dtype}; expected a 1-D numeric array")
    kinds = {"t": "f", "x": "iu", "y": "iu", "p": "iub"}[name]
    if dtype.kind not in kinds:
        expected = {"t": "float64 seconds", "x": "integer pixel columns (uint16)",
                    "y": "integer pixel rows (uint16)", "p": "integer polarity 0/1 (uint8)"}[name]
        raise RecordingError(f"{where(path, key=name)}: dtype {dtype}; expected {expected}")
    return _NpyMember(name, f, dtype, int(shape[0]))


def _read_exact(member: _NpyMember, path: Path, count: int) -> np.ndarray:
    nbytes = count * member.dtype.itemsize
    try:
        buf = member.file.read(nbytes)
    except _ZIP_ERRORS as exc:
        raise RecordingError(f"{where(path, key=member.name)}: read failed ({exc})") from None
    if len(buf) != nbytes:
        raise RecordingError(f"{where(path, key=member.name)}: array data truncated; expected {member.n} values")
    return np.frombuffer(buf, dtype=member.dtype)


def _open_zip(path: Path) -> zipfile.ZipFile:
    try:
        return zipfile.ZipFile(path)
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read ({exc.strerror})") from None
    except _ZIP_ERRORS as exc:
        raise RecordingError(f"{path}: not a valid .npz (zip) file ({exc}); is it truncated?") from None


# ---------------------------------------------------------------------------------------------
# Events: the streaming reader (messages.recording.read_events checks its arguments and rebatches)


def iter_events_npz(path: Path, width, height, batch_events: int) -> Iterator[np.ndarray]:
    """Validated ``EVENT_DTYPE`` pieces of ``events.npz`` in file order (errors name the event index)."""
    with _open_zip(path) as zf:
        members = [_open_npy_member(zf, path, name) for name in EVENT_COLUMNS]
        try:
            n = members[0].n
            for m in members[1:]:
                if m.n != n:
                    raise RecordingError(
                        f"{where(path, key=m.name)}: {m.n} values but t has {n}; expected arrays of equal length"
                    )
            prev_t, off = -math.inf, 0
            while off < n:
                count = min(batch_events, n - off)
                t, x, y, p = (_read_exact(m, path, count) for m in members)

                def loc(i: int, off=off) -> tuple[str, str]:
                    return where(path, key=f"event {off + i}"), f"event {off + i}"

                check_events(t, x, y, p, prev_t, loc, width, height)
                ev = np.empty(count, dtype=EVENT_DTYPE)
                ev["t"], ev["x"], ev["y"], ev["p"] = t, x, y, p
                prev_t, off = float(t[-1]), off + count
                yield ev
        finally:
            for m in members:
                m.file.close()


def npz_time_span(path: Path) -> tuple[float, float]:
    """(first, last) event time of an ``events.npz`` from the ends of its ``t`` member only."""
    with _open_zip(path) as zf:
        m = _open_npy_member(zf, path, "t")
        try:
            if m.n == 0:
                raise RecordingError(f"{where(path, key='t')}: no events")
            data_start = m.file.tell()  # position in the member, after the .npy header
            first = float(_read_exact(m, path, 1)[0])
            info = zf.getinfo("t.npy")
            last_at = data_start + (m.n - 1) * m.dtype.itemsize
            if info.compress_type == zipfile.ZIP_STORED:
                # Seek in the zip itself: a member's seek would read through the whole array.
                with open(path, "rb") as raw:
                    raw.seek(info.header_offset)
                    local = raw.read(30)
                    name_len, extra_len = struct.unpack("<HH", local[26:30])
                    raw.seek(info.header_offset + 30 + name_len + extra_len + last_at)
                    buf = raw.read(m.dtype.itemsize)
            else:
                m.file.seek(last_at)
                buf = m.file.read(m.dtype.itemsize)
        except _ZIP_ERRORS as exc:
            raise RecordingError(f"{where(path, key='t')}: read failed ({exc})") from None
        finally:
            m.file.close()
        if len(buf) != m.dtype.itemsize:
            raise RecordingError(f"{where(path, key='t')}: array data truncated; expected {m.n} values")
        return first, float(np.frombuffer(buf, dtype=m.dtype)[0])


# ---------------------------------------------------------------------------------------------
# Writer


class EventsNpzWriter(EventsWriterBase):
    """Stream events to an ``events.npz`` that plain ``np.load`` reads (arrays t, x, y, p).

    Chunks are appended to one raw part file per field in a hidden temporary folder beside
    ``path``; :meth:`close` assembles the zip (uncompressed, like ``np.savez``) by copying the
    parts, writes it under a temporary name and renames it into place, so ``path`` is never a
    half-written archive. Memory stays at one chunk.
    """

    def __init__(self, path: str | Path):
        super().__init__(path)
        try:
            self._dir = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", suffix=".parts", dir=self.path.parent))
            self._parts = {name: open(self._dir / f"{name}.raw", "wb") for name in EVENT_COLUMNS}
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot write ({exc.strerror})") from None

    def write(self, events: np.ndarray) -> None:
        """Append ``events`` (``EVENT_DTYPE``, (N,), not before the last event written)."""
        ev = self._validated(events)
        try:
            for name in EVENT_COLUMNS:
                self._parts[name].write(np.ascontiguousarray(ev[name], dtype=EVENT_DTYPE[name].newbyteorder("<")).data)
        except OSError as exc:
            raise RecordingError(f"{self.path}: write failed ({exc.strerror})") from None

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        try:
            for f in self._parts.values():
                f.close()
            with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
                for name in EVENT_COLUMNS:
                    dtype = EVENT_DTYPE[name].newbyteorder("<")
                    header = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
                              "shape": (self.n_events,)}
                    with zf.open(f"{name}.npy", "w", force_zip64=True) as out:
                        np.lib.format.write_array_header_1_0(out, header)
                        with open(self._dir / f"{name}.raw", "rb") as src:
                            shutil.copyfileobj(src, out, 1 << 20)
            os.replace(tmp, self.path)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise RecordingError(f"{self.path}: write failed ({exc.strerror})") from None
        finally:
            shutil.rmtree(self._dir, ignore_errors=True)


def write_events_npz(path: str | Path, events: np.ndarray) -> None:
    """Write an ``EVENT_DTYPE`` array (N,), time-ordered, as ``events.npz`` (arrays t, x, y, p)."""
    with EventsNpzWriter(path) as w:
        w.write(events)
