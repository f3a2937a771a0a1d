"""Recording folder I/O: the Event-Camera-Dataset layout nvbm uses as its interchange format.

A recording is a folder (DESIGN.md, "Recording folder")::

    events.txt       t x y p                    seconds, pixel column, pixel row, polarity 0/1
      or events.npz  arrays t (float64 s), x, y (uint16), p (uint8 0/1), as np.savez writes them
    imu.txt          t ax ay az gx gy gz        IMU clock; m/s^2 specific force in B; rad/s
    groundtruth.txt  t px py pz qx qy qz qw     T_LB (B in L), camera clock; optional
    rig.toml         the rig (calib.txt beside it supplies the camera when it has no [camera])

The text files may hold ``#`` comments and blank lines, and may start with a UTF-8 byte-order
mark. Events are streamed in batches and never
held whole in memory: text is parsed a block of lines at a time with numpy's C ``loadtxt``
(millions of events per second), ``.npz`` members are read incrementally out of the zip.
Everything read is validated -- column count, numbers, NaN/inf, polarity 0/1, integer pixels
inside the sensor, time order across batches -- and a violation is one :class:`RecordingError`
``"file:line: what was wrong; expected ..."`` (``"file [event i]: ..."`` for ``.npz``, 0-based).
Writers check the same contract, so what they write reads back.
"""

from __future__ import annotations

import io
import itertools
import math
import os
import shutil
import struct
import tempfile
import warnings
import zipfile
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import RecordingError, where
from .events import EVENT_DTYPE, IMU_DTYPE, POSE_DTYPE
from .rig import Rig, load_rig

EVENTS_TXT = "events.txt"
EVENTS_NPZ = "events.npz"
IMU_TXT = "imu.txt"
GROUNDTRUTH_TXT = "groundtruth.txt"
RIG_TOML = "rig.toml"
CALIB_TXT = "calib.txt"

EVENT_COLUMNS = ("t", "x", "y", "p")
IMU_COLUMNS = IMU_DTYPE.names
POSE_COLUMNS = POSE_DTYPE.names

#: Allowed deviation of a ground-truth quaternion's norm from 1 before it is an error.
QUAT_NORM_TOL = 1e-3

_UINT16_LIMIT = 1 << 16
#: Text parse blocks: about 32 bytes per requested event, clipped to this range (bytes).
_MIN_BLOCK_BYTES = 256
_MAX_BLOCK_BYTES = 8 << 20
#: Events formatted per string by the text writer (bounds its transient memory).
_FORMAT_CHUNK = 1 << 18

# A locator maps a row index of the current batch to (full location, short reference);
# index -1 is the last row of the previous batch.
Locator = Callable[[int], tuple[str, str]]


# ---------------------------------------------------------------------------------------------
# Validation shared by readers and writers (vectorised; only the first offending row is described)


def _num(v: float) -> str:
    return repr(float(v)) if not math.isfinite(v) or float(v) != int(v) else str(int(v))


def _order_culprit(t, i: int, prev_t: float, *, strict: bool) -> int:
    """The row to blame when ``t[i]`` is not after ``t[i - 1]``: ``i``, or ``i - 1`` when that one
    is the odd one out.

    Row ``i - 1`` is out of order when dropping it restores the order (``t[i - 2] <= t[i]``) and
    dropping row ``i`` would not (``t[i - 1] > t[i + 1]``): a single time that jumps ahead, e.g.
    ``0.02 0.5 0.03``. Otherwise (a time that jumps back, a swap, a restart) row ``i``. Only rows
    inside the batch are weighed (``t[i - 2]`` may be ``prev_t``).
    """
    if i < 1 or i + 1 >= len(t):
        return i
    before = float(t[i - 2]) if i >= 2 else prev_t
    now, ahead, nxt = float(t[i]), float(t[i - 1]), float(t[i + 1])
    fits = before < now if strict else before <= now
    drops_next = not (ahead < nxt if strict else ahead <= nxt)
    return i - 1 if fits and drops_next else i


