"""Result files: ``nvbm.csv``, ``tracks.csv`` (streamed CSV) and TUM trajectories.

CSV files have a header line and one row per record; TUM lines are ``t x y z qx qy qz qw``
(seconds, metres, ``T_LB``) with ``#`` comment lines allowed, as evo and the TUM tools read them.
A TUM file is written whole or not at all (:func:`messages.outdir.atomic_write`).
"""

from __future__ import annotations

import io
import warnings
from pathlib import Path

import numpy as np

from .errors import RecordingError
from .events import NVBM_DTYPE, POSE_DTYPE, TRACK_DTYPE
from .outdir import atomic_write

NVBM_COLUMNS = ("t_s", "window_s", "landmark_id", "freq_hz", "u_px", "v_px", "n_transitions")
NVBM_FORMATS = ("%.6f", "%.4f", "%d", "%.3f", "%.4f", "%.4f", "%d")
TRACK_COLUMNS = ("t_s", "landmark_id", "u_px", "v_px")
TRACK_FORMATS = ("%.6f", "%d", "%.4f", "%.4f")


class CsvWriter:
    """Append structured rows to a CSV file as they are produced (bounded memory)."""

    def __init__(self, path: str | Path, columns: tuple[str, ...], fields: tuple[str, ...], formats: tuple[str, ...]):
        self.path = Path(path)
        self._fields = fields
        self._fmt = ",".join(formats)
        self._fh = open(self.path, "w", buffering=1 << 20)
        self._fh.write(",".join(columns) + "\n")
        self.rows = 0

    def write(self, rows: np.ndarray) -> None:
        if rows.shape[0] == 0:
            return
        cols = np.column_stack([rows[f].astype(np.float64) for f in self._fields])
        buf = io.StringIO()
        np.savetxt(buf, cols, fmt=self._fmt)
        self._fh.write(buf.getvalue())
        self.rows += int(rows.shape[0])

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self) -> "CsvWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def nvbm_writer(path: str | Path) -> CsvWriter:
    return CsvWriter(path, NVBM_COLUMNS, NVBM_DTYPE.names, NVBM_FORMATS)


def tracks_writer(path: str | Path) -> CsvWriter:
    return CsvWriter(path, TRACK_COLUMNS, ("t", "landmark_id", "u_px", "v_px"), TRACK_FORMATS)


def _read_csv(path: Path, columns: tuple[str, ...]) -> np.ndarray:
    try:
        with open(path) as fh:
            header = fh.readline().strip()
            if tuple(header.split(",")) != columns:
                raise RecordingError(f"{path}:1: expected header {','.join(columns)!r}, got {header!r}")
            with warnings.catch_warnings():  # a header-only file (no rows) is valid: no "no data" warning
                warnings.simplefilter("ignore", UserWarning)
                data = np.loadtxt(fh, delimiter=",", ndmin=2)
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read ({exc.strerror})") from None
    except ValueError as exc:
        raise RecordingError(f"{path}: malformed CSV ({exc})") from None
    if data.size == 0:
        data = np.empty((0, len(columns)))
    if data.shape[1] != len(columns):
        raise RecordingError(f"{path}: expected {len(columns)} columns, got {data.shape[1]}")
    return data


def read_nvbm_csv(path: str | Path) -> np.ndarray:
    """Read ``nvbm.csv`` back into ``NVBM_DTYPE``."""
    data = _read_csv(Path(path), NVBM_COLUMNS)
    out = np.empty(data.shape[0], NVBM_DTYPE)
    for i, name in enumerate(NVBM_DTYPE.names):
        out[name] = data[:, i]
    return out


def read_tracks_csv(path: str | Path) -> np.ndarray:
    """Read ``tracks.csv`` back into ``TRACK_DTYPE`` (``var_px2`` is not stored: NaN)."""
    data = _read_csv(Path(path), TRACK_COLUMNS)
    out = np.empty(data.shape[0], TRACK_DTYPE)
    out["t"], out["landmark_id"], out["u_px"], out["v_px"] = data[:, 0], data[:, 1], data[:, 2], data[:, 3]
    out["var_px2"] = np.nan
    return out


def json_default(o):
    """``json.dumps(default=...)`` for numpy scalars and arrays in reports."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(type(o).__name__)


def write_tum(path: str | Path, poses: np.ndarray) -> None:
    """Write ``POSE_DTYPE`` rows as a TUM trajectory file (renamed into place when complete)."""
    cols = np.column_stack([poses[k] for k in POSE_DTYPE.names])
    with atomic_write(path) as fh:
        fh.write("# t x y z qx qy qz qw  (T_LB, seconds, metres)\n")
        np.savetxt(fh, cols, fmt="%.6f " + " ".join(["%.9f"] * 7))


def read_tum(path: str | Path) -> np.ndarray:
    """Read a TUM trajectory into ``POSE_DTYPE``."""
    path = Path(path)
    try:
        data = np.loadtxt(path, comments="#", ndmin=2)
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read ({exc.strerror})") from None
    except ValueError as exc:
        raise RecordingError(f"{path}: malformed TUM file ({exc})") from None
    if data.size == 0:
        return np.empty(0, POSE_DTYPE)
    if data.shape[1] != 8:
        raise RecordingError(f"{path}: expected 8 columns 't x y z qx qy qz qw', got {data.shape[1]}")
    out = np.empty(data.shape[0], POSE_DTYPE)
    for i, name in enumerate(POSE_DTYPE.names):
        out[name] = data[:, i]
    return out
