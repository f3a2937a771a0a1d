"""Checks of a whole recording before a run: what line-by-line reading cannot see.

The readers check every line and the time order; a run also needs the recording as a whole to
make sense, or it ends with exit 0 and empty or wrong results. :func:`check_for_run` checks, at
the start of a run:

- the rig has at least 4 landmarks when estimators run (PnP needs 4 points for a pose; with 3
  every TUM file stays empty); with the front end alone a warning;
- there are IMU samples when estimators run (the LTKF and both filters integrate the gyro);
  with the front end alone a warning: it writes the NVBMs (``nvbm.csv``) and no tracks;
- the IMU samples and the events overlap in time (same clock after ``time_offset_s``);
- the events span at least one front-end window (a single event gives no measurement, only
  NaN metrics) and at most a day, as do the IMU samples and the ground truth: a day of a
  flight is 8.6 M windows; beyond that a time is almost surely in the wrong unit (ns read as s);
- no gap of more than :data:`MAX_GAP_S` between consecutive events or IMU samples (a recording
  spliced from two flights, or one bad time), unless gaps are allowed (``--allow-gaps``).

The returned :class:`CheckedRecording` reads the IMU once and checks the event gaps while the
run streams the events (no second pass over them). Every violation is one RecordingError or
RigError saying where (``file:line``, ``file [event i]``, or the time) and what was expected.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from .errors import RecordingError, RigError, where
from .formats.ecd import IMU_TXT, text_row_line
from .recording import Recording
from .rig import DEFAULT_FD_HZ, Rig, toml_key_lines

log = logging.getLogger(__name__)

#: Longest time between consecutive events or IMU samples accepted without ``--allow-gaps`` (s).
MAX_GAP_S = 60.0
#: Longest span of the events, the IMU samples or the ground truth (s): one day.
MAX_SPAN_S = 86_400.0
#: Shortest span of the events (s): one front-end window (``tau = 1 / f_d``, 10 ms).
MIN_SPAN_S = 1.0 / DEFAULT_FD_HZ
#: Landmarks PnP needs for a pose (the filter's correction and both smoothers' initialisation).
MIN_PNP_LANDMARKS = 4

_GAPS_HINT = "(nvbm run --allow-gaps accepts gaps)"


def _rig_where(rig: Rig, key: str) -> str:
    """``rig.toml:line [key]`` when the rig came from a readable file, else ``source [key]``."""
    line = None
    try:
        line = toml_key_lines(Path(rig.source).read_text(encoding="utf-8-sig")).get(key)
    except (OSError, UnicodeDecodeError, ValueError):
        pass
    return where(rig.source, line, key)


def _row_where(source, path_attr: str, index: int, what: str) -> str:
    """Where row ``index`` (0-based over the stream) of the table in ``source.<path_attr>`` is:
    ``file.txt:line`` for an ECD text table, else ``file [what index]``."""
    path = getattr(source, path_attr, None)
    if isinstance(source, Recording) and path is not None and path.suffix.lower() == ".txt":
        try:
            line = text_row_line(path, index)
        except RecordingError:
            line = None
        if line is not None:
            return where(path, line)
    return where(path if path is not None else source.path, key=f"{what} {index}")


def _events_where(source, index: int) -> str:
    return _row_where(source, "events_path", index, "event")


def _imu_where(source, index: int) -> str:
    return _row_where(source, "imu_path", index, "imu sample")


def _check_span(what: str, t0: float, t1: float, at: str) -> None:
    if t1 - t0 > MAX_SPAN_S:
        raise RecordingError(
            f"{at}: the {what} span {t1 - t0:.6g} s (t = {t0:.9g} s to {t1:.9g} s); expected at most a day "
            f"({MAX_SPAN_S:g} s): is a time in the wrong unit (ns or us read as s)?"
        )


def _first_gap(t: np.ndarray, prev_t: float, max_gap_s: float) -> int | None:
    """Index ``i`` of the first ``t[i]`` more than ``max_gap_s`` after the time before it."""
    if t.shape[0] == 0:
        return None
    d = np.diff(t, prepend=prev_t if math.isfinite(prev_t) else t[0])
    big = d > max_gap_s
    return int(np.argmax(big)) if big.any() else None


class CheckedRecording:
    """A recording checked by :func:`check_for_run`: the same interface (:class:`RecordingSource`),
    the IMU and the ground truth read once, the events checked for gaps as they stream."""

    def __init__(self, source, imu: np.ndarray, groundtruth: np.ndarray | None, span: tuple[float, float],
                 max_gap_s: float | None):
        self.source = source
        self._imu = imu
        self._groundtruth = groundtruth
        self._span = span
        self.max_gap_s = max_gap_s

    @property
    def path(self) -> Path:
        return self.source.path

    @property
    def rig(self) -> Rig:
        return self.source.rig

    def imu(self) -> np.ndarray:
        return self._imu

    def duration_s(self) -> tuple[float, float]:
        return self._span

    def groundtruth(self) -> np.ndarray | None:
        return self._groundtruth

    def events(self, batch_events: int = 1_000_000) -> Iterator[np.ndarray]:
        """The source's event batches; a gap over ``max_gap_s`` is a RecordingError at the event after it."""
        prev_t, n = -math.inf, 0
        for batch in self.source.events(batch_events=batch_events):
            if self.max_gap_s is not None:
                i = _first_gap(batch["t"], prev_t, self.max_gap_s)
                if i is not None:
                    before = float(batch["t"][i - 1]) if i > 0 else prev_t
                    after = float(batch["t"][i])
                    raise RecordingError(
                        f"{_events_where(self.source, n + i)}: no event for {after - before:.6g} s "
                        f"(t = {before:.9f} s to {after:.9f} s); expected no gap over {self.max_gap_s:g} s "
                        + _GAPS_HINT
                    )
            if batch.shape[0]:
                prev_t = float(batch["t"][-1])
                n += batch.shape[0]
            yield batch

    def __getattr__(self, name: str):  # anything else a backend offers (events_path, topics, ...)
        return getattr(self.source, name)