def _order_error(t, i: int, prev_t: float, loc: Locator, *, strict: bool) -> RecordingError:
    """The time-order error at row ``i`` of a batch (``t[i]`` not after the row before it)."""
    expected = "strictly increasing" if strict else "non-decreasing"
    j = _order_culprit(t, i, prev_t, strict=strict)
    if j == i - 1:
        at, _ = loc(j)
        _, next_ref = loc(i)
        before = float(t[j - 1]) if j >= 1 else prev_t
        return RecordingError(
            f"{at}: t = {float(t[j]):.9f} s is out of order: later than t = {float(t[i]):.9f} s at {next_ref} "
            f"after it (the time before it is t = {before:.9f} s); expected {expected} timestamps"
        )
    at, _ = loc(i)
    prev = float(t[i - 1]) if i > 0 else prev_t
    _, prev_ref = loc(i - 1)
    verb = "goes back in time from" if not strict else "is not after"
    return RecordingError(
        f"{at}: t = {float(t[i]):.9f} s {verb} t = {prev:.9f} s at {prev_ref}; expected {expected} timestamps"
    )


def check_events(t, x, y, p, prev_t: float, loc: Locator, width: int | None, height: int | None) -> None:
    """Raise RecordingError at the first invalid event of the columns ``t x y p`` (any numeric dtype).

    ``prev_t`` is the last time of the previous batch (``-inf`` for the first).
    """
    floats = [np.issubdtype(c.dtype, np.floating) for c in (t, x, y, p)]
    bad = ~np.isfinite(t) if floats[0] else np.zeros(t.shape, bool)
    limits = {"x": width or _UINT16_LIMIT, "y": height or _UINT16_LIMIT}
    for c, is_float, lim in ((x, floats[1], limits["x"]), (y, floats[2], limits["y"])):
        bad |= (c < 0) | (c >= lim)
        if is_float:
            bad |= c != np.floor(c)  # also catches NaN/inf
    bad |= (p != 0) & (p != 1)
    if t.size:
        bad[0] |= t[0] < prev_t
        bad[1:] |= t[1:] < t[:-1]
    if not bad.any():
        return
    i = int(np.argmax(bad))
    at, _ = loc(i)
    ti = float(t[i])
    if not math.isfinite(ti):
        raise RecordingError(f"{at}: t is {ti!r}; expected finite seconds")
    for name, c in (("x", x), ("y", y)):
        v = float(c[i])
        what = "column" if name == "x" else "row"
        if not math.isfinite(v):
            raise RecordingError(f"{at}: {name} is {v!r}; expected an integer pixel {what}")
        if v != math.floor(v):
            raise RecordingError(f"{at}: {name} = {v!r}; expected an integer pixel {what}")
        if v < 0:
            raise RecordingError(f"{at}: {name} = {_num(v)}; expected a pixel {what} >= 0")
        if v >= limits[name]:
            if width is not None and height is not None:
                raise RecordingError(
                    f"{at}: {name} = {_num(v)} is outside the {width}x{height} sensor; "
                    f"expected 0 <= {name} < {limits[name]}"
                )
            raise RecordingError(f"{at}: {name} = {_num(v)}; expected 0 <= {name} < {limits[name]}")
    pv = float(p[i])
    if pv not in (0.0, 1.0):
        raise RecordingError(f"{at}: polarity p = {_num(pv)}; expected 0 or 1")
    raise _order_error(t, i, prev_t, loc, strict=False)


