"""A run folder's files, and the sinks the offline runner streams the front end's outputs into.

:func:`nvbm.runner.compute_run` writes no file: it hands each event batch's NVBMs and tracks to a
:class:`FrontEndSink` -- :class:`MemorySink` keeps them (a short run, a test, a calibration),
:class:`RunFiles` appends them to ``nvbm.csv``, ``tracks.csv`` and ``run.mcap`` as they come
(bounded memory, whatever the recording's length) -- and :func:`write_run` writes the rest of the
folder from the :class:`~nvbm.runner.OfflineRun` it returns: the estimates into ``run.mcap`` and
the TUM files, ``report.json``, ``report.md`` and the plots (:mod:`nvbm.evaluation`).
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from nvbm.messages.events import NVBM_DTYPE, TRACK_DTYPE, estimates_to_poses
from nvbm.messages.outdir import atomic_write
from nvbm.messages.outputs import json_default, nvbm_writer, read_nvbm_csv, read_tracks_csv, tracks_writer, write_tum

if TYPE_CHECKING:
    from .runner import OfflineRun

__all__ = ["FrontEndSink", "MemorySink", "RunFiles", "TUM_FILES", "write_run"]


class FrontEndSink(Protocol):
    """Where :func:`~nvbm.runner.compute_run` puts the front end's outputs as they are produced."""

    n_nvbm: int  # rows written so far
    n_tracks: int

    def write(self, nvbms: np.ndarray, tracks: np.ndarray) -> None:
        """One event batch's ``NVBM_DTYPE`` and ``TRACK_DTYPE`` rows, in time order."""

    def rows(self) -> tuple[np.ndarray, np.ndarray]:
        """Every NVBM and track row written, as the sink keeps them; called after the last write."""


class MemorySink:
    """Keeps the front end's outputs in memory, batch by batch (:func:`~nvbm.runner.compute_run`'s default)."""

    def __init__(self) -> None:
        self.batches: list[tuple[np.ndarray, np.ndarray]] = []
        self.n_nvbm = self.n_tracks = 0

    def write(self, nvbms: np.ndarray, tracks: np.ndarray) -> None:
        self.batches.append((nvbms, tracks))
        self.n_nvbm += int(nvbms.shape[0])
        self.n_tracks += int(tracks.shape[0])

    def rows(self) -> tuple[np.ndarray, np.ndarray]:
        if not self.batches:
            return np.empty(0, NVBM_DTYPE), np.empty(0, TRACK_DTYPE)
        return np.concatenate([b[0] for b in self.batches]), np.concatenate([b[1] for b in self.batches])


class RunFiles:
    """The streamed files of a run folder, a :class:`FrontEndSink`: each batch's rows appended to
    ``nvbm.csv``, ``tracks.csv`` and ``run.mcap`` (bounded memory); :meth:`rows` reads the CSV
    files back (so the front-end metrics score the rows as written: 1 us, 1e-4 px), and the
    estimates go into ``run.mcap`` at the end (:meth:`write_estimates`). Use ``with``, or
    :meth:`close`: what was written is kept, complete, when the run stops half-way."""

    def __init__(self, out_dir: str | Path):
        from nvbm.station.mcap_out import RunMcapWriter

        self.out_dir = Path(out_dir)
        self.files = {"nvbm": self.out_dir / "nvbm.csv", "tracks": self.out_dir / "tracks.csv",
                      "mcap": self.out_dir / "run.mcap"}
        with contextlib.ExitStack() as stack:
            self._nw = stack.enter_context(nvbm_writer(self.files["nvbm"]))
            self._tw = stack.enter_context(tracks_writer(self.files["tracks"]))
            self._mc = stack.enter_context(RunMcapWriter(self.files["mcap"]))
            self._stack = stack.pop_all()
        self._rows: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def n_nvbm(self) -> int:
        return self._nw.rows

    @property
    def n_tracks(self) -> int:
        return self._tw.rows

    def write(self, nvbms: np.ndarray, tracks: np.ndarray) -> None:
        self._nw.write(nvbms)
        self._tw.write(tracks)
        self._mc.write_rows("/nvbm", nvbms)
        self._mc.write_rows("/tracks", tracks)

    def rows(self) -> tuple[np.ndarray, np.ndarray]:
        """The NVBM and track rows read back from the CSV files, which this closes (no more writes)."""
        if self._rows is None:
            self._nw.close()
            self._tw.close()
            self._rows = (read_nvbm_csv(self.files["nvbm"]), read_tracks_csv(self.files["tracks"]))
        return self._rows

    def write_estimates(self, estimates: dict[str, np.ndarray]) -> None:
        for name, rows in estimates.items():
            self._mc.write_estimates(name, rows)

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> "RunFiles":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


#: The TUM file of each estimator in a run folder.
TUM_FILES = {"tdkf": "tdkf.tum", "smoother": "smoother.tum", "batch": "smoother_batch.tum"}


def write_run(run: OfflineRun, out_dir: str | Path, *, plots: bool = False) -> dict[str, Path]:
    """Write an :class:`OfflineRun` into the folder ``out_dir``: ``nvbm.csv``, ``tracks.csv``,
    ``run.mcap``, a TUM file per estimator, ``report.json``, ``report.md`` and, with ``plots``, the
    PNG plots. Files are written in place (:func:`run_offline` stages the folder).

    A run whose front-end outputs were streamed to a :class:`RunFiles` sink in ``out_dir`` already
    has its CSV files and the first part of ``run.mcap``: the estimates are added to it and it is
    closed. Otherwise the front end's outputs are written here from the run's sink.

    Returns:
        file name (``nvbm``, ``tracks``, ``mcap``, the estimators, ``report``, ``report_md``,
        ``plot_*``) -> path, in that order.
    """
    out_dir = Path(out_dir)
    if isinstance(run.sink, RunFiles):
        streamed, replay = run.sink, []
        if streamed.out_dir.resolve() != out_dir.resolve():
            raise ValueError(f"{out_dir}: this run's front-end outputs were streamed into {streamed.out_dir}; "
                           "expected that folder")
    else:  # the same writes, batch by batch, as a streamed run makes (the same MCAP message order)
        streamed = RunFiles(out_dir)
        replay = run.sink.batches if isinstance(run.sink, MemorySink) else [run.sink.rows()]
    with streamed:
        for nvbms, tracks in replay:
            streamed.write(nvbms, tracks)
        streamed.write_estimates(run.estimates)
    files = dict(streamed.files)
    for name, rows in run.estimates.items():
        files[name] = out_dir / TUM_FILES[name]
        write_tum(files[name], estimates_to_poses(rows))
    files["report"] = out_dir / "report.json"
    with atomic_write(files["report"]) as fh:
        fh.write(json.dumps(run.report, indent=2, default=json_default) + "\n")
    from nvbm.evaluation.report import write_report_md

    files["report_md"] = out_dir / "report.md"
    write_report_md(run.report, files["report_md"])
    if plots:
        from nvbm.evaluation.plots import make_plots

        nvbms, tracks = run.frontend_outputs()
        files.update(make_plots(out_dir, rig=run.rig, groundtruth=run.groundtruth, report=run.report,
                                estimates=run.estimates, nvbms=nvbms, tracks=tracks))
    return files
