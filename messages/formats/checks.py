"""Input validation shared by every recording format's readers and writers.

What a reader or writer accepts, checked vectorised over a batch with only the first offending
row described: events (finite non-decreasing t, integer pixels inside the sensor, polarity 0/1,
:func:`check_events`), timed tables such as IMU samples and poses (finite, strictly increasing
t, unit quaternions, :func:`check_timed_rows`), the blame for a time-order violation
(:func:`_order_culprit`), structured arrays handed to writers (:func:`as_structured`), argument
types (:func:`is_int`, :func:`check_batch_events`), paths that cannot be looked at
(:func:`is_file`, :func:`is_dir`), and the per-stream checkers the non-ECD readers call on each
batch (:class:`EventChecker`, :func:`check_imu`, :func:`check_poses`).

Every violation is one :class:`RecordingError` ``"where: what was wrong; expected ..."``; the
caller supplies *where* through a :data:`Locator`. Not to be confused with
:mod:`messages.checks` (config-field checks) or :mod:`messages.validate` (checks of a whole
recording before a run).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..errors import RecordingError, where
from ..events import IMU_DTYPE, POSE_DTYPE
from ..rig import Rig

#: Allowed deviation of a ground-truth quaternion's norm from 1 before it is an error.
QUAT_NORM_TOL = 1e-3

#: Pixel coordinates are stored as uint16: without a sensor size they must lie below this.
UINT16_LIMIT = 1 << 16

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
    limits = {"x": width or UINT16_LIMIT, "y": height or UINT16_LIMIT}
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


def as_structured(arr, dtype: np.dtype, path: Path, what: str) -> np.ndarray:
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


def is_int(v) -> bool:
    """True for a Python or numpy integer (not a bool)."""
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def check_batch_events(batch_events) -> int:
    """``batch_events`` as an int, or ValueError unless it is an integer >= 1."""
    if not is_int(batch_events) or batch_events < 1:
        raise ValueError(f"batch_events must be an integer >= 1, got {batch_events!r}")
    return int(batch_events)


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


# ---------------------------------------------------------------------------------------------
# Per-stream checkers for the readers that decode batches themselves (HDF5, AEDAT4, bags)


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