def check_timed_rows(rows: np.ndarray, columns: tuple[str, ...], prev_t: float, loc: Locator, *, quat: bool) -> None:
    """Raise RecordingError at the first bad row of an (N, K) float table whose column 0 is time.

    Every value must be finite, time strictly increasing (also from ``prev_t``), and when
    ``quat`` the last four columns a quaternion of norm within ``QUAT_NORM_TOL`` of 1.
    """
    if rows.shape[0] == 0:
        return
    t = rows[:, 0]
    bad = ~np.isfinite(rows).all(axis=1)
    bad[0] |= not t[0] > prev_t
    bad[1:] |= ~(t[1:] > t[:-1])
    if quat:
        with np.errstate(over="ignore", invalid="ignore"):  # |q| of a 1e200 component: inf, reported below
            norm = np.linalg.norm(rows[:, -4:], axis=1)
        bad |= ~(np.abs(norm - 1.0) <= QUAT_NORM_TOL)
    if not bad.any():
        return
    i = int(np.argmax(bad))
    at, _ = loc(i)
    for j, name in enumerate(columns):
        if not math.isfinite(rows[i, j]):
            raise RecordingError(f"{at}: {name} is {float(rows[i, j])!r}; expected finite numbers")
    prev = float(t[i - 1]) if i > 0 else prev_t
    if not t[i] > prev:
        raise _order_error(t, i, prev_t, loc, strict=True)
    n = float(norm[i])
    raise RecordingError(
        f"{at}: quaternion norm |q| = {n:.6g}; expected a unit quaternion qx qy qz qw "
        f"(|q| within {QUAT_NORM_TOL:g} of 1)"
    )


def _as_structured(arr, dtype: np.dtype, path: Path, what: str) -> np.ndarray:
    """Check that ``arr`` is a 1-D structured array with the fields of ``dtype`` (not copied)."""
    arr = np.asarray(arr)
    names = arr.dtype.names or ()
    missing = [n for n in dtype.names if n not in names]
    if missing or arr.ndim != 1:
        raise RecordingError(
            f"{path}: cannot write {what}: expected a 1-D array with fields {' '.join(dtype.names)}, "
            f"got shape {arr.shape} dtype {arr.dtype}"
        )
    return arr


# ---------------------------------------------------------------------------------------------
# Text tables: block parsing with numpy's C loadtxt, exact line numbers on failure


