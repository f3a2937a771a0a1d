"""The ground station's state and terminal view: rates, latencies, link state, running errors.

:class:`StationState` is fed decoded messages (no Zenoh here) and keeps what the view and the
final report need: the estimates of each source, the ground truth, per-stream counts and sizes,
end-to-end latencies (station receive time minus the ``origin_stamp_ns`` of the UAV message the
estimate answers -- the window close on the UAV for the filter's tracks and the smoother's
NVBMs), liveliness changes and gaps. :func:`render` formats a snapshot as a text block.

Its memory does not grow with the run: each series (a source's estimates, their receive times and
latencies, its outages; the ground truth) keeps its newest rows in a fixed ring for the live view
(:data:`KEEP_ROWS`) and writes every row to an unlinked temporary file in the station's folder,
mapped back once for the report and the TUM files (:class:`_Kept`); the outages are noted as the
estimates arrive. The report's figures are those of every row, as if all were kept in memory.

Each series (the estimates of each source, the ground truth) passes through its own
:class:`~nvbm.messages.streamclock.StreamClock`: a sample far from its series' clock is left out of
the series and counted (the report's ``time_dropped``); a run of consistent samples more than a
second behind is its source starting again (a recording replayed): logged once, and the series
starts afresh (``restarts``), so the TUM files and errors describe the latest run.
"""

from __future__ import annotations

import logging
import mmap
import tempfile
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nvbm.messages.events import ESTIMATE_DTYPE, POSE_DTYPE, STATUS_NAMES, estimates_to_poses
from nvbm.messages.ratelimit import RateLimitedLog
from nvbm.messages.streamclock import RESTART, ClockConfig, StreamClock
from nvbm.messages.wire import Estimate, Status, TruthBatch

log = logging.getLogger(__name__)

RATE_WINDOW_S = 2.0
GAP_S = 0.5  # an estimate stream silent this long is an outage


# per received estimate, beside its ESTIMATE_DTYPE row: the station's receive time and the latencies of the
# report (float64: the report's percentiles are those of the values computed per message)
_RX_DTYPE = np.dtype([("recv_ns", np.int64), ("latency_ms", np.float64), ("to_publish_ms", np.float64),
                      ("compute_ms", np.float64)])
LIVE_ROWS = 400  # the live view's latency percentiles: over the newest this many estimates of a source


KEEP_ROWS = 16384  # rows of each series held in memory for the live view (~80 s of a 200 Hz filter)
_GAP_DTYPE = np.dtype([("from_wall_s", np.float64), ("duration_s", np.float64), ("from_t_s", np.float64),
                       ("to_t_s", np.float64)])


