"""The offline runner: the same pure objects as the live nodes, wired in one process in
timestamp order, deterministically.

Events and IMU are merged on the camera clock (``t_camera = t_imu + time_offset_s``): every event
with ``t <= t_camera`` of an IMU sample is fed before it (events go ahead in batches; the front
end's windows are closed by the IMU samples, in time order). Per IMU sample:

1. the front end predicts its LTKF tracks and closes the windows that ended (NVBMs);
2. the TDKF back end predicts and corrects with the tracks (PnP);
3. the fixed-lag smoother integrates the sample, then makes a keyframe per NVBM window;
4. the front end gets the back end's estimate back (TDKF, else the smoother) for its LTKF.

Computing and writing are apart (evo's core and tools): :func:`compute_run` runs the pipeline,
scores it against ground truth (:mod:`nvbm.evaluation`) and returns an :class:`OfflineRun` -- the
estimates, the front end's outputs and the report dict -- without writing a file;
:func:`~nvbm.run_files.write_run` writes one (CSV, MCAP, TUM, ``report.json``, ``report.md``,
plots). :func:`run_offline`, what ``nvbm run`` and the tests call, does both into an output folder.

The front end's outputs stream: :func:`compute_run` hands each event batch's NVBMs and tracks to a
sink (:class:`~nvbm.run_files.FrontEndSink`) instead of keeping a long recording's rows for the
whole run, and :func:`run_offline`'s sink (:class:`~nvbm.run_files.RunFiles`) appends them to
``nvbm.csv``, ``tracks.csv`` and ``run.mcap`` as they are produced; the front-end metrics then read
them back from the CSV files. Estimates are kept (200 rows/s) for the TUM files, the MCAP file and
the report. The output folder
is built under a temporary name beside its final one and renamed into place at the end
(:class:`messages.outdir.StagedDir`); ``report.json`` says ``"status": "complete"``, or
``"interrupted"`` for a run stopped by SIGINT (what it had by then: the CSV, MCAP and TUM files, no
report.md or plots).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Callable

import numpy as np

from nvbm.frontend.pipeline import FrontEnd, FrontEndConfig, FrontEndOutput
from nvbm.messages.camera import undistort_pixels
from nvbm.messages.errors import NvbmError
from nvbm.messages.events import ESTIMATE_DTYPE, STATUS_NAMES, estimates_to_poses
from nvbm.messages.feedback import BackendFeedback
from nvbm.messages.outdir import StagedDir, atomic_write, check_disjoint
from nvbm.messages.outputs import json_default, write_tum
from nvbm.messages.recording import Recording
from nvbm.messages.rig import Rig

from .profiling import BlockTimer
from .run_files import FrontEndSink, MemorySink, RunFiles, write_run

log = logging.getLogger(__name__)

#: Estimators `nvbm run --estimators` can select (the default runs all of them):
#: the paper's filter, the GTSAM fixed-lag smoother, and the GTSAM batch smoother.
ESTIMATORS: tuple[str, ...] = ("tdkf", "smoother", "batch")


class RunError(NvbmError):
    """A run could not be set up (bad options, nothing to read)."""


def parse_estimators(spec: str | None) -> tuple[str, ...]:
    """``None``/``"all"`` -> every estimator; ``"none"`` -> front end only; else a comma list."""
    if spec is None or spec.strip() == "all":
        return ESTIMATORS
    if spec.strip() == "none":
        return ()
    names = tuple(dict.fromkeys(s.strip() for s in spec.split(",") if s.strip()))
    unknown = [n for n in names if n not in ESTIMATORS]
    if unknown or not names:
        raise RunError(
            f"--estimators: unknown estimator {unknown[0] if unknown else spec!r} "
            f"(available: {', '.join(ESTIMATORS)}; or 'none' for the front end alone)"
        )
    return names


@dataclass
class RunResult:
    """What :func:`run_offline` wrote: the folder, its files (name -> path), counts, the report."""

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


@dataclass
class OfflineRun:
    """What :func:`compute_run` computed, before anything is written (:func:`write_run`)."""

    rig: Rig
    groundtruth: np.ndarray | None  # POSE_DTYPE T_LB, as the recording has it (None: no ground truth)
    estimates: dict[str, np.ndarray]  # estimator name -> ESTIMATE_DTYPE rows (camera clock)
    sink: FrontEndSink  # holds the front end's outputs (frontend_outputs())
    report: dict  # what report.json says
    n_events: int
    n_nvbm: int
    n_track_rows: int
    recording_s: float
    wall_s: float

    def frontend_outputs(self) -> tuple[np.ndarray, np.ndarray]:
        """All NVBM rows and all track rows (``NVBM_DTYPE``, ``TRACK_DTYPE``), from the sink."""
        return self.sink.rows()


def _smoother_rows(estimates) -> np.ndarray:
    """``SmootherEstimate`` list -> ``ESTIMATE_DTYPE`` rows."""
    from nvbm.backend.geometry import quat_xyzw_from_R

    out = np.empty(len(estimates), ESTIMATE_DTYPE)
    for k, e in enumerate(estimates):
        var = np.diag(e.cov_pose)[3:] if e.cov_pose is not None else np.full(3, np.nan)
        out[k] = (e.t_s, *e.p_LB, *quat_xyzw_from_R(e.R_LB), *e.v_L, *var, 2 if e.keyframe else 1, 0)
    return out


class _Estimators:
    """The selected back ends, fed per IMU sample in the order given in the module docstring."""

    def __init__(self, rig, names: tuple[str, ...], timer: BlockTimer, backend_config=None, smoother_config=None,
                 calibration: str = "fixed", rover=None):
        self.rig = rig
        self.names = names
        self.timer = timer
        self.calibration_mode = calibration
        self.calibration_versions: list[int] = []  # the versions the TDKF and front end switched to, in order
        self._cal_poll_t = -np.inf
        self.tdkf = self.smoother = self.batch = None
        self.smoother_rover_models = ("static", "static")
        if "tdkf" in names:
            from nvbm.backend.pipeline import BackEnd

            self.tdkf = BackEnd(rig, backend_config, profiler=timer.block, rover=rover)
        if "smoother" in names or "batch" in names:
            from nvbm.backend.smoother import BatchSmoother, FixedLagSmoother, SmootherConfig

            cfg = smoother_config or SmootherConfig()
            if smoother_config is None and "calibration" in {f.name for f in fields(cfg)}:
                cfg = replace(cfg, calibration=calibration)  # the run's mode unless configured
            from nvbm.backend.smoother.relative import smoother_rovers

            # the rover model each form takes (relative.py): the fixed-lag's, the batch's
            self.smoother_rover_models, (sm_rover, batch_rover) = smoother_rovers(rover, self.tdkf is not None)
            if "smoother" in names:
                self.smoother = FixedLagSmoother(rig, cfg, rover=sm_rover)
            if "batch" in names:
                self.batch = BatchSmoother(rig, cfg, rover=batch_rover)
        self.rows = {"tdkf": [], "smoother": []}
        self.offset = rig.camera_imu.time_offset_s

    def step(self, sample: np.ndarray, fe_out: FrontEndOutput) -> BackendFeedback | None:
        t_cam = float(sample["t"][0]) + self.offset
        accel = np.array([sample["ax"][0], sample["ay"][0], sample["az"][0]])
        gyro = np.array([sample["gx"][0], sample["gy"][0], sample["gz"][0]])
        if self.tdkf is not None:
            pred = self.tdkf.process_imu(sample)
            corr = self.tdkf.process_tracks(fe_out.tracks)
            row = corr if corr.shape[0] else pred
            if row.shape[0]:
                self.rows["tdkf"].append(row)
        windows = []
        if fe_out.nvbms.shape[0] and (self.smoother is not None or self.batch is not None):
            nv = fe_out.nvbms
            for t_w in np.unique(nv["t"]):
                m = nv["t"] == t_w
                uv = undistort_pixels(self.rig.camera, np.stack([nv["u_px"][m], nv["v_px"][m]], -1))
                windows.append((float(t_w), nv["landmark_id"][m].astype(np.int64), uv))
        if self.smoother is not None:
            with self.timer.block("smoother_imu"):
                est = self.smoother.add_imu(t_cam, accel, gyro)
            made = []
            for t_w, ids, uv in windows:
                with self.timer.block("smoother_update"):
                    kf = self.smoother.add_nvbm(t_w, ids, uv)
                if kf is not None:
                    made.append(kf)
            # a keyframe estimate when one is made, else the IMU-rate prediction
            out = made if made else ([est] if est is not None else [])
            if out:
                self.rows["smoother"].append(_smoother_rows(out))
        if self.batch is not None:
            self.batch.add_imu(t_cam, accel, gyro)
            for t_w, ids, uv in windows:
                self.batch.add_nvbm(t_w, ids, uv)
        if self.tdkf is not None:
            return self.tdkf.feedback()
        if self.smoother is not None and self.smoother.initialised:
            e = self.smoother.estimate()
            if e is not None:
                return BackendFeedback(e.t_s, e.R_LB, e.p_LB, e.v_L, e.bias_gyro)
        return None

    def new_calibration(self, t_cam: float):
        """Online: the fixed-lag smoother's calibration once a second of data, when its version is newer
        than the last one taken (the TDKF takes it here; the caller hands it to the front end); else ``None``."""
        if self.calibration_mode != "online" or t_cam - self._cal_poll_t < 1.0:
            return None
        self._cal_poll_t = t_cam
        get = getattr(self.smoother, "calibration", None)
        if not callable(get):
            return None
        cal = get()
        last = self.calibration_versions[-1] if self.calibration_versions else 0
        if cal.version <= last:
            return None
        self.calibration_versions.append(int(cal.version))
        if self.tdkf is not None:
            self.tdkf.set_calibration(cal)
        return cal

    def final_calibration(self) -> dict:
        """``report.json``'s ``calibration``: the mode, which estimator's, and the final values with sigmas."""
        from nvbm.messages.calibration import Calibration

        cal, source = None, "rig"
        if self.calibration_mode == "online":
            for name, sm in (("batch", self.batch), ("smoother", self.smoother)):
                get = getattr(sm, "calibration", None)
                if callable(get):
                    try:
                        cal, source = get(), name
                        break
                    except NvbmError as exc:  # e.g. a batch that did not solve
                        log.warning("%s calibration unavailable: %s", name, exc)
        if cal is None:
            cal = Calibration.from_rig(self.rig)
        return {"mode": self.calibration_mode, "source": source, "versions_used": list(self.calibration_versions),
                "final": cal.to_dict()}

    def estimates(self, name: str) -> np.ndarray:
        rows = self.rows.get(name, [])
        return np.concatenate(rows) if rows else np.empty(0, ESTIMATE_DTYPE)

    def solve_batch(self, progress=None) -> np.ndarray:
        tdkf = self.estimates("tdkf")
        initial = None
        if tdkf.shape[0] > 1:
            from scipy.spatial.transform import Rotation, Slerp

            ok = tdkf[tdkf["status"] > 0]
            if ok.shape[0] > 1:
                slerp = Slerp(ok["t"], Rotation.from_quat(np.stack([ok[k] for k in ("qx", "qy", "qz", "qw")], -1)))

                def initial(t: float):
                    tt = float(np.clip(t, ok["t"][0], ok["t"][-1]))
                    p = np.array([np.interp(tt, ok["t"], ok[k]) for k in ("px", "py", "pz")])
                    v = np.array([np.interp(tt, ok["t"], ok[k]) for k in ("vx", "vy", "vz")])
                    return slerp([tt]).as_matrix()[0], p, v

        with self.timer.block("batch_solve"):
            sol = self.batch.solve(initial=initial, progress=progress)
        return _smoother_rows(sol)


def run_offline(
    rec: Recording,
    out_dir: str | Path,
    *,
    estimators: tuple[str, ...] = (),
    frontend_config: FrontEndConfig | None = None,
    backend_config=None,
    smoother_config=None,
    progress: Callable[[float, float], None] | None = None,
    batch_events: int = 200_000,
    plots: bool = False,
    overwrite: bool = False,
    allow_gaps: bool = False,
    calibration: str | None = None,
    rover_model: str | None = None,
) -> RunResult:
    """Run the front end (and the selected estimators) over a recording and write the results:
    :func:`compute_run`, its front-end outputs streamed into the folder's files (:class:`RunFiles`),
    then :func:`write_run`.

    Args:
        rec: an opened recording.
        out_dir: output folder, written whole when the run ends (see the module docstring); it
            must not be, hold or lie inside the recording.
        estimators: names from :data:`ESTIMATORS`; empty runs the front end alone.
        progress: called as ``progress(t_done_s, t_total_s)`` after each event batch.
        plots: also write the PNG plots (needs matplotlib).
        allow_gaps: accept gaps over a minute in the events or the IMU (:mod:`nvbm.messages.validate`).
        calibration: ``"fixed"``, ``"online"`` or ``None`` (online when the rig declares
            ``[uncertainty]``), see :func:`compute_run`.
        rover_model: ``"static"``, ``"imu"`` or ``None`` (the default), see :func:`compute_run`.
        overwrite: replace an earlier nvbm output in ``out_dir`` (``nvbm run --force``); without
            it a non-empty ``out_dir`` is an :class:`~messages.outdir.OutputError`, as is one nvbm
            did not write.

    Raises:
        KeyboardInterrupt: after the interrupted run's folder is in place (its message says where).
    """
    estimators = _check_estimators(estimators)
    from nvbm.messages.validate import check_for_run

    rec = check_for_run(rec, estimators, allow_gaps=allow_gaps)  # IMU, landmarks, span, gaps: before any output
    from nvbm.backend.rover import rover_model_for

    rover_model_for(rover_model, rec.rig, _rover_imu(rec) is not None)  # a bad --rover-model: before any output
    out_dir = Path(out_dir)
    rig_file = Path(rec.rig.source)
    check_disjoint([rec.path, rig_file if rig_file.is_file() else None], [out_dir])
    sofar = RunSoFar()
    with StagedDir(out_dir, kind="run", force=overwrite) as stage:
        try:
            res = _run(rec, stage.path, sofar, estimators=estimators, frontend_config=frontend_config,
                       backend_config=backend_config, smoother_config=smoother_config, progress=progress,
                       batch_events=batch_events, plots=plots, calibration=calibration, rover_model=rover_model)
        except KeyboardInterrupt:
            _write_interrupted(stage.path, rec, sofar)
            final = stage.commit()
            raise KeyboardInterrupt(f'the run so far is in {final} (report.json: "status": "interrupted")') from None
        final = stage.commit()
    res.out_dir = final
    res.files = {k: final / Path(p).relative_to(stage.path) for k, p in res.files.items()}
    return res


@dataclass
class RunSoFar:
    """What a run has done so far (:func:`compute_run` keeps it up to date): the report of an
    interrupted one."""

    events: int = 0
    t_done_s: float = 0.0
    total_s: float = 0.0
    wall0: float = field(default_factory=time.perf_counter)
    frontend: FrontEnd | None = None
    estimators: "_Estimators | None" = None


def _write_interrupted(out_dir: Path, rec: Recording, sofar: RunSoFar) -> None:
    """An interrupted run's folder: ``report.json`` with ``"status": "interrupted"`` and how far it
    got, the TUM files of the estimates so far; nothing only a complete run has (report.md, plots)."""
    for p in [out_dir / "report.md", *out_dir.glob("*.png")]:
        p.unlink(missing_ok=True)
    est = sofar.estimators
    names = {"tdkf": "tdkf.tum", "smoother": "smoother.tum"}
    if est is not None:
        for name in est.names:
            rows = est.estimates(name) if name in names else None
            if rows is not None and rows.shape[0]:
                write_tum(out_dir / names[name], estimates_to_poses(rows))
    report = {
        "status": "interrupted",
        "recording": str(rec.path),
        "rig": rec.rig.source,
        "duration_s": sofar.total_s,
        "processed_s": sofar.t_done_s,
        "wall_s": time.perf_counter() - sofar.wall0,
        "events": sofar.events,
        "frontend": sofar.frontend.status if sofar.frontend is not None else None,
        "estimators": list(est.names) if est is not None else [],
    }
    with atomic_write(out_dir / "report.json") as fh:
        fh.write(json.dumps(report, indent=2, default=json_default) + "\n")


def _run(rec: Recording, out_dir: Path, sofar: RunSoFar, *, estimators: tuple[str, ...], frontend_config,
         backend_config, smoother_config, progress, batch_events: int, plots: bool,
         calibration: str | None = None, rover_model: str | None = None) -> RunResult:
    """:func:`run_offline`'s work, into the (temporary) folder ``out_dir``; ``sofar`` follows it.

    The front end's outputs stream into the folder's files as they come (:class:`RunFiles`); the
    files written so far are closed, complete up to the interruption, when a run is interrupted.
    """
    with RunFiles(out_dir) as sink:
        run = compute_run(rec, estimators=estimators, frontend_config=frontend_config, backend_config=backend_config,
                          smoother_config=smoother_config, progress=progress, batch_events=batch_events, sink=sink,
                          calibration=calibration, rover_model=rover_model,
                          sofar=sofar)
        files = write_run(run, out_dir, plots=plots)
    return RunResult(out_dir, files, run.n_events, run.n_nvbm, run.n_track_rows, run.recording_s, run.wall_s,
                     run.report)


def _check_estimators(names) -> tuple[str, ...]:
    for name in names:
        if name not in ESTIMATORS:
            raise RunError(f"unknown estimator {name!r} (available: {', '.join(ESTIMATORS)})")
    return tuple(names)


def compute_run(
    rec: Recording,
    *,
    estimators: tuple[str, ...] = (),
    frontend_config: FrontEndConfig | None = None,
    backend_config=None,
    smoother_config=None,
    progress: Callable[[float, float], None] | None = None,
    batch_events: int = 200_000,
    sink: FrontEndSink | None = None,
    sofar: RunSoFar | None = None,
    calibration: str | None = None,
    rover_model: str | None = None,
) -> OfflineRun:
    """Run the front end (and the selected estimators) over a recording and score the results
    against its ground truth (when it has some); writes no file.

    Args:
        rec: an opened recording (read: events, IMU, ground truth, ``truth_projections.npz``).
        estimators: names from :data:`ESTIMATORS`; empty runs the front end alone.
        progress: called as ``progress(t_done_s, t_total_s)`` after each event batch.
        sink: gets the front end's outputs, one :meth:`~FrontEndSink.write` per event batch, and
            gives them back for the front-end metrics (:meth:`~FrontEndSink.rows`). The default,
            :class:`MemorySink`, keeps the whole run's rows in memory; for a long recording pass
            a streaming one, as :func:`run_offline` does (:class:`RunFiles`: the run's CSV and
            MCAP files, written as the rows come). The metrics score what the sink gives back:
            the rows as written to the CSV files (1 us, 1e-4 px) or, in memory, unrounded.
        sofar: kept up to date as the run goes (what an interrupted run's report says).
        calibration: ``"fixed"`` (the rig file), ``"online"`` (the smoothers estimate it; once a
            second of data the fixed-lag smoother's newer version goes to the TDKF and the front
            end) or ``None``: online when the rig declares ``[uncertainty]``. ``report.json``'s
            ``calibration`` holds the final one with its sigmas (the batch smoother's when it ran).
        rover_model: how the TDKF path models the rover (:mod:`nvbm.backend.rover`): ``"static"``
            (L inertial, the paper's model), ``"imu"`` (the rover's own IMU: the relative rate in
            Madgwick and the front end's rotation model, gravity's direction in L from the rover
            gyro, the relative acceleration in the TDKF), ``"constant-velocity"`` (no rover IMU: the
            rover's rate estimated from PnP and the UAV gyro, :class:`~nvbm.backend.rover.ConstantRateRover`)
            or ``None``: ``imu`` when the recording has
            a rover IMU and the rig a ``[rover_imu]`` table, else ``static``. The smoothers take
            it too (:mod:`nvbm.backend.smoother.relative`; ``constant-velocity`` the fixed-lag
            form only, and only beside the TDKF, whose model it is). ``report.json``'s
            ``rover_model`` says which one each estimator ran.

    Returns:
        the estimates, the front end's outputs (in ``sink``) and the report dict (``report.json``).
    """
    estimators = _check_estimators(estimators)
    sink = MemorySink() if sink is None else sink
    sofar = RunSoFar() if sofar is None else sofar
    timer = BlockTimer()
    fe = FrontEnd(rec.rig, frontend_config, profiler=timer.block)
    from .flags import calibration_mode

    mode = calibration_mode(calibration, rec.rig)
    from nvbm.backend.rover import RoverMotion, rover_model_for

    rover_samples = _rover_imu(rec)
    rover_mode = rover_model_for(rover_model, rec.rig, rover_samples is not None)
    rover = None
    if rover_mode == "imu":
        rover = RoverMotion(rover_samples, rec.rig.rover_imu, gravity=rec.rig.imu.gravity)
    elif rover_mode == "constant-velocity":
        from nvbm.backend.pipeline import BackEndConfig
        from nvbm.backend.rover import CV_ACCEL_BIAS_RANDOM_WALK, ConstantRateRover

        rover = ConstantRateRover(rec.rig.imu.gravity_L)
        if backend_config is None:  # the bias state takes the rover's unmodelled acceleration
            backend_config = BackEndConfig(accel_bias_random_walk=CV_ACCEL_BIAS_RANDOM_WALK)
    est = _Estimators(rec.rig, estimators, timer, backend_config, smoother_config, calibration=mode, rover=rover)
    sofar.frontend, sofar.estimators = fe, est
    imu = rec.imu()
    t_imu_cam = imu["t"] + rec.rig.camera_imu.time_offset_s
    t_first, t_last = rec.duration_s()
    total = max(t_last - t_first, 1e-9)
    sofar.total_s = total
    n_events = 0
    hist = _HistogramProbe(t_first + 0.5 * total)
    wall0 = time.perf_counter()

    pending: list[FrontEndOutput] = []

    def emit(o: FrontEndOutput) -> None:
        pending.append(o)

    def flush() -> None:  # one sink write per event batch, not per IMU sample (a formatted CSV write each)
        if pending:
            sink.write(np.concatenate([o.nvbms for o in pending]), np.concatenate([o.tracks for o in pending]))
            pending.clear()

    relative_gyro = rover is not None and est.tdkf is not None

    def imu_step(j: int) -> None:
        sample = imu[j : j + 1]
        fe_sample = sample
        if relative_gyro:  # the front end's rotation model sees B's rate relative to the moving L
            fe_sample = sample.copy()
            w = est.tdkf.relative_gyro(float(t_imu_cam[j]), np.array([sample["gx"][0], sample["gy"][0], sample["gz"][0]]))
            fe_sample["gx"], fe_sample["gy"], fe_sample["gz"] = w
        o = fe.process_imu(fe_sample)
        emit(o)
        hist.look(fe, o)
        if estimators:
            fe.set_estimate(est.step(sample, o))
            cal = est.new_calibration(float(sample["t"][0]) + rec.rig.camera_imu.time_offset_s)
            if cal is not None:
                fe.set_calibration(cal)

    # Events are fed ahead in big batches (transitions are vectorised per batch); the IMU
    # samples, in order, then close the windows and drive the LTKF and the back ends.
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
        flush()
        sofar.events, sofar.t_done_s = n_events, t_end - t_first
        if progress is not None:
            progress(t_end - t_first, total)
    for j in range(k, imu.shape[0]):
        if t_imu_cam[j] > t_last + fe.config.window_s:
            break
        imu_step(j)
    emit(fe.flush())
    flush()

    results: dict[str, np.ndarray] = {}
    if est.tdkf is not None:
        results["tdkf"] = est.estimates("tdkf")
    if est.smoother is not None:
        results["smoother"] = est.estimates("smoother")
    if est.batch is not None:
        try:
            results["batch"] = est.solve_batch()
        except NvbmError as exc:
            log.warning("batch smoother failed: %s", exc)
            results["batch"] = np.empty(0, ESTIMATE_DTYPE)
    wall = time.perf_counter() - wall0

    report: dict = {
        "status": "complete",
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
        "rover_model": {"model": rover_mode, "tdkf": rover_mode if est.tdkf is not None else None,
                        "frontend": rover_mode if relative_gyro else "static",
                        "smoother": est.smoother_rover_models[0] if est.smoother is not None else None,
                        "batch": est.smoother_rover_models[1] if est.batch is not None else None},
    }
    if est.tdkf is not None:
        report["backend"] = dict(est.tdkf.stats)
        report["tdkf_status"] = {n: int((results["tdkf"]["status"] == c).sum()) for c, n in STATUS_NAMES.items()}
    if est.smoother is not None:
        st = dict(est.smoother.stats)
        report["smoother"] = {k: v for k, v in st.items() if isinstance(v, (int, float, str))}
    if estimators:
        report["calibration"] = est.final_calibration()
    gt = rec.groundtruth()
    if gt is not None and gt.shape[0] >= 2:
        from nvbm.evaluation.metrics import PixelTruth, frontend_metrics, pose_metrics

        pixel_truth = None
        truth_file = Path(rec.path) / "truth_projections.npz"  # the simulator's, when present
        if truth_file.is_file():
            try:
                pixel_truth = PixelTruth.load(truth_file)
            except (OSError, KeyError, ValueError) as exc:
                log.warning("%s: unreadable, scoring tracks against the interpolated ground truth (%s)", truth_file, exc)
        report["frontend_metrics"] = frontend_metrics(
            rec.rig, gt, *sink.rows(),
            window_s=fe.config.window_s, t_range=(t_first + fe.config.window_s, t_last), pixel_truth=pixel_truth,
        )
        for name, rows in results.items():
            report[f"{name}_metrics"] = pose_metrics(gt, estimates_to_poses(rows), t_start_s=t_first)
    if hist.freqs is not None:
        report["histogram_window"] = {"t_s": hist.t, "freqs_hz": hist.freqs, "fit": hist.fit}
    return OfflineRun(rec.rig, gt, results, sink, report, n_events, sink.n_nvbm, sink.n_tracks, total, wall)


def _rover_imu(rec):
    """The recording's rover IMU samples, or None (none recorded, or a reader without the method:
    e.g. ``nvbm calibrate``'s time window of a recording)."""
    get = getattr(rec, "rover_imu", None)
    return get() if callable(get) else None


class _HistogramProbe:
    """Keeps one window's transition frequencies and mixture fit (for the histogram plot)."""

    def __init__(self, t_want: float):
        self.t_want = t_want
        self.t: float | None = None
        self.freqs: list[float] | None = None
        self.fit: dict | None = None

    def look(self, fe: FrontEnd, o: FrontEndOutput) -> None:
        if self.freqs is not None or o.nvbms.shape[0] == 0 or float(o.nvbms["t"][-1]) < self.t_want:
            return
        win = getattr(fe, "last_window_freqs", None)
        fit = fe.last_fit
        if win is None or fit is None:
            return
        self.t = float(o.nvbms["t"][-1])
        self.freqs = [float(f) for f in win]
        self.fit = {"means": np.asarray(fit.means).tolist(), "stds": np.asarray(fit.stds).tolist(),
                    "weights": np.asarray(fit.weights).tolist()}