def _loadtxt(lines) -> np.ndarray:
    """(N, K) float64 from text lines (``#`` comments, blank lines skipped); raises ValueError."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "input contained no data" for comment-only blocks
        return np.loadtxt(lines, dtype=np.float64, comments="#", ndmin=2)


def _content(line: str) -> list[str]:
    return line.split("#", 1)[0].split()


class _TextBlock:
    """Rows parsed from one block of whole lines, and the file line number of each row."""

    def __init__(self, rows: np.ndarray, first_line: int, text: str):
        self.rows = rows
        self.first_line = first_line
        self.text = text
        n_lines = text.count("\n") + (0 if text.endswith("\n") or not text else 1)
        self._identity = rows.shape[0] == n_lines  # no comment or blank line in the block
        self._line_numbers: list[int] | None = None
        self.n_lines = n_lines

    def line_of(self, row: int) -> int:
        """1-based file line of ``row`` (0-based row of this block)."""
        if self._identity:
            return self.first_line + row
        if self._line_numbers is None:  # error path only: find the content lines
            self._line_numbers = [
                self.first_line + k for k, line in enumerate(self.text.split("\n")) if _content(line)
            ]
        return self._line_numbers[row]


def _describe_bad_line(line: str, columns: tuple[str, ...]) -> str:
    k = len(columns)
    fields = _content(line)
    header = " ".join(columns)
    if len(fields) != k:
        shown = line.strip()
        shown = shown if len(shown) <= 80 else shown[:77] + "..."
        return f"got {len(fields)} columns ({shown!r}); expected {k} columns '{header}'"
    for j, tok in enumerate(fields):
        try:
            _loadtxt([tok])
        except ValueError:
            return f"column {j + 1} ({columns[j]}): cannot read {tok!r} as a number; expected '{header}'"
    return f"cannot read {line.strip()[:80]!r} as {k} numbers; expected '{header}'"


def _find_bad_line(text: str, k: int) -> int:
    """Index of the first line of ``text`` that loadtxt rejects or that has != k columns.

    Bisection with loadtxt itself (so the verdict matches the fast path): ~2x the block's cost.
    """
    lines = text.split("\n")

    def ok(lo: int, hi: int) -> bool:
        try:
            a = _loadtxt(lines[lo:hi])
        except ValueError:
            return False
        return a.shape[0] == 0 or a.shape[1] == k

    lo, hi = 0, len(lines)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if not ok(lo, mid):
            hi = mid
        else:
            lo = mid
    return lo


def _parse_block(path: Path, text: str, first_line: int, columns: tuple[str, ...], partial_tail: bool) -> _TextBlock:
    k = len(columns)
    try:
        rows = _loadtxt(io.StringIO(text))
    except ValueError:
        rows = None
    if rows is not None and rows.shape[0] == 0:
        rows = np.empty((0, k))
    if rows is None or rows.shape[1] != k:
        i = _find_bad_line(text, k)
        lines = text.split("\n")
        msg = _describe_bad_line(lines[i], columns)
        if partial_tail and i == len(lines) - 1:
            msg += " (the last line has no newline: is the file truncated?)"
        raise RecordingError(f"{where(path, first_line + i)}: {msg}")
    return _TextBlock(rows, first_line, text)


_BOM = b"\xef\xbb\xbf"


def _drop_bom(data: bytes) -> bytes:
    """``data`` without a leading UTF-8 byte-order mark (editors on Windows write one)."""
    return data[len(_BOM):] if data.startswith(_BOM) else data


def _open_for_reading(path: Path):
    try:
        return open(path, "rb")
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read ({exc.strerror})") from None


def _iter_text_blocks(path: Path, columns: tuple[str, ...], block_bytes: int) -> Iterator[_TextBlock]:
    """Parse ``path`` a block of about ``block_bytes`` of whole lines at a time."""
    with _open_for_reading(path) as f:
        line, carry = 1, b""
        while True:
            try:
                chunk = f.read(block_bytes)
            except OSError as exc:
                raise RecordingError(f"{path}: read failed ({exc.strerror})") from None
            if line == 1 and not carry:
                chunk = _drop_bom(chunk)
            data = carry + chunk
            if chunk:
                cut = data.rfind(b"\n") + 1
                if cut == 0:  # a line longer than the block: read on
                    carry = data
                    continue
                data, carry = data[:cut], data[cut:]
            elif not data:
                return
            text = data.decode("latin-1")  # never fails; the parser reports odd bytes by line
            block = _parse_block(path, text, line, columns, partial_tail=not chunk)
            yield block
            line += block.n_lines
            if not chunk:
                return


def _block_bytes(batch_events: int) -> int:
    return int(min(max(32 * batch_events, _MIN_BLOCK_BYTES), _MAX_BLOCK_BYTES))


def _read_timed_table(
    path: Path, columns: tuple[str, ...], dtype: np.dtype, *, quat: bool, block_bytes: int = _MAX_BLOCK_BYTES
) -> np.ndarray:
    """Whole validated table as a structured array of ``dtype`` (fields in ``columns`` order)."""
    path = Path(path)
    parts: list[np.ndarray] = []
    prev_t, prev_line = -math.inf, 0
    for block in _iter_text_blocks(path, columns, block_bytes):
        rows = block.rows

        def loc(i: int, block=block, prev_line=prev_line) -> tuple[str, str]:
            line = block.line_of(i) if i >= 0 else prev_line
            return where(path, line), f"line {line}"

        check_timed_rows(rows, columns, prev_t, loc, quat=quat)
        if rows.shape[0]:
            prev_t, prev_line = float(rows[-1, 0]), block.line_of(rows.shape[0] - 1)
            parts.append(rows)
    rows = np.concatenate(parts) if parts else np.empty((0, len(columns)))
    if quat and rows.shape[0]:
        rows = rows.copy()
        rows[:, -4:] /= np.linalg.norm(rows[:, -4:], axis=1, keepdims=True)
    out = np.empty(rows.shape[0], dtype=dtype)
    for j, name in enumerate(columns):
        out[name] = rows[:, j]
    return out


def read_imu(path: str | Path) -> np.ndarray:
    """Read and validate an ``imu.txt`` (``t ax ay az gx gy gz``).

    Returns:
        ``IMU_DTYPE`` array (N,): t in seconds (IMU clock), specific force in B (m/s^2), angular
        rate in B (rad/s). Raises RecordingError unless every line has 7 finite numbers and t is
        strictly increasing.
    """
    return _read_timed_table(Path(path), IMU_COLUMNS, IMU_DTYPE, quat=False)


def read_groundtruth(path: str | Path) -> np.ndarray:
    """Read and validate a ``groundtruth.txt`` (TUM: ``t px py pz qx qy qz qw``, pose ``T_LB``).

    Returns:
        ``POSE_DTYPE`` array (N,), quaternions normalised. Raises RecordingError unless every line
        has 8 finite numbers, t is strictly increasing and |q| is within ``QUAT_NORM_TOL`` of 1.
    """
    return _read_timed_table(Path(path), POSE_COLUMNS, POSE_DTYPE, quat=True)


# ---------------------------------------------------------------------------------------------
# Events: streaming readers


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


def _events_txt_pieces(path: Path, width, height, batch_events: int) -> Iterator[np.ndarray]:
    prev_t, prev_line = -math.inf, 0
    for block in _iter_text_blocks(path, EVENT_COLUMNS, _block_bytes(batch_events)):
        rows = block.rows
        if rows.shape[0] == 0:
            continue

        def loc(i: int, block=block, prev_line=prev_line) -> tuple[str, str]:
            line = block.line_of(i) if i >= 0 else prev_line
            return where(path, line), f"line {line}"

        check_events(rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3], prev_t, loc, width, height)
        ev = np.empty(rows.shape[0], dtype=EVENT_DTYPE)
        ev["t"], ev["x"], ev["y"], ev["p"] = rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3]
        prev_t, prev_line = float(rows[-1, 0]), block.line_of(rows.shape[0] - 1)
        yield ev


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


def _events_npz_pieces(path: Path, width, height, batch_events: int) -> Iterator[np.ndarray]:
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


def is_int(v) -> bool:
    """True for a Python or numpy integer (not a bool)."""
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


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
    if not is_int(batch_events) or batch_events < 1:
        raise ValueError(f"batch_events must be an integer >= 1, got {batch_events!r}")
    batch_events = int(batch_events)
    for name, v in (("width", width), ("height", height)):
        if v is not None and (not is_int(v) or not 0 < v <= _UINT16_LIMIT):
            raise ValueError(f"{name} must be a positive integer pixel count, got {v!r}")
    suffix = path.suffix.lower()
    if suffix not in (".txt", ".npz"):
        raise RecordingError(f"{path}: unknown events format {suffix!r}; expected .txt (t x y p) or .npz")
    if not is_file(path):
        raise RecordingError(f"{path}: no such events file")
    pieces = (_events_txt_pieces if suffix == ".txt" else _events_npz_pieces)(path, width, height, batch_events)
    return rebatch(pieces, batch_events)


# ---------------------------------------------------------------------------------------------
# First/last event time without reading the whole file


def _parse_event_line(line: bytes) -> float | None:
    fields = _content(line.decode("latin-1"))
    if len(fields) != len(EVENT_COLUMNS):
        return None
    try:
        t = float(fields[0])
        [float(v) for v in fields[1:]]
    except ValueError:
        return None
    return t if math.isfinite(t) else None


def _txt_time_span(path: Path) -> tuple[float, float]:
    with _open_for_reading(path) as f:
        first = None
        for number, line in enumerate(f, start=1):
            if number == 1:
                line = _drop_bom(line)
            if not _content(line.decode("latin-1")):
                continue
            first = _parse_event_line(line)
            if first is None:
                text = line.decode("latin-1")
                msg = _describe_bad_line(text, EVENT_COLUMNS)
                if len(_content(text)) == len(EVENT_COLUMNS) and msg.startswith("cannot read"):
                    msg = f"t is {_content(text)[0]!r}; expected finite seconds"
                raise RecordingError(f"{where(path, number)}: {msg}")
            break
        if first is None:
            raise RecordingError(f"{path}: no events; expected lines 't x y p'")
        size = f.seek(0, os.SEEK_END)
        back = 4096
        while True:
            start = max(0, size - back)
            f.seek(start)
            lines = f.read(size - start).split(b"\n")
            if start > 0:
                lines = lines[1:]  # may start mid-line
            # The last line that reads as an event; a truncated tail line is the stream's to report.
            for line in reversed(lines):
                t = _parse_event_line(line)
                if t is not None:
                    return first, t
            if start == 0:
                return first, first
            back *= 8


def _npz_time_span(path: Path) -> tuple[float, float]:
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
# Writers


def _format_rows(fmt: str, columns: list[list]) -> str:
    """``fmt`` applied to every row of ``columns`` (lists of Python numbers), one C-level pass."""
    n = len(columns[0])
    return (fmt * n) % tuple(itertools.chain.from_iterable(zip(*columns)))


class _EventsWriterBase:
    """Validation and bookkeeping common to the streaming events writers."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.n_events = 0
        self._last_t = -math.inf
        self._closed = False

    def _validated(self, events) -> np.ndarray:
        if self._closed:
            raise RecordingError(f"{self.path}: write after close")
        ev = _as_structured(events, EVENT_DTYPE, self.path, "events")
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