class _Kept:
    """A series of rows that costs the same memory however long it grows: the newest ``keep`` rows
    in a ring (allocated and written once, so its pages are resident from the start), and every
    row appended, in blocks, to an unlinked temporary file in ``spill_dir`` (the system's
    temporary folder when None) that :meth:`all` maps back for the report and the TUM files at
    the end. The file goes with the process however it ends; the recording holds the data too."""

    def __init__(self, dtype: np.dtype, keep: int = KEEP_ROWS, spill_dir: str | Path | None = None):
        self.dtype = np.dtype(dtype)
        self.keep = max(int(keep), 2)
        self._block = min(1024, self.keep // 2)  # rows written to the file at a time
        self._ring = np.zeros(self.keep, self.dtype)
        self._ring.view(np.uint8)[:] = 0  # touch every page now: the memory does not move with the run
        self._dir = spill_dir
        self._f = None
        self.n = 0  # rows appended since the start (or the last reset)
        self._spilled = 0  # of which written to the file
        self._first = None

    def reset(self) -> None:
        """Empty the series (its source started again)."""
        self.n = self._spilled = 0
        self._first = None
        if self._f is not None:
            self._f.seek(0)
            self._f.truncate()

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def append(self, row: tuple) -> None:
        """One row from a tuple of its fields."""
        self._ring[self.n % self.keep] = row
        self._added(1)

    def extend(self, rows: np.ndarray) -> None:
        i, k = 0, rows.shape[0]
        while i < k:
            j = self.n % self.keep
            m = min(k - i, self.keep - j, self.keep - (self.n - self._spilled))  # never over rows not yet written
            self._ring[j : j + m] = rows[i : i + m]
            i += m
            self._added(m)

    def _added(self, m: int) -> None:
        if self.n == 0:
            self._first = self._ring[0].copy()
        self.n += m
        if self.n - self._spilled >= self._block:
            self._spill()

    def _spill(self) -> None:
        if self._f is None:
            self._f = tempfile.TemporaryFile(dir=self._dir, prefix=".nvbm-station-")
        while self._spilled < self.n:
            j = self._spilled % self.keep
            m = min(self.n - self._spilled, self.keep - j)
            self._f.write(self._ring[j : j + m].data)
            self._spilled += m

    def first(self):
        """The oldest row (None when empty)."""
        return self._first

    def last(self):
        """The newest row (None when empty)."""
        return self._ring[(self.n - 1) % self.keep] if self.n else None

    def newest(self, k: int | None = None) -> np.ndarray:
        """A copy of the newest ``k`` rows (all those in memory by default), oldest first."""
        k = min(self.n, self.keep, self.keep if k is None else max(int(k), 0))
        end = self.n % self.keep or (self.keep if self.n else 0)
        if k <= end:
            return self._ring[end - k : end].copy()
        return np.concatenate([self._ring[self.keep - (k - end):], self._ring[:end]])

    def since(self, t_cut: float) -> np.ndarray:
        """The rows in memory with ``t >= t_cut``, looking only at the newest ones (a window doubled
        until it starts before ``t_cut``, as :func:`_since`): the live view's cost does not grow
        with the run."""
        have = min(self.n, self.keep)
        w = 256
        while w < have and self._ring["t"][(self.n - w) % self.keep] >= t_cut:
            w *= 2
        tail = self.newest(w)
        return tail[tail["t"] >= t_cut]

    def all(self) -> np.ndarray:
        """Every row appended, oldest first: a read-only array over the file mapped back (its pages
        are the file's, which the system may drop and read again)."""
        if self.n == 0:
            return np.empty(0, self.dtype)
        self._spill()
        self._f.flush()
        mm = mmap.mmap(self._f.fileno(), self.n * self.dtype.itemsize, access=mmap.ACCESS_READ)
        return np.frombuffer(mm, self.dtype, count=self.n)

    @property
    def view(self) -> np.ndarray:
        """:meth:`all`: the whole series (read from its file: for the end of a run, not the live view)."""
        return self.all()


@dataclass
class _Stream:
    rx: int = 0
    bytes: int = 0
    recent: deque = field(default_factory=deque)  # (recv_ns, size) in the rate window, oldest first


def _since(rows: np.ndarray, t_cut: float) -> np.ndarray:
    """``rows[rows["t"] >= t_cut]``, looking only at the newest rows (a window doubled until it starts
    before ``t_cut``): the live view's cost does not grow with the run. The series are in time order
    up to their clock's tolerance."""
    w = 256
    while w < rows.shape[0] and rows["t"][-w] >= t_cut:
        w *= 2
    tail = rows[-w:]
    return tail[tail["t"] >= t_cut]


class _Source:
    """One estimator's series: its rows and their receive rows (one each per estimate), the outages
    seen (silences over ``GAP_S``) and what the publisher's sequence numbers promise."""

    def __init__(self, spill_dir: str | Path | None = None):
        self.rows = _Kept(ESTIMATE_DTYPE, spill_dir=spill_dir)
        # recv_ns, latency_ms (origin -> here), to_publish_ms (origin -> the estimator's publish: UAV + rover),
        # compute_ms: one _RX_DTYPE row per row of ``rows``
        self.rx = _Kept(_RX_DTYPE, spill_dir=spill_dir)
        self.outages = _Kept(_GAP_DTYPE, keep=64, spill_dir=spill_dir)
        self.reset(0)

    def reset(self, seq_base: int) -> None:
        """Start afresh (its source started again): ``seq_base`` seqs before it are not expected of it."""
        for k in (self.rows, self.rx, self.outages):
            k.reset()
        self.seq_base = seq_base
        self.n_runs = 0  # publisher runs seen (a restart starts at seq 1)
        self.runs_seq = 0  # the last seqs of the runs before the current one, summed
        self.last_seq = 0
        self.last_recv_ns: int | None = None
        self.last_t = 0.0

    def close(self) -> None:
        for k in (self.rows, self.rx, self.outages):
            k.close()


class StationState:
    """``spill_dir``: where the series' files go (the station's output folder; the system's temporary
    folder when None)."""

    def __init__(self, clock: ClockConfig = ClockConfig(), spill_dir: str | Path | None = None):
        self.t0_ns = time.time_ns()
        self._spill_dir = spill_dir
        self._clock_config = clock
        self.clocks: dict[str, StreamClock] = {}  # per series: each source's estimates, "truth"
        self.time_dropped: dict[str, int] = {}
        self._log = RateLimitedLog(log)
        self.streams: dict[str, _Stream] = {}
        self.sources: dict[str, _Source] = {}
        self.truth = _Kept(POSE_DTYPE, spill_dir=spill_dir)
        self.alive: dict[tuple[str, str], bool] = {}
        self.link_events: list[dict] = []
        self.nodes: dict[str, dict] = {}
        self.rx_errors: dict[str, int] = {}
        # the calibration series: one row per new version received (recv wall s, version, t_s, fx, fy, cx,
        # cy, time offset s, tilt deg), and the newest calibration's JSON form
        self.calibration_rows: list[dict] = []
        self.calibration_last: dict | None = None
        self.calibration_rx = 0
        # the back end's rover IMU state and rover model (its heartbeat; a change comes in an extra one at
        # once): the newest, and every change with the station's receive time
        self.rover_imu: dict | None = None
        self.rover_imu_changes: list[dict] = []

    # ------------------------------------------------------------------ inputs
    def on_stream(self, stream: str, size: int, recv_ns: int) -> None:
        s = self.streams.get(stream)
        if s is None:
            s = self.streams[stream] = _Stream()
        s.rx += 1
        s.bytes += size
        recent = s.recent
        recent.append((recv_ns, size))
        if len(recent) > 64:
            # drop what left the rate window from the front (the oldest first): O(1) a message, not
            # a search over the window's ~400 stamps (bench/station.py)
            cutoff = recv_ns - RATE_WINDOW_S * 1e9
            while recent[0][0] < cutoff:
                recent.popleft()

    def _clock(self, series: str) -> StreamClock:
        c = self.clocks.get(series)
        if c is None:
            c = self.clocks[series] = StreamClock(self._clock_config)
        return c

    def _admit(self, series: str, t: float, item):
        """The items of ``series`` its clock accepts now (dropped ones counted and logged); ``None`` after the
        items when the series must start afresh first."""
        clock = self._clock(series)
        a = clock.check(t, item)
        for _it, reason in a.dropped:
            n = self.time_dropped[series] = self.time_dropped.get(series, 0) + 1
            self._log.warning(f"{series}/{reason}", "station: dropped a %s sample: %s (the clock is at %s) "
                              "[%d dropped so far]", series, clock.why(reason),
                              "none yet" if clock.t is None else f"{clock.t:.9g} s", n)
        if a.event == RESTART:
            log.warning("station: the %s series went back %.2f s (%d consistent samples): its source started "
                        "again; the series starts afresh", series, -a.gap_s, len(a.accepted))
        return a

    def on_estimate(self, msg: Estimate, recv_ns: int) -> None:
        a = self._admit(msg.source, msg.t_s, (msg, recv_ns))
        if a.event == RESTART:
            self._source(msg.source).reset(seq_base=a.accepted[0][0].seq - 1)
        for m, r_ns in a.accepted:
            self._add_estimate(m, r_ns)

    def _source(self, name: str) -> _Source:
        src = self.sources.get(name)
        if src is None:
            src = self.sources[name] = _Source(self._spill_dir)
        return src

    def _add_estimate(self, msg: Estimate, recv_ns: int) -> None:
        src = self._source(msg.source)
        if src.n_runs == 0 or msg.seq <= src.last_seq:  # a publisher run starts
            src.runs_seq += src.last_seq
            src.n_runs += 1
        src.last_seq = msg.seq
        if src.last_recv_ns is not None and (recv_ns - src.last_recv_ns) * 1e-9 > GAP_S:
            src.outages.append(((src.last_recv_ns - self.t0_ns) * 1e-9, (recv_ns - src.last_recv_ns) * 1e-9,
                                src.last_t, msg.t_s))
        src.last_recv_ns, src.last_t = recv_ns, msg.t_s
        src.rows.extend(msg.row())
        src.rx.append((recv_ns, (recv_ns - msg.origin_stamp_ns) * 1e-6, (msg.stamp_ns - msg.origin_stamp_ns) * 1e-6,
                       msg.compute_ms))

    def on_truth(self, msg: TruthBatch) -> None:
        poses = msg.poses()
        for j, t in enumerate(poses["t"].tolist()):
            a = self._admit("truth", t, poses[j : j + 1])
            if a.event == RESTART:
                self.truth.reset()
            for row in a.accepted:
                if self.truth.n == 0 or row["t"][0] > self.truth.last()["t"]:
                    self.truth.extend(row)

    def on_alive(self, role: str, name: str, alive: bool, recv_ns: int) -> None:
        self.alive[(role, name)] = alive
        self.link_events.append({"t_wall_s": (recv_ns - self.t0_ns) * 1e-9, "role": role, "name": name,
                                 "alive": alive})

    def on_status(self, msg: Status, recv_ns: int | None = None) -> None:
        self.nodes[f"{msg.role}/{msg.name}"] = {"state": msg.state, "t_s": msg.t_s, **msg.counters}
        if msg.role == "backend" and "rover_imu.state" in msg.counters:
            self._on_rover_imu_state(msg, time.time_ns() if recv_ns is None else recv_ns)

    def _on_rover_imu_state(self, msg: Status, recv_ns: int) -> None:
        from nvbm.messages.feedback import ROVER_IMU_STATES, ROVER_MODEL_CODES

        c = msg.counters

        def name(table, v):
            i = int(v) if v == v else -1
            return table[i] if 0 <= i < len(table) else "?"

        now = {"state": name(ROVER_IMU_STATES, c["rover_imu.state"]),
               "model": name(ROVER_MODEL_CODES, c.get("rover_model", -1)),
               "clock_offset_ms": c.get("clock.offset_ms"), "clock_drift_ppm": c.get("clock.drift_ppm")}
        old = self.rover_imu
        self.rover_imu = {"node": f"{msg.role}/{msg.name}", **now}
        if old is None or (old["state"], old["model"]) != (now["state"], now["model"]):
            self.rover_imu_changes.append({"recv_wall_s": recv_ns * 1e-9, "t_wall_s": (recv_ns - self.t0_ns) * 1e-9,
                                           "node": f"{msg.role}/{msg.name}", "state": now["state"],
                                           "model": now["model"], "t_s": msg.t_s,
                                           "last_rx_wall_s": c.get("rover_imu.last_rx_wall_s")})
            log.log(logging.WARNING if now["state"] == "stale" else logging.INFO,
                    "station: rover IMU %s, rover model %s (%s/%s)", now["state"], now["model"], msg.role, msg.name)

    def on_calibration(self, msg, recv_ns: int) -> None:
        """A calibration message: a new version is one more row of the series."""
        self.calibration_rx += 1
        if self.calibration_rows and msg.version <= self.calibration_rows[-1]["version"]:
            return
        cal = msg.calibration()
        c = cal.camera
        g = cal.gravity_direction_L
        self.calibration_rows.append({
            "recv_s": (recv_ns - self.t0_ns) * 1e-9, "version": int(cal.version),
            "t_s": float(cal.t_s) if np.isfinite(cal.t_s) else None,  # None: the rig file's
            "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy, "time_offset_s": float(cal.time_offset_s),
            "tilt_deg": float(np.degrees(np.arccos(np.clip(-float(g[2]), -1.0, 1.0))))})
        self.calibration_last = cal.to_dict()

    def on_rx_error(self, stream: str, total: int) -> None:
        self.rx_errors[stream] = total

    # ------------------------------------------------------------------ outputs
    def estimates(self, source: str) -> np.ndarray:
        """Every estimate of ``source``'s series (a copy, read back from its file)."""
        src = self.sources.get(source)
        return np.array(src.rows.all()) if src else np.empty(0, ESTIMATE_DTYPE)

    def position_errors(self, est: np.ndarray, gt: np.ndarray | None = None) -> np.ndarray:
        """|p_est - p_truth| (m) at the estimates' times, against ``gt`` (default: the ground truth held in
        memory from a second before the estimates on); NaN outside it."""
        out = np.full(est.shape[0], np.nan)
        if est.shape[0] == 0:
            return out
        if gt is None:
            gt = self.truth.since(float(est["t"].min()) - 1.0)
        if gt.shape[0] < 2:
            return out
        inside = (est["t"] >= gt["t"][0]) & (est["t"] <= gt["t"][-1])
        p_gt = np.stack([np.interp(est["t"][inside], gt["t"], gt[k]) for k in ("px", "py", "pz")], -1)
        p = np.stack([est[k][inside] for k in ("px", "py", "pz")], -1)
        out[inside] = np.linalg.norm(p - p_gt, axis=1)
        return out

    def gaps(self, source: str) -> list[dict]:
        """Silences of an estimate stream longer than ``GAP_S`` (wall seconds since the station started),
        noted as the estimates arrive."""
        src = self.sources.get(source)
        if not src:
            return []
        return [{k: float(g[k]) for k in _GAP_DTYPE.names} for g in src.outages.all()]

    def close(self) -> None:
        """Release the series' files (the arrays :meth:`report` and :meth:`estimates` returned stay valid)."""
        for src in self.sources.values():
            src.close()
        self.truth.close()

    def snapshot(self, now_ns: int | None = None) -> dict:
        now_ns = now_ns or time.time_ns()
        streams = {}
        for name, s in sorted(self.streams.items()):
            rec = [r for r in s.recent if r[0] >= now_ns - RATE_WINDOW_S * 1e9]
            streams[name] = {"rx": s.rx, "rate_hz": len(rec) / RATE_WINDOW_S,
                             "kB_per_s": sum(r[1] for r in rec) / RATE_WINDOW_S / 1e3,
                             "errors": self.rx_errors.get(name, 0)}
        sources = {}
        for name, src in sorted(self.sources.items()):
            last = src.rows.last()
            lat = src.rx.newest(LIVE_ROWS)["latency_ms"]
            tail = src.rows.since(float(last["t"]) - 2.0) if last is not None else src.rows.newest(0)
            err = self.position_errors(tail)
            sources[name] = {
                "n": int(src.rows.n),
                "status": STATUS_NAMES.get(int(last["status"]), "?") if last is not None else "-",
                "latency_p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
                "latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else None,
                "err_rms_2s_mm": float(1e3 * np.sqrt(np.nanmean(err**2))) if np.isfinite(err).any() else None,
                "silent_s": (now_ns - src.last_recv_ns) * 1e-9 if src.last_recv_ns is not None else None,
            }
        return {"uptime_s": (now_ns - self.t0_ns) * 1e-9, "streams": streams, "sources": sources,
                "shed": self.shed(),
                "rover_imu": self.rover_imu,
                "alive": sorted(f"{r}/{n}" for (r, n), a in self.alive.items() if a),
                "gone": sorted(f"{r}/{n}" for (r, n), a in self.alive.items() if not a)}

    def shed(self) -> dict[str, dict]:
        """Per front-end node that reports it (its status heartbeat's ``shed.*`` / ``inbox.*`` counters, see
        :mod:`nvbm.frontend.node`): the overload shed level now and at most, the events, packets and
        windows shed, the inbox's age and depth now and at most."""
        out = {}
        for node, c in sorted(self.nodes.items()):
            if "shed.level" not in c:
                continue
            out[node] = {k: int(c.get(f"shed.{k}", 0)) for k in ("level", "level_max", "events", "packets", "windows")}
            out[node].update({k.replace(".", "_"): float(c.get(k, 0.0)) for k in
                              ("inbox.age_ms", "inbox.age_ms_max", "inbox.depth", "inbox.depth_max")})
            out[node]["time_s"] = {lv: float(c[f"shed.time_s.{lv}"]) for lv in range(4) if f"shed.time_s.{lv}" in c}
        return out

    def report(self, *, t_start_s: float | None = None) -> dict:
        """The final report: streams, estimates received vs published, latencies, links, errors vs truth."""
        rep: dict = {"streams": {}, "estimates": {}, "latency_ms": {}, "links": self.link_events,
                     "nodes": self.nodes, "rx_errors": dict(self.rx_errors), "outages": {}}
        wall = max((time.time_ns() - self.t0_ns) * 1e-9, 1e-9)
        for name, s in sorted(self.streams.items()):
            rep["streams"][name] = {"rx": s.rx, "bytes": s.bytes, "mean_bytes": s.bytes / s.rx if s.rx else 0.0}
        gt = self.truth.all()
        for name, src in sorted(self.sources.items()):
            rows, rx = src.rows.all(), src.rx.all()
            lat = rx["latency_ms"]
            expected = int(src.runs_seq + src.last_seq) - src.seq_base
            clock = self._clock(name)
            rep["estimates"][name] = {"received": int(rows.shape[0]), "expected": expected,
                                      "ratio": rows.shape[0] / expected if expected else None,
                                      "publisher_runs": src.n_runs,
                                      "time_dropped": self.time_dropped.get(name, 0),
                                      "restarts": clock.stats["restarts"],
                                      "status": {v: int((rows["status"] == k).sum()) for k, v in STATUS_NAMES.items()}}
            if lat.size:
                rep["latency_ms"][name] = {"n": int(lat.size), "p50": float(np.percentile(lat, 50)),
                                           "p99": float(np.percentile(lat, 99)), "max": float(lat.max()),
                                           "to_publish_p50": float(np.percentile(rx["to_publish_ms"], 50)),
                                           "to_publish_p99": float(np.percentile(rx["to_publish_ms"], 99)),
                                           "compute_p50": float(np.percentile(rx["compute_ms"], 50)),
                                           "compute_p99": float(np.percentile(rx["compute_ms"], 99))}
                # the last hop: the estimator's publish -> here (rover -> ground link and this node)
                transit = lat - rx["to_publish_ms"]
                rep["latency_ms"][name].update(transit_p50=float(np.percentile(transit, 50)),
                                               transit_p99=float(np.percentile(transit, 99)),
                                               transit_max=float(transit.max()))
            rep["outages"][name] = self.gaps(name)
            if gt.shape[0] >= 2 and rows.shape[0]:
                from nvbm.evaluation.metrics import pose_metrics

                rep[f"{name}_metrics"] = pose_metrics(gt, estimates_to_poses(rows), t_start_s=t_start_s)
        rep["shed"] = self.shed()
        rep["time_dropped"] = {k: self.time_dropped.get(k, 0) for k in sorted(self.clocks)}
        rep["clock"] = {k: c.counters("") for k, c in sorted(self.clocks.items())}
        rep["wall_s"] = wall
        spans = [(v.first()["t"], v.last()["t"]) for v in [self.truth] + [s.rows for s in self.sources.values()] if v.n]
        rep["duration_s"] = float(max(b for _a, b in spans) - min(a for a, _b in spans)) if spans else 0.0
        rep["estimators"] = sorted(self.sources)
        if self.rover_imu is not None:
            rep["rover_imu"] = {**self.rover_imu, "changes": self.rover_imu_changes}
        if self.calibration_rx:
            rep["calibration"] = {"received": self.calibration_rx, "series": self.calibration_rows,
                                  "last": self.calibration_last}
        return rep


def _f(v, fmt: str, dash: str = "-") -> str:
    return dash if v is None else format(v, fmt)


def render(snap: dict) -> str:
    """A text block of a :meth:`StationState.snapshot`."""
    lines = [f"nvbm station  up {snap['uptime_s']:6.1f} s   alive: {', '.join(snap['alive']) or '-'}"
             + (f"   GONE: {', '.join(snap['gone'])}" if snap["gone"] else "")]
    lines.append(f"{'stream':10s} {'rx':>8s} {'Hz':>7s} {'kB/s':>7s} {'bad':>5s}")
    for name, s in snap["streams"].items():
        lines.append(f"{name:10s} {s['rx']:8d} {s['rate_hz']:7.1f} {s['kB_per_s']:7.1f} {s['errors']:5d}")
    lines.append(f"{'estimator':10s} {'n':>7s} {'status':>8s} {'lat p50':>8s} {'p99 ms':>7s} {'err 2s mm':>10s}")
    for name, s in snap["sources"].items():
        silent = s["silent_s"] is not None and s["silent_s"] > GAP_S
        lines.append(f"{name:10s} {s['n']:7d} {('SILENT' if silent else s['status']):>8s} "
                     f"{_f(s['latency_p50_ms'], '8.2f'):>8s} {_f(s['latency_p99_ms'], '7.2f'):>7s} "
                     f"{_f(s['err_rms_2s_mm'], '10.2f'):>10s}")
    for node, s in snap.get("shed", {}).items():
        if s["level_max"] or s["packets"] or s["windows"]:  # a node that never shed keeps the view as it was
            lines.append(f"shed {node}: level {s['level']} (max {s['level_max']})  events {s['events']}  "
                         f"packets {s['packets']}  windows {s['windows']}  inbox {s['inbox_age_ms']:.0f} ms "
                         f"(max {s['inbox_age_ms_max']:.0f}) {s['inbox_depth']:.0f} queued")
    r = snap.get("rover_imu")
    if r is not None:
        off = r.get("clock_offset_ms")
        lines.append(f"rover IMU {('STALE' if r['state'] == 'stale' else r['state']):>6s}   rover model {r['model']}"
                     + ("" if off is None or off != off else f"   clock offset {off:+.2f} ms"))
    return "\n".join(lines)