def _check_rover_imu(source, t_first: float, t_last: float) -> None:
    """The rover's own IMU, when the recording has one: read (its reader's checks), spans, one clock."""
    read = getattr(source, "rover_imu", None)
    rover = read() if read is not None else None
    if rover is None or not rover.shape[0] or source.rig.rover_imu is None:
        return
    at = str(getattr(source, "rover_imu_path", None) or source.path)
    t = rover["t"]
    _check_span("rover IMU samples", float(t[0]), float(t[-1]), at)
    off = source.rig.rover_imu.time_offset_s
    if float(t[-1]) + off < t_first or float(t[0]) + off > t_last:
        raise RecordingError(
            f"{at}: the rover IMU samples (t = {float(t[0]) + off:.6f} s to {float(t[-1]) + off:.6f} s on the camera "
            f"clock) and the events (t = {t_first:.6f} s to {t_last:.6f} s) do not overlap; expected one clock "
            "(t_camera = t_rover + [rover_imu].time_offset_s)")


def check_for_run(source, estimators: tuple[str, ...], *, allow_gaps: bool = False,
                  min_span_s: float = MIN_SPAN_S) -> CheckedRecording:
    """Check ``source`` (a :class:`RecordingSource`) for a run of ``estimators`` (empty: the front end alone).

    Returns the recording to run on (:class:`CheckedRecording`). Warnings (front end alone
    without IMU or with under 4 landmarks) are logged; everything else wrong raises.

    Raises:
        RigError: estimators selected and the rig has fewer than 4 landmarks.
        RecordingError: estimators selected and no IMU samples; IMU and events that do not
            overlap in time; events spanning less than ``min_span_s``; events, IMU samples or
            ground truth spanning more than a day; a gap over :data:`MAX_GAP_S` in the IMU
            samples (here) or the events (while streaming), unless ``allow_gaps``; a rover IMU
            (``rover_imu.txt``, ...) that fails its reader's checks, spans more than a day or does
            not overlap the events on the camera clock (``t_rover + [rover_imu].time_offset_s``).
    """
    rig = source.rig
    n_lm = len(rig.landmarks)
    if n_lm < MIN_PNP_LANDMARKS:
        what = (f"{n_lm} landmark{'s' if n_lm != 1 else ''}; a pose needs at least {MIN_PNP_LANDMARKS} "
                "(PnP)")
        if estimators:
            raise RigError(f"{_rig_where(rig, 'landmark')}: {what}: add landmarks, or run the front end alone "
                           "(--estimators none)")
        log.warning("%s: %s; the front end alone identifies them, no estimator could", _rig_where(rig, "landmark"),
                    what)

    t_first, t_last = source.duration_s()
    events_at = str(getattr(source, "events_path", None) or source.path)
    if not t_last - t_first >= min_span_s:
        raise RecordingError(
            f"{events_at}: the events span {t_last - t_first:.6g} s (t = {t_first:.9f} s to {t_last:.9f} s); "
            f"expected at least one front-end window ({min_span_s:g} s) of events"
        )
    _check_span("events", t_first, t_last, events_at)

    imu = source.imu()
    if isinstance(source, Recording):
        imu_at = str(source.imu_path or source.path)
        why = f"no {IMU_TXT}" if source.imu_path is None else "no IMU samples in the file"
    else:
        imu_at, why = str(source.path), "no IMU samples"
    if imu.shape[0] == 0:
        if estimators:
            raise RecordingError(
                f"{imu_at}: {why}; the estimators need the IMU (the LTKF and the filters integrate the gyro): "
                "give the IMU, or run the front end alone (--estimators none)"
            )
        log.warning("%s: %s: the front end alone writes the NVBMs (nvbm.csv), no LTKF tracks and no estimates",
                    imu_at, why)
    else:
        t = imu["t"]
        _check_span("IMU samples", float(t[0]), float(t[-1]), imu_at)
        if not allow_gaps:
            i = _first_gap(t, -math.inf, MAX_GAP_S)
            if i is not None:
                raise RecordingError(
                    f"{_imu_where(source, i)}: no IMU sample for {t[i] - t[i - 1]:.6g} s "
                    f"(t = {t[i - 1]:.9f} s to {t[i]:.9f} s); expected no gap over {MAX_GAP_S:g} s " + _GAPS_HINT
                )
        off = rig.camera_imu.time_offset_s
        i0, i1 = float(t[0]) + off, float(t[-1]) + off
        if i1 < t_first or i0 > t_last:
            msg = (f"{imu_at}: the IMU samples (t = {i0:.6f} s to {i1:.6f} s on the camera clock) and the events "
                   f"(t = {t_first:.6f} s to {t_last:.6f} s) do not overlap; expected one clock (t_camera = "
                   "t_imu + time_offset_s)")
            if estimators:
                raise RecordingError(msg)
            log.warning("%s: the front end alone writes the NVBMs (nvbm.csv) only", msg)
    _check_rover_imu(source, t_first, t_last)
    gt = source.groundtruth()
    if gt is not None and gt.shape[0]:
        gt_at = str(getattr(source, "groundtruth_path", None) or source.path)
        _check_span("ground-truth poses", float(gt["t"][0]), float(gt["t"][-1]), gt_at)
    return CheckedRecording(source, imu, gt, (t_first, t_last), None if allow_gaps else MAX_GAP_S)