class EventsTxtWriter(_EventsWriterBase):
    """Stream events to an ECD ``events.txt`` (``t x y p``, t with 9 decimals), chunk by chunk.

    Each :meth:`write` appends a time-ordered ``EVENT_DTYPE`` chunk and flushes it, so a crash
    loses nothing already written; a chunk that goes back in time is a RecordingError.
    """

    def __init__(self, path: str | Path):
        super().__init__(path)
        try:
            self._f = open(self.path, "w", encoding="ascii", newline="\n")
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot write ({exc.strerror})") from None

    def write(self, events: np.ndarray) -> None:
        """Append ``events`` (``EVENT_DTYPE``, (N,), not before the last event written)."""
        ev = self._validated(events)
        try:
            for s in range(0, ev.shape[0], _FORMAT_CHUNK):
                c = ev[s : s + _FORMAT_CHUNK]
                cols = [c["t"].tolist(), c["x"].tolist(), c["y"].tolist(), c["p"].tolist()]
                self._f.write(_format_rows("%.9f %d %d %d\n", cols))
            self._f.flush()
        except OSError as exc:
            raise RecordingError(f"{self.path}: write failed ({exc.strerror})") from None

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._f.close()
        except OSError as exc:
            raise RecordingError(f"{self.path}: write failed ({exc.strerror})") from None


