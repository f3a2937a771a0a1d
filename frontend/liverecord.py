"""``nvbm frontend --source ... --record DIR``: the live input's raw events and IMU kept on the UAV.

ECD recording folders ``DIR/part-NNN``, numbered in order, one per connection and every 10 s of
camera time (``rig.toml``, ``events.npz``, ``imu.txt``; ``nvbm play`` reads each), each written as
``DIR/part-NNN.partial`` and renamed when complete (the rule of :mod:`nvbm.messages.outdir` for
long-lived streams), so an interrupted run keeps every part but the open one. The reader child
(:mod:`nvbm.frontend.livechild`) writes them; the front end checks the folder before it starts.
"""

from __future__ import annotations

import logging
import math
import os
import threading
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["LiveRecorder", "check_record_dir"]


class LiveRecorder:
    """The raw input as ECD recording folders ``DIR/part-NNN`` (see the module docstring): ``rig.toml``,
    ``events.npz`` (the project's :class:`~nvbm.messages.formats.npz.EventsNpzWriter`: each batch is a
    copy of its columns, cheap enough for the reader's loop at Mev/s, where formatting text is not)
    and ``imu.txt`` (lines as :func:`~nvbm.messages.formats.ecd.write_imu_txt` writes them, flushed
    batch by batch). A part is written as ``part-NNN.partial`` and renamed when it is closed: at the
    connection's end, and every ``part_s`` seconds of camera time (so an interrupted run loses at most
    the open part; the events of a part become readable when it is closed, the npz being assembled
    then -- in a thread, not to stall the reader). Samples that go back in time (which the formats
    refuse) are counted in ``dropped`` and not written."""

    def __init__(self, folder: str | Path, rig, part_s: float = 10.0):
        self.folder, self.rig, self.part_s = Path(folder), rig, part_s
        self.events = self.imu = self.dropped = 0
        self.parts: list[Path] = []
        self._t_ev = -math.inf
        self._t_imu = -math.inf
        self._t_part = None  # camera time the open part began
        self._closing: list[threading.Thread] = []
        self._open()

    def _open(self) -> None:
        from nvbm.messages.formats.npz import EventsNpzWriter
        from nvbm.messages.outdir import OutputError, partial_path

        folder = self.folder
        try:
            folder.mkdir(parents=True, exist_ok=True)
            used = [int(p.name[5:8]) for p in folder.glob("part-[0-9][0-9][0-9]*") if p.name[5:8].isdigit()]
            self.final = folder / f"part-{max(used, default=-1) + 1:03d}"
            self.path = partial_path(self.final)
            self.path.mkdir()
            self.rig.save(self.path / "rig.toml")
            self._imu = open(self.path / "imu.txt", "w", encoding="ascii", newline="\n")
        except OSError as exc:
            raise OutputError(f"--record {folder}: cannot write {self.final} ({exc.strerror})") from None
        self._events = EventsNpzWriter(self.path / "events.npz")
        self._n_imu_part = 0
        self._t_part = None

    def _roll(self, t: float) -> None:
        if self._t_part is None:
            self._t_part = t
        elif t - self._t_part >= self.part_s:
            self._close_part(background=True)
            self._open()
            self._t_part = t

    def write_events(self, ev: np.ndarray) -> None:
        if ev.shape[0] == 0:
            return
        if ev["t"][0] < self._t_ev or np.any(np.diff(ev["t"]) < 0):
            keep = ev["t"] >= np.maximum.accumulate(np.concatenate(([self._t_ev], ev["t"])))[:-1]
            self.dropped += int((~keep).sum())
            ev = ev[keep]
        if ev.shape[0]:
            self._roll(float(ev["t"][0]))
            self._events.write(ev)
            self._t_ev = float(ev["t"][-1])
            self.events += int(ev.shape[0])

    def write_imu(self, imu: np.ndarray) -> None:
        lines = []
        for s in imu:
            t = float(s["t"])
            if not t > self._t_imu:  # imu.txt's times increase strictly
                self.dropped += 1
                continue
            self._t_imu = t
            lines.append("%.9f %r %r %r %r %r %r\n" % (t, *(float(s[k]) for k in ("ax", "ay", "az", "gx", "gy", "gz"))))
        if lines:
            self._imu.write("".join(lines))
            self._imu.flush()
            self.imu += len(lines)
            self._n_imu_part += len(lines)

    def _close_part(self, background: bool) -> None:
        events, imu, path, final, n_imu = self._events, self._imu, self.path, self.final, self._n_imu_part
        imu.close()
        if n_imu == 0:  # events only (an external IMU): no imu.txt rather than an empty one
            (path / "imu.txt").unlink()
        self.parts.append(final)

        def finish() -> None:
            from nvbm.messages.outdir import write_marker

            try:
                events.close()  # assembles events.npz
                write_marker(path, "recording")
                os.rename(path, final)
            except Exception:
                log.exception("record: could not finish %s", final)

        if background:
            th = threading.Thread(target=finish, name="record-close", daemon=False)
            th.start()
            self._closing.append(th)
        else:
            finish()

    def close(self) -> list[Path]:
        """Close the open part (and wait for the earlier ones); returns every part written."""
        self._close_part(background=False)
        for th in self._closing:
            th.join()
        return self.parts


def check_record_dir(folder: str | Path) -> Path:
    """Make ``folder`` ready for :class:`LiveRecorder` parts: a new or empty folder is created and marked
    (``recording``); one this command recorded before (its marker, and only ``part-*`` in it) gets the
    next parts -- a restarted front end keeps adding to the flight's folder; anything else is refused.

    Raises:
        OutputError: a file, a folder that cannot be written, or one that holds anything else.
    """
    from nvbm.messages.outdir import MARKER, OutputError, check_out_dir, nvbm_kind, prepare_dir

    folder = Path(folder)
    if folder.is_dir() and any(folder.iterdir()):
        names = sorted(p.name for p in folder.iterdir() if p.name != MARKER)
        if nvbm_kind(folder) == "recording" and all(n.startswith("part-") for n in names):
            return folder
        check_out_dir(folder)  # raises with the folder's listing
        raise OutputError(f"--record {folder}: not a folder of live parts; expected a new or empty folder")
    return prepare_dir(folder, kind="recording")
