"""The ECD text format: ``events.txt``, ``imu.txt``, ``groundtruth.txt`` (Event-Camera-Dataset layout).

Whitespace-separated tables, one row a line::

    events.txt       t x y p                    seconds, pixel column, pixel row, polarity 0/1
    imu.txt          t ax ay az gx gy gz        IMU clock; m/s^2 specific force in B; rad/s
    groundtruth.txt  t px py pz qx qy qz qw     T_LB (B in L), camera clock
    rover_imu.txt    t ax ay az gx gy gz        optional: the rover's own IMU, its clock and frame R

The files may hold ``#`` comments and blank lines, and may start with a UTF-8 byte-order mark.
Text is parsed a block of whole lines at a time with numpy's C ``loadtxt`` (millions of events
per second), so events are streamed and never held whole in memory; when a block fails, the
offending line is found by bisection with loadtxt itself and reported with its file line
(comments and blank lines counted). Everything read is checked with
:mod:`messages.formats.checks`, and a violation is one RecordingError
``"file:line: what was wrong; expected ..."``. The writers check the same contract, so what
they write reads back: t to the nanosecond, the other columns as shortest round-trip repr.
The folder that holds these files is :class:`messages.recording.Recording`.
"""

from __future__ import annotations

import io
import itertools
import math
import os
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..errors import RecordingError, where
from ..events import EVENT_DTYPE, IMU_DTYPE, POSE_DTYPE, ROVER_IMU_DTYPE
from .checks import as_structured, check_events, check_timed_rows
from .common import EVENT_COLUMNS, EventsWriterBase

EVENTS_TXT = "events.txt"
IMU_TXT = "imu.txt"
#: The rover's own IMU (optional; rig ``[rover_imu]``), same columns as ``imu.txt``.
ROVER_IMU_TXT = "rover_imu.txt"
GROUNDTRUTH_TXT = "groundtruth.txt"
#: The ECD camera calibration (``fx fy cx cy k1 k2 p1 p2 k3``, read by :func:`messages.rig.load_calib_txt`).
CALIB_TXT = "calib.txt"

IMU_COLUMNS = IMU_DTYPE.names
POSE_COLUMNS = POSE_DTYPE.names

#: Text parse blocks: about 32 bytes per requested event, clipped to this range (bytes).
_MIN_BLOCK_BYTES = 256
_MAX_BLOCK_BYTES = 8 << 20
#: Events formatted per string by the text writer (bounds its transient memory).
_FORMAT_CHUNK = 1 << 18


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


def read_rover_imu(path: str | Path) -> np.ndarray:
    """Read and validate a ``rover_imu.txt`` (``t ax ay az gx gy gz``), with ``imu.txt``'s checks.

    Returns:
        ``ROVER_IMU_DTYPE`` array (N,): t in seconds (rover IMU clock), specific force and angular
        rate in the rover IMU's frame R. Raises RecordingError (``file:line: ...``) unless every
        line has 7 finite numbers and t is strictly increasing.
    """
    return _read_timed_table(Path(path), IMU_COLUMNS, ROVER_IMU_DTYPE, quat=False)


def read_groundtruth(path: str | Path) -> np.ndarray:
    """Read and validate a ``groundtruth.txt`` (TUM: ``t px py pz qx qy qz qw``, pose ``T_LB``).

    Returns:
        ``POSE_DTYPE`` array (N,), quaternions normalised. Raises RecordingError unless every line
        has 8 finite numbers, t is strictly increasing and |q| is within ``QUAT_NORM_TOL`` of 1.
    """
    return _read_timed_table(Path(path), POSE_COLUMNS, POSE_DTYPE, quat=True)



# ---------------------------------------------------------------------------------------------
# Events: the streaming reader (messages.recording.read_events checks its arguments and rebatches)


def iter_events_txt(path: Path, width, height, batch_events: int) -> Iterator[np.ndarray]:
    """Validated ``EVENT_DTYPE`` pieces of ``events.txt`` in file order (errors name the line)."""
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


# ---------------------------------------------------------------------------------------------
# First/last event time without reading the whole file, and a data row's line for error messages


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


def txt_time_span(path: Path) -> tuple[float, float]:
    """(first, last) event time of an ``events.txt`` from its first and last lines only."""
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


# ---------------------------------------------------------------------------------------------
# Writers


def _format_rows(fmt: str, columns: list[list]) -> str:
    """``fmt`` applied to every row of ``columns`` (lists of Python numbers), one C-level pass."""
    n = len(columns[0])
    return (fmt * n) % tuple(itertools.chain.from_iterable(zip(*columns)))


class EventsTxtWriter(EventsWriterBase):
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


def write_events_txt(path: str | Path, events: np.ndarray) -> None:
    """Write an ``EVENT_DTYPE`` array (N,), time-ordered, as an ECD ``events.txt``."""
    with EventsTxtWriter(path) as w:
        w.write(events)


def _write_timed_table(path: Path, arr, dtype: np.dtype, what: str, *, quat: bool) -> None:
    arr = as_structured(arr, dtype, path, what)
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


def write_rover_imu_txt(path: str | Path, imu: np.ndarray) -> None:
    """Write a ``ROVER_IMU_DTYPE`` array (N,) as ``rover_imu.txt`` (``t ax ay az gx gy gz``; t strictly increasing)."""
    _write_timed_table(Path(path), imu, ROVER_IMU_DTYPE, "rover IMU samples", quat=False)


def write_groundtruth_txt(path: str | Path, poses: np.ndarray) -> None:
    """Write a ``POSE_DTYPE`` array (N,) of ``T_LB`` as ``groundtruth.txt`` (TUM ``t px py pz qx qy qz qw``)."""
    _write_timed_table(Path(path), poses, POSE_DTYPE, "poses", quat=True)