class EventsNpzWriter(_EventsWriterBase):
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


def write_events_txt(path: str | Path, events: np.ndarray) -> None:
    """Write an ``EVENT_DTYPE`` array (N,), time-ordered, as an ECD ``events.txt``."""
    with EventsTxtWriter(path) as w:
        w.write(events)


def write_events_npz(path: str | Path, events: np.ndarray) -> None:
    """Write an ``EVENT_DTYPE`` array (N,), time-ordered, as ``events.npz`` (arrays t, x, y, p)."""
    with EventsNpzWriter(path) as w:
        w.write(events)


def _write_timed_table(path: Path, arr, dtype: np.dtype, what: str, *, quat: bool) -> None:
    arr = _as_structured(arr, dtype, path, what)
    k = len(dtype.names)
    rows = np.stack([np.asarray(arr[name], dtype=np.float64) for name in dtype.names], axis=-1).reshape(-1, k)

    def loc(i: int) -> tuple[str, str]:
        return f"writing {where(path, key=f'row {i}')}", f"row {i}"

    check_timed_rows(rows, dtype.names, -math.inf, loc, quat=quat)
    # t to the nanosecond; the rest as shortest round-trip repr (lossless)
    fmt = "%.9f" + " %r" * (len(dtype.names) - 1) + "\n"
    text = _format_rows(fmt, [rows[:, j].tolist() for j in range(rows.shape[1])]) if rows.shape[0] else ""
    try:
        Path(path).write_text(text, encoding="ascii", newline="\n")
    except OSError as exc:
        raise RecordingError(f"{path}: cannot write ({exc.strerror})") from None


