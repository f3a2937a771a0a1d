"""The ground-station node: subscribes to every stream that reaches it, records, compares, reports.

Subscribes to ``imu``, ``nvbm``, ``tracks``, both estimators, the back end's calibration (a
series of its versions in ``report.json``), the ground truth, heartbeats and liveliness (never ``events``: they do not leave the UAV). Each message is handled in Zenoh's
callback thread as it arrives (stamped first: the arrival time of the latency figures; no
hand-over to the loop); everything is recorded into ``recording.mcap`` (``recording.mcap.partial``
until the end, its chunks completed once a second: a killed station leaves what it had); the loop
redraws the terminal view (:mod:`station.live`) once a second; at the end :meth:`StationNode.finish`
writes ``tdkf.tum``, ``smoother.tum`` (the received estimates), ``report.json`` and ``report.md``,
each complete or not at all (:mod:`messages.outdir`). The recording also carries the station's Foxglove view
(:mod:`station.foxglove`: the 3D scene in L -- the rig's LEDs, each estimator's pose as a frame
transform, the camera frustum --, the NVBM pixels and time series), which ``foxglove=(HOST, PORT)``
also serves live over Foxglove's WebSocket protocol: the same channels, the same bytes. The folder is the station's own: created and
marked when new, its files of an earlier session replaced (a TUM file of an estimator that sent
nothing this time is removed, so the folder never mixes two sessions).

Its memory is the same after the first minute however long it runs: the series it keeps for the
report and the MCAP writer's chunk indexes live in unlinked temporary files in the folder
(:class:`station.live._Kept`, :class:`station.recorder._SpilledChunkIndexes`); they go with the
process, however it ends. ``NVBM_STATION_MEMTRACE=PATH`` logs where its memory goes
(:mod:`station.memtrace`).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path
from typing import Callable

from nvbm.messages.events import estimates_to_poses
from nvbm.messages.keys import Keys
from nvbm.messages.outdir import atomic_path, atomic_write, ensure_dir
from nvbm.messages.outputs import json_default, write_tum
from nvbm.messages.transport import NodeIO, Received
from nvbm.messages.wire import CalibrationMsg, Estimate, ImuBatch, NvbmBatch, Status, TrackSet, TruthBatch

from .foxglove import FoxgloveView, LiveServer
from .live import StationState, render
from .memtrace import MemTrace
from .recorder import McapRecorder

log = logging.getLogger(__name__)


class StationNode:
    def __init__(self, keys: Keys, io: NodeIO, out_dir: str | Path, *, record: bool = True,
                 view: Callable[[str], None] | None = None, rig=None,
                 foxglove: tuple[str, int] | LiveServer | None = None):
        """``rig``: the vehicle pair's rig (the scene's LEDs and camera; none without it);
        ``foxglove``: the live Foxglove server, or (host, port) to start one on (port 0: any free one,
        see ``self.live.port``); the node stops it in :meth:`finish`."""
        self.keys, self.io = keys, io
        self.out = ensure_dir(out_dir, kind="station")
        self.live = foxglove if isinstance(foxglove, LiveServer) or foxglove is None else LiveServer(*foxglove)
        self.state = StationState(spill_dir=self.out)
        self.recorder = None
        if record or self.live is not None:
            self.recorder = McapRecorder(self.out / "recording.mcap" if record else None, live=self.live)
        self.foxglove = FoxgloveView(self.recorder.write_json, rig) if self.recorder is not None else None
        self.view = view
        self._lock = threading.Lock()
        self._finished = False
        self._memtrace = MemTrace.from_env()  # NVBM_STATION_MEMTRACE: a debugging aid (station/memtrace.py)
        self._topics: dict[str, str] = {}
        for stream, key, cls in (("imu", keys.imu, ImuBatch), ("nvbm", keys.nvbm, NvbmBatch),
                                 ("tracks", keys.tracks, TrackSet), ("tdkf", keys.estimate("tdkf"), Estimate),
                                 ("smoother", keys.estimate("smoother"), Estimate), ("truth", keys.truth, TruthBatch),
                                 ("calibration", keys.calibration, CalibrationMsg),
                                 ("status", keys.all_status, Status)):
            self._topics[stream] = key
            io.subscribe(stream, key, cls, callback=self._on_message)
        io.watch_alive(self._on_alive)

    def _on_alive(self, role: str, name: str, alive: bool) -> None:
        now = time.time_ns()
        with self._lock:
            self.state.on_alive(role, name, alive, now)
            if self.recorder is not None:
                self.recorder.link_event(role, name, alive, now)
        log.info("station: %s/%s %s", role, name, "alive" if alive else "GONE")

    def _on_message(self, r: Received) -> None:
        try:
            self.handle(r)
        except Exception:
            log.exception("station: failed on a %s message", r.stream)

    def handle(self, r: Received) -> None:
        st = self.state
        with self._lock:
            if self._finished:
                return
            st.on_stream(r.stream, r.size, r.recv_ns)
            if isinstance(r.msg, Estimate):
                st.on_estimate(r.msg, r.recv_ns)
            elif isinstance(r.msg, TruthBatch):
                st.on_truth(r.msg)
            elif isinstance(r.msg, Status):
                st.on_status(r.msg, r.recv_ns)
            elif isinstance(r.msg, CalibrationMsg):
                st.on_calibration(r.msg, r.recv_ns)
            if self.recorder is not None:
                topic = self._topics.get(r.stream, r.stream)
                if r.stream == "status":
                    topic = self.keys.status(r.msg.role, r.msg.name)
                self.recorder.write(topic, r.msg, r.recv_ns)
                self.foxglove.on_message(r.msg, r.recv_ns, st)

    def checkpoint(self) -> None:
        """Complete the MCAP chunk in progress (what a kill would otherwise take with it)."""
        with self._lock:
            if self.recorder is not None and not self._finished:
                self.recorder.flush()

    def run(self, stop: threading.Event) -> None:
        """Redraw the view and checkpoint the MCAP once a second until ``stop`` (the messages are
        handled in the callbacks)."""
        while not stop.wait(1.0):
            self.checkpoint()
            with self._lock:
                for stream, s in self.io.stats.items():
                    self.state.on_rx_error(stream, s.rx_errors)
                if self.foxglove is not None and not self._finished:
                    self.foxglove.tick(time.time_ns(), self.state)
                    if self.live is not None:
                        self.live.flush()
                snap = self.state.snapshot() if self.view is not None else None
            if snap is not None:
                self.view(render(snap))
            if self._memtrace is not None:
                self._memtrace.tick()

    def finish(self) -> dict:
        """Write the TUM files, the MCAP and the report; returns the report (what arrives later is ignored)."""
        with self._lock:
            self._finished = True
        if self._memtrace is not None:
            self._memtrace.stop()
        for stream, s in self.io.stats.items():
            self.state.on_rx_error(stream, s.rx_errors)
        first = self.state.truth.first()
        t_start = float(first["t"]) if first is not None else None
        rep = self.state.report(t_start_s=t_start)
        files = {}
        for name in ("tdkf", "smoother"):
            est = self.state.estimates(name)
            path = self.out / f"{name}.tum"
            if est.shape[0]:
                files[name] = str(path)
                write_tum(path, estimates_to_poses(est))
            else:  # an earlier session's: not this one's result
                path.unlink(missing_ok=True)
        if self.recorder is not None:
            self.recorder.close()
            if self.recorder.path is not None:
                files["mcap"] = str(self.recorder.path)
        if self.live is not None:
            self.live.close()
        rep["files"] = files
        self.state.close()
        with atomic_write(self.out / "report.json") as fh:
            fh.write(json.dumps(rep, indent=2, default=json_default) + "\n")
        try:
            from nvbm.evaluation.report import write_report_md

            with atomic_path(self.out / "report.md") as tmp:
                write_report_md(rep, tmp)
        except Exception as exc:  # the markdown table is a convenience; the JSON is the report
            log.warning("station: report.md not written (%s)", exc)
        return rep
