"""The offline runner: the same pure objects as the live nodes, wired in one process in
timestamp order, deterministically.

Events and IMU are merged on the camera clock (``t_camera = t_imu + time_offset_s``): every event
with ``t <= t_camera`` of an IMU sample is fed before it (events go ahead in batches; the front
end's windows are closed by the IMU samples, in time order). Outputs (``nvbm.csv``, ``tracks.csv``)
are streamed to disk as they are produced, so memory stays bounded on long recordings.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from frontend.pipeline import FrontEnd, FrontEndConfig, FrontEndOutput
from messages.errors import NvbmError
from messages.events import ESTIMATE_DTYPE, STATUS_NAMES, estimates_to_poses
from messages.outputs import nvbm_writer, read_nvbm_csv, read_tracks_csv, tracks_writer, write_tum
from messages.recording import Recording

from .profiling import BlockTimer

log = logging.getLogger(__name__)

#: Estimators `nvbm run --estimators` can select (the default runs all of them).
ESTIMATORS: tuple[str, ...] = ("tdkf",)


class RunError(NvbmError):
    """A run could not be set up (bad options, nothing to read)."""


def parse_estimators(spec: str | None) -> tuple[str, ...]:
    """``None`` -> every available estimator; ``"none"`` -> front end only; else a comma list."""
    if spec is None or spec == "all":
        return ESTIMATORS
    if spec.strip() == "none":
        return ()
    names = tuple(s.strip() for s in spec.split(",") if s.strip())
    unknown = [n for n in names if n not in ESTIMATORS]
    if unknown:
        avail = ", ".join(ESTIMATORS) or "none are available yet"
        raise RunError(f"--estimators: unknown estimator {unknown[0]!r} (available: {avail}; or 'none')")
    return names


@dataclass
class RunResult:
    out_dir: Path
    files: dict[str, Path]
    n_events: int
    n_nvbm: int
    n_track_rows: int
    recording_s: float
    wall_s: float
    report: dict = field(default_factory=dict)

    @property
    def realtime_factor(self) -> float:
        return self.recording_s / self.wall_s if self.wall_s > 0 else float("inf")


def run_offline(
    rec: Recording,
    out_dir: str | Path,
    *,
    estimators: tuple[str, ...] = (),
    frontend_config: FrontEndConfig | None = None,
    backend_config=None,
    progress: Callable[[float, float], None] | None = None,
    batch_events: int = 200_000,
) -> RunResult:
    """Run the front end (and the selected estimators) over a recording and write the results.

    Args:
        rec: an opened recording.
        out_dir: output folder (created).
        estimators: names from :data:`ESTIMATORS`; empty runs the front end alone.
        progress: called as ``progress(t_done_s, t_total_s)`` after each event batch.
    """
    for name in estimators:
        if name not in ESTIMATORS:
            raise RunError(f"unknown estimator {name!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    timer = BlockTimer()
    fe = FrontEnd(rec.rig, frontend_config, profiler=timer.block)
    be = None
    if "tdkf" in estimators:
        from backend.pipeline import BackEnd

        be = BackEnd(rec.rig, backend_config, profiler=timer.block)
    est_rows: list[np.ndarray] = []
    imu = rec.imu()
    t_imu_cam = imu["t"] + rec.rig.camera_imu.time_offset_s
    t_first, t_last = rec.duration_s()
    total = max(t_last - t_first, 1e-9)
    files = {"nvbm": out_dir / "nvbm.csv", "tracks": out_dir / "tracks.csv"}
    n_events = 0
    wall0 = time.perf_counter()
    with nvbm_writer(files["nvbm"]) as nw, tracks_writer(files["tracks"]) as tw:

        def emit(o: FrontEndOutput) -> None:
            nw.write(o.nvbms)
            tw.write(o.tracks)

        def imu_step(j: int) -> None:
            sample = imu[j : j + 1]
            o = fe.process_imu(sample)
            emit(o)
            if be is not None:
                pred = be.process_imu(sample)
                corr = be.process_tracks(o.tracks)
                row = corr if corr.shape[0] else pred
                if row.shape[0]:
                    est_rows.append(row)
                fe.set_estimate(be.feedback())

        # Events are fed ahead in big batches (transitions are vectorised per batch); the IMU
        # samples, in order, then close the windows and drive the LTKF and the back end.
        has_imu = imu.shape[0] > 0
        k = 0  # next IMU sample
        for batch in rec.events(batch_events=batch_events):
            if batch.shape[0] == 0:
                continue
            n_events += int(batch.shape[0])
            t_end = float(batch["t"][-1])
            emit(fe.process_events(batch, close_windows=not has_imu))
            k_end = int(np.searchsorted(t_imu_cam, t_end, side="right"))
            for j in range(k, k_end):
                imu_step(j)
            k = k_end
            if progress is not None:
                progress(t_end - t_first, total)
        for j in range(k, imu.shape[0]):
            if t_imu_cam[j] > t_last + fe.config.window_s:
                break
            imu_step(j)
        emit(fe.flush())
        n_nvbm, n_tracks = nw.rows, tw.rows
    wall = time.perf_counter() - wall0

    estimates = np.concatenate(est_rows) if est_rows else np.empty(0, ESTIMATE_DTYPE)
    if be is not None:
        files["tdkf"] = out_dir / "tdkf.tum"
        write_tum(files["tdkf"], estimates_to_poses(estimates))
    report: dict = {
        "recording": str(rec.path),
        "rig": rec.rig.source,
        "landmarks": {int(lm.id): lm.frequency_hz for lm in rec.rig.landmarks},
        "duration_s": total,
        "wall_s": wall,
        "realtime_factor": total / wall if wall > 0 else None,
        "events": n_events,
        "events_per_s": n_events / wall if wall > 0 else None,
        "frontend": fe.status,
        "timing_ms": timer.summary_ms(),
        "estimators": list(estimators),
    }
    if be is not None:
        report["backend"] = dict(be.stats)
        report["tdkf_status"] = {name: int((estimates["status"] == code).sum()) for code, name in STATUS_NAMES.items()}
    gt = rec.groundtruth()
    if gt is not None and gt.shape[0] >= 2:
        from station.metrics import frontend_metrics

        report["frontend_metrics"] = frontend_metrics(
            rec.rig, gt, read_nvbm_csv(files["nvbm"]), read_tracks_csv(files["tracks"]),
            window_s=fe.config.window_s, t_range=(t_first + fe.config.window_s, t_last),
        )
        if be is not None:
            from station.metrics import pose_metrics

            report["tdkf_metrics"] = pose_metrics(gt, estimates_to_poses(estimates), t_start_s=t_first)
    files["report"] = out_dir / "report.json"
    files["report"].write_text(json.dumps(report, indent=2, default=_json_default) + "\n")
    return RunResult(out_dir, files, n_events, n_nvbm, n_tracks, total, wall, report)


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)