def write_imu_txt(path: str | Path, imu: np.ndarray) -> None:
    """Write an ``IMU_DTYPE`` array (N,) as ``imu.txt`` (``t ax ay az gx gy gz``; t strictly increasing)."""
    _write_timed_table(Path(path), imu, IMU_DTYPE, "IMU samples", quat=False)


def write_groundtruth_txt(path: str | Path, poses: np.ndarray) -> None:
    """Write a ``POSE_DTYPE`` array (N,) of ``T_LB`` as ``groundtruth.txt`` (TUM ``t px py pz qx qy qz qw``)."""
    _write_timed_table(Path(path), poses, POSE_DTYPE, "poses", quat=True)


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

    def events(self, batch_events: int = 1_000_000) -> Iterator[np.ndarray]:
        """Stream the events (``EVENT_DTYPE`` batches), validated against the rig's sensor size."""
        cam = self.rig.camera
        return read_events(self.events_path, width=cam.width, height=cam.height, batch_events=batch_events)

    def imu(self) -> np.ndarray:
        """All IMU samples (``IMU_DTYPE``, IMU clock); an empty array when there is no imu.txt."""
        if self.imu_path is None:
            return np.empty(0, dtype=IMU_DTYPE)
        return read_imu(self.imu_path)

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
            return _npz_time_span(self.events_path)
        return _txt_time_span(self.events_path)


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
    gt_path = folder / GROUNDTRUTH_TXT
    return Recording(
        path=folder,
        rig=rig,
        events_path=events_path,
        imu_path=imu_path if is_file(imu_path) else None,
        groundtruth_path=gt_path if is_file(gt_path) else None,
    )


def _probe(path: Path, test) -> bool:
    try:
        return test(path)
    except OSError as exc:  # EACCES on a folder without read/search permission (mode 000), ...
        raise RecordingError(f"{path}: cannot read ({exc.strerror or exc})") from None


def is_file(path: Path) -> bool:
    """``path.is_file()``, but a path that cannot be looked at is a RecordingError, not an OSError."""
    return _probe(Path(path), Path.is_file)


def is_dir(path: Path) -> bool:
    """``path.is_dir()``, but a path that cannot be looked at is a RecordingError, not an OSError."""
    return _probe(Path(path), Path.is_dir)


def text_row_line(path: str | Path, row: int) -> int | None:
    """1-based line of the ``row``-th data row (0-based; comments and blank lines skipped) of a
    text table, or None past its end. Reads the file up to that row: for error messages."""
    with _open_for_reading(Path(path)) as f:
        k = -1
        for number, line in enumerate(f, start=1):
            if _content((_drop_bom(line) if number == 1 else line).decode("latin-1")):
                k += 1
                if k == row:
                    return number
    return None


def write_recording(
    path: str | Path,
    rig: Rig,
    events: np.ndarray | Iterable[np.ndarray],
    imu: np.ndarray | None,
    groundtruth: np.ndarray | None,
    *,
    fmt: str = "txt",
    overwrite: bool = False,
) -> Path:
    """Write a recording folder: ``rig.toml``, events (``fmt`` "txt" or "npz"), ``imu.txt``, ``groundtruth.txt``.

    Args:
        path: the folder (created with its parents).
        rig: saved as ``rig.toml``.
        events: one ``EVENT_DTYPE`` array, or an iterable of time-ordered chunks (streamed to disk).
        imu: ``IMU_DTYPE`` array, or None for no ``imu.txt``.
        groundtruth: ``POSE_DTYPE`` array of ``T_LB``, or None for no ``groundtruth.txt``.
        fmt: "txt" (``events.txt``) or "npz" (``events.npz``).
        overwrite: replace an existing recording in ``path``; its recording files that are not
            rewritten (the other events format, imu.txt, groundtruth.txt) are removed so no stale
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
    ours = (EVENTS_TXT, EVENTS_NPZ, IMU_TXT, GROUNDTRUTH_TXT, RIG_TOML)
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
    return folder
