"""The front-end node (UAV): events + IMU from the local sensor source in, NVBMs, tracks and IMU out.

Two sessions: the *local* one (same host: the player or a driver publishes ``events`` and
``imu`` there) and the *link* one (to the rover: ``imu``, ``nvbm``, ``tracks`` out, the back end's
``estimate/tdkf`` in). Raw events are only ever subscribed on the local session.

Per IMU sample, in this order: ``imu`` (the sample relayed as soon as it is taken up, before the
front end works on it, so that the back end's prediction runs meanwhile), ``tracks`` (every live
LTKF track at that sample, possibly none), then the ``nvbm`` windows it closed -- the back end
answers the tracks first and the smoother's keyframe comes after. The ``stamp_ns`` of the tracks
and NVBMs is taken when the sample is processed: the origin of the end-to-end latencies. The back
end's latest estimate is handed to the LTKF before each sample; the :class:`FrontEnd` itself
falls back to the gyro-only prediction when it is older than ``LtkfConfig.stale_s`` (start-up,
back-end restart, link loss), and the estimate is forgotten when the back end's liveliness token
goes away. Before it announces itself the node runs a throwaway front end over synthetic input
(:meth:`FrontendNode.warm_up`), so that the first live window does not stall on loading the
compiled kernels.

Sync: offline, the estimate of sample j is in the LTKF before sample j+1. Live, the node waits
up to ``sync_s`` (10 ms) for it before processing j+1, while the back end answers at all; so
live and offline give the same numbers when the loop keeps up, and a slow or dead back end costs
at most ``sync_s`` per sample (``sync_timeouts`` counts them). A sample that already waited
``sync_max_lag_s`` (50 ms) in the queue is processed without waiting (``sync_behind`` counts them):
behind real time, each wait for an answer would add to the lag, and the lock-step of sample,
answer, sample, ... could never catch up (tests/distributed/test_faults_local.py, the back-end
restart).

Input boundary: events and IMU samples from the sensor source share one
:class:`~nvbm.messages.streamclock.StreamClock` (camera clock) before the front end sees them: a
sample far from the clock is dropped, counted (``time_dropped.<stream>``, reasons ``clock.*``) and
logged at most once a second; it is not relayed to the back end either. A run of consistent
samples more than a second behind is the source starting again (a recording replayed): logged
once, and a fresh :class:`FrontEnd` (LTKF, windows) takes over. The back end's estimates answer this
node's own samples: one more than a second from the clock is dropped (``time_dropped.tdkf``).
Payloads over the rig's limits (an IMU batch of more than 1 s) are rejected by the codec.

Overload (live only; offline, ``nvbm run`` processes everything): the node watches its inbox -- the
age of the oldest queued message (from its ``stamp_ns``, the sensor source's publish time on this
host, else its arrival) and the queue depth -- and when events come faster than the front end takes
them it sheds what matters least first (:class:`ShedController`): level 1, no periodic full-frame
passes (only the events in the landmarks' regions of interest are processed,
``FrontEnd.set_shed_level(1)``); level 2, also every other window
(``set_shed_level(2)``); level 3, whole event packets older than ``ShedConfig.behind_s`` are
dropped before they are processed -- all but the newest at once, down to ``clear_s``
(:meth:`ShedController.to_drop`: a contiguous stretch of events keeps the LEDs' periods
measurable, every other packet would not). A level goes up after the inbox has been behind
(older than ``behind_s``) for ``up_s``, and down after it has been caught up (younger than
``clear_s``) for ``down_s``: the hysteresis that keeps it from flapping. At any level a packet
older than ``max_age_s`` is dropped the same way (a burst the levels have not caught up with
yet), and at level 3 an IMU sample never waits more than ``behind_s`` for its event packets:
they are dropped, so that the IMU, the tracks and the back end's estimates keep flowing at their
rate whatever the events do. Without ``set_shed_level`` (a front end without region-of-interest
gating) levels 1 and 2 do nothing and are skipped. Every shed is counted (``shed.events``,
``shed.packets``, the front end's ``shed.windows``; the seconds at each level) in
:meth:`FrontendNode.counters` and so in the status heartbeat the station shows
(``ShedConfig(enabled=False)``: the inbox is measured, nothing is shed). A dropped packet costs
nothing more than its decoding, which runs in Zenoh's thread and needs the GIL -- which the
front end's compiled kernels hold while they run: the slower the front end, the later the
decoding too, which the inbox's age (from the publish time) includes.

Calibration: the back end's current calibration (``nvbm/<rover>/calibration``, when it runs
online) is taken in Zenoh's thread and handed to the :class:`FrontEnd` before the next IMU sample
(:meth:`FrontEnd.set_calibration`: the LTKF's camera, extrinsic and map switch at a new version;
an older or repeated version is ignored, a restarted front end starts from the newest one). The
tracks and NVBMs say which version they were made with (``calibration_version``; 0: the rig file).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from nvbm.messages.events import make_events, make_imu
from nvbm.messages.feedback import BackendFeedback
from nvbm.messages.keys import Keys
from nvbm.messages.ratelimit import RateLimitedLog
from nvbm.messages.rig import Rig
from nvbm.messages.streamclock import RESTART, ClockConfig, StreamClock
from nvbm.messages.transport import HopLog, NodeIO, Received, drain
from nvbm.messages.wire import (CalibrationMsg, ClockSync, Estimate, EventPacket, ImuBatch, WireLimits, imu_batch,
                                nvbm_batch, track_set)

from .gyro import extrapolate_rate
from .pipeline import FrontEnd, FrontEndConfig
from .shedding import SHED_LEVELS, ShedConfig, ShedController

log = logging.getLogger(__name__)
_WHAT = {"events": "an event packet", "imu": "an IMU sample", "tdkf": "a TDKF estimate"}
_ROVER_RATE_HISTORY = 16  # estimates kept for the rover-rate line (80 ms at 200 Hz; extrapolate_rate fits 40 ms)


def feedback_from_estimate(est: Estimate) -> BackendFeedback | None:
    """The LTKF's :class:`BackendFeedback` from a back-end estimate (``None`` if it is not usable)."""
    if not est.feedback:
        return None
    R_LB = est.R_LB()
    bias = None if est.gyro_bias_B is None else np.asarray(est.gyro_bias_B, dtype=np.float64)
    return BackendFeedback(est.t_s, R_LB, np.asarray(est.p_LB, dtype=np.float64),
                           np.asarray(est.v_L, dtype=np.float64), bias,
                           None if est.rover_w_L is None else np.asarray(est.rover_w_L, dtype=np.float64))


def warm_up_data(rig: Rig, duration_s: float = 0.15, blob_px: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Synthetic input that runs every stage of the front end once: each landmark's LED as a
    ``blob_px`` x ``blob_px`` pixel blob on a grid over the image, toggling at its frequency for
    ``duration_s`` s (``EVENT_DTYPE``, camera clock), and IMU samples at rest at 200 Hz (``IMU_DTYPE``,
    IMU clock). Used by :meth:`FrontendNode.warm_up`; not a model of a real scene. 0.15 s reaches past the
    region-of-interest gating's first periodic full-frame window (its replay of the dropped events has a
    kernel of its own) and its entry hold, so that every landmark gives NVBMs through the gated path too.
    """
    cam = rig.camera
    n = len(rig.landmarks)
    cols = int(np.ceil(np.sqrt(n)))
    k = np.arange(n)
    cx = cam.width * (k % cols + 1) / (cols + 1)
    cy = cam.height * (k // cols + 1) / (cols + 1)
    half = 0.5 / np.array([lm.frequency_hz for lm in rig.landmarks])
    n_edges = np.floor(duration_s / half).astype(np.int64)
    lm = np.repeat(k, n_edges)  # one row per (landmark, edge)
    edge = np.arange(lm.size) - np.repeat(np.cumsum(n_edges) - n_edges, n_edges)
    d = np.arange(blob_px) - blob_px // 2
    dx, dy = (a.ravel() for a in np.meshgrid(d, d))
    t = ((edge + 1) * half[lm])[:, None] + np.linspace(0.0, 2e-5, dx.size)[None, :]  # (edges, pixels)
    x = np.round(cx[lm])[:, None] + dx[None, :]
    y = np.round(cy[lm])[:, None] + dy[None, :]
    p = np.broadcast_to((edge % 2)[:, None], t.shape)
    order = np.argsort(t.ravel(), kind="stable")
    ev = make_events(t.ravel()[order], x.ravel()[order], y.ravel()[order], p.ravel()[order])
    t_imu = np.arange(0.005, duration_s + 1e-9, 0.005) - rig.camera_imu.time_offset_s
    imu = make_imu(t_imu, np.tile([0.0, 0.0, 9.81], (t_imu.size, 1)), np.zeros((t_imu.size, 3)))
    return ev, imu


def warm_up(rig: Rig, config: FrontEndConfig | None = None) -> int:
    """Run a throwaway :class:`FrontEnd` over :func:`warm_up_data` and its gyro model on a vibrating
    rate: every compiled (numba) kernel of the front end is loaded -- or, on a first run or after
    the sources changed, compiled into numba's cache (about a minute on 2 cores; ``nvbm compile``
    does it at install) -- now rather than as a stall on the first live window or the first
    vibration. Returns the NVBMs the warm-up produced."""
    ev, imu = warm_up_data(rig)
    fe = FrontEnd(rig, config)
    t_cam = imu["t"] + rig.camera_imu.time_offset_s
    cut = np.searchsorted(ev["t"], t_cam, side="right")
    n, k = 0, 0
    for j in range(imu.shape[0]):
        fe.process_events(ev[k : cut[j]])
        n += fe.process_imu(imu[j : j + 1]).nvbms.shape[0]
        k = cut[j]
    # the gyro's spectral model (frontend.pipeline._SplineGyroIntegral) fits only a vibrating
    # rate, which the still warm-up IMU is not: build and evaluate it once on one (one and many
    # query times)
    t_w = np.arange(24) * 0.005
    w_w = 0.3 * np.sin(2 * np.pi * np.array([37.0, 41.0, 53.0]) * t_w[:, None] + np.array([0.0, 1.0, 2.0]))
    theta = fe._gyro_integral(t_w, w_w)
    theta(t_w[-1:] + 0.002)
    theta(np.linspace(t_w[-4], t_w[-1] + 0.01, 40))
    # the clustering's blob split and refinement call the largest-blob kernel directly, on paths the
    # synthetic input does not take (a cold first window stalled ~8 s compiling it)
    from .centroids import largest_blob

    largest_blob(np.array([0, 1, 9]), np.array([0, 0, 9]))
    return n


@dataclass
class FrontendStats:
    events: int = 0
    imu: int = 0
    nvbm_windows: int = 0
    tracks: int = 0
    feedback_rx: int = 0
    gyro_only_imu: int = 0
    process_ms_max: float = 0.0
    sync_timeouts: int = 0  # samples processed without the back end's answer to the previous one
    sync_behind: int = 0  # samples processed without waiting for that answer: the loop was behind
    unordered: int = 0  # messages processed without their predecessor (lost or later than hold)
    errors: int = 0
    calibration_rx: int = 0  # calibration messages taken in (any version)
    calibration_changes: int = 0  # ... that switched the front end to a newer version
    time_dropped: dict = field(default_factory=lambda: {"events": 0, "imu": 0, "tdkf": 0})  # far from the clock
    shed_packets: int = 0  # event packets dropped before processing (overload)
    shed_events: int = 0  # ... the events in them
    inbox_age_ms: float = 0.0  # the inbox's oldest message (now minus its publish time), at the last look
    inbox_age_ms_max: float = 0.0
    inbox_depth: int = 0  # messages queued (taken from Zenoh, not processed yet), at the last look
    inbox_depth_max: int = 0


class FrontendNode:
    """The node's state: one :class:`FrontEnd` fed from ``local`` and published on ``link``."""

    def __init__(self, rig: Rig, keys: Keys, local: NodeIO, link: NodeIO, config: FrontEndConfig | None = None,
                 sync_s: float = 0.01, sync_max_lag_s: float = 0.05, clock: ClockConfig = ClockConfig(),
                 shed: ShedConfig = ShedConfig()):
        self.config = config
        self.rig = rig  # the rig file (a restarted front end starts from it, then the newest calibration)
        self.fe = FrontEnd(rig, config)
        self.shed = ShedController(shed, soft=self._fe_sheds())
        self._fe_level = 0  # the level the front end was last told (set_shed_level)
        self._fe_shed_base: dict[str, int] = {}  # the front ends' shed counters before a restart
        self.clock = StreamClock(clock)  # the sensor's data clock (camera clock): events and IMU
        self._log = RateLimitedLog(log)
        self._done = {"events": 0, "imu": 0}  # the last seq processed per stream (run()'s order)
        self.keys = keys
        self.local, self.link = local, link
        self.stats = FrontendStats()
        self.source = None  # a live source's supervisor (``--source``): its counters join the status
        self._feedback: BackendFeedback | None = None
        self._fb_lock = threading.Lock()
        self._fb_cond = threading.Condition(self._fb_lock)
        self._answered_t = -float("inf")  # newest sample time the back end answered (camera clock)
        self._answered_wall = -float("inf")
        self._last_t = None
        self.sync_s = sync_s
        self.sync_max_lag_ns = int(sync_max_lag_s * 1e9)
        self._seq = {"imu": 0, "tracks": 0, "nvbm": 0}
        # per IMU sample: the sensor's stamp, arrival here, taken up, tracks published (bench/latency.py)
        self.hops = HopLog(("sensor", "recv", "picked", "tracks"),
                           {"sensor_to_uav": ("sensor", "recv"), "queue": ("recv", "picked"),
                            "front_end": ("picked", "tracks"), "sensor_to_tracks": ("sensor", "tracks")})
        # DROP on the vehicle link: during an outage a blocked put would stall the front end, and
        # old samples are worth nothing to a real-time estimator (a full queue waits
        # DROP_WAIT_US first, so a lossy TCP link's retransmissions do not drop data)
        self.put_imu = link.publisher("imu", keys.imu, drop=True, priority="interactive_high")
        self.put_tracks = link.publisher("tracks", keys.tracks, drop=True, priority="interactive_high")
        self.put_nvbm = link.publisher("nvbm", keys.nvbm, drop=True, priority="data_high")
        limits = WireLimits.for_rig(rig)
        local.subscribe("events", keys.events, EventPacket, limits=limits)
        local.subscribe("imu", keys.imu, ImuBatch, limits=limits)
        link.subscribe("tdkf", keys.estimate("tdkf"), Estimate, callback=self._on_estimate, limits=limits)
        link.subscribe("calibration", keys.calibration, CalibrationMsg, callback=self._on_calibration, limits=limits)
        # the back end's clock-sync requests, answered at once (messages/clocksync.py)
        self.put_pong = link.publisher("clock_pong", keys.clock_pong, drop=True, priority="interactive_high")
        link.subscribe("clock_ping", keys.clock_ping, ClockSync, callback=self._on_ping, limits=limits)
        self._pong_seq = 0
        # (t_s, R_LB, w_L) of the recent estimates with the rover's rate, newest last: the LTKF's relative
        # gyro (the newest's R_LB, the rate extrapolated through them to each sample)
        self._rover_rates: deque = deque(maxlen=_ROVER_RATE_HISTORY)
        self.relative_gyro_imu = 0  # samples the LTKF took with B's rate relative to the moving L
        self._calibration = None  # the newest calibration received (applied by the loop before the next sample)
        link.watch_alive(self._on_alive)

    def warm_up(self) -> int:
        """:func:`warm_up` on this node's rig and configuration (its own front end is untouched).
        Call it before announcing the node."""
        return warm_up(self.fe.rig, self.config)

    def _on_estimate(self, r: Received) -> None:
        if not self.clock.near(r.msg.t_s):  # it answers none of this node's recent samples
            self._dropped("tdkf", r.msg.t_s, "ahead" if self.clock.t is not None and r.msg.t_s > self.clock.t
                          else "behind" if self.clock.t is not None else "unsettled")
            return
        fb = feedback_from_estimate(r.msg)
        w = r.msg.rover_w_L
        rate = None if w is None else (r.msg.t_s, r.msg.R_LB(), np.asarray(w, dtype=np.float64))
        with self._fb_cond:
            self._feedback = fb
            h = self._rover_rates
            if rate is None or (h and rate[0] < h[-1][0]):
                h.clear()  # no rate, or the clock went back: start the history again
            elif h and rate[0] == h[-1][0]:
                h.pop()  # a second answer for the same sample replaces the first
            if rate is not None:
                h.append(rate)
            self._answered_t = max(self._answered_t, r.msg.t_s)
            self._answered_wall = time.monotonic()
            self._fb_cond.notify_all()
        self.stats.feedback_rx += 1

    def _on_ping(self, r: Received) -> None:
        """A clock-sync request (Zenoh's thread): answered with its arrival and the answer's time."""
        t2 = time.time_ns()
        self._pong_seq += 1
        self.put_pong(ClockSync(self._pong_seq, t2, r.msg.t1_ns, t2, time.time_ns()))

    def _relative_gyro(self, s: np.ndarray, t_cam: float) -> np.ndarray:
        """The sample with B's rate relative to the moving L, ``w_B - R_LB^T w_L`` (the offline runner's
        ``BackEnd.relative_gyro``), from the newest estimate that carries the rover's rate and is no older
        than the LTKF's ``stale_s``; the sample itself otherwise (a static rover). The rover's rate is
        the line through the recent estimates' rates carried to the sample's time
        (:func:`~nvbm.frontend.gyro.extrapolate_rate`: the estimate is a sample or more old, and the
        rover's rate changes at up to ~1 rad/s^2); ``R_LB`` is the newest estimate's (the relative
        rotation over that age moves ``R_LB^T w_L`` by well under the rate's own change)."""
        with self._fb_lock:
            hist = list(self._rover_rates)
        if not hist or abs(t_cam - hist[-1][0]) > self.fe.config.ltkf.stale_s:
            return s
        R_LB = hist[-1][1]
        w_L = extrapolate_rate(np.array([h[0] for h in hist]), np.array([h[2] for h in hist]), t_cam)
        self.relative_gyro_imu += 1
        out = s.copy()
        w = np.array([out["gx"][0], out["gy"][0], out["gz"][0]]) - R_LB.T @ w_L
        out["gx"], out["gy"], out["gz"] = w
        return out

    def _on_calibration(self, r: Received) -> None:
        """A calibration message (Zenoh's thread): kept if newer than the one kept."""
        self.stats.calibration_rx += 1
        with self._fb_lock:
            if self._calibration is not None and r.msg.version <= self._calibration.version:
                return
        cal = r.msg.calibration()
        with self._fb_lock:
            if self._calibration is None or cal.version > self._calibration.version:
                self._calibration = cal

    def _take_calibration(self) -> None:
        with self._fb_lock:
            cal = self._calibration
        if cal is not None and self.fe.set_calibration(cal):
            self.stats.calibration_changes += 1
            log.info("frontend: calibration version %d (fx %.2f, fy %.2f, cx %.2f, cy %.2f)", cal.version,
                     cal.camera.fx, cal.camera.fy, cal.camera.cx, cal.camera.cy)

    def _wait_answer(self, t_prev: float, sync_s: float) -> None:
        """Wait (at most ``sync_s``) for the back end's answer to the sample at ``t_prev``, as the offline
        runner has it before the next sample -- only while the back end answers at all (not at start-up,
        during an outage or a restart: then the LTKF runs on what it has)."""
        if sync_s <= 0:
            return
        with self._fb_cond:
            if time.monotonic() - self._answered_wall > 0.5:
                return
            t_end = time.monotonic() + sync_s
            while self._answered_t < t_prev - 1e-6:
                left = t_end - time.monotonic()
                if left <= 0:
                    self.stats.sync_timeouts += 1
                    return
                self._fb_cond.wait(left)

    def _on_alive(self, role: str, name: str, alive: bool) -> None:
        if role == "backend" and not alive:
            log.info("frontend: back end %s went away; LTKF on the gyro alone", name)
            with self._fb_lock:
                self._feedback = None

    def _next(self, stream: str) -> int:
        self._seq[stream] += 1
        return self._seq[stream]

    def handle(self, r: Received) -> None:
        """One message from the sensor source: each sample through the clock, then into the front end."""
        t0 = time.perf_counter()
        if r.stream == "events":
            ev = r.msg.events()
            if ev.shape[0]:
                t = float(ev["t"][-1])
                self._admit(t, ("events", t, r, ev))
        elif r.stream == "imu":
            samples = r.msg.samples()
            ts = (samples["t"] + self.fe.rig.camera_imu.time_offset_s).tolist()
            for j, t in enumerate(ts):
                self._admit(t, ("imu", t, r, samples[j : j + 1]))
        self.stats.process_ms_max = max(self.stats.process_ms_max, (time.perf_counter() - t0) * 1e3)

    def _admit(self, t: float, item: tuple) -> None:
        a = self.clock.check(t, item)
        for (stream, t_item, _r, _data), reason in a.dropped:
            self._dropped(stream, t_item, reason)
        if a.event == RESTART:
            self._restart(a.gap_s, a.accepted)
        for stream, _t, r, data in a.accepted:
            if stream == "events":
                self._events(data)
            else:
                self._imu_sample(r, data)

    def _dropped(self, stream: str, t: float, reason: str) -> None:
        n = self.stats.time_dropped[stream] = self.stats.time_dropped[stream] + 1
        self._log.warning(f"{stream}/{reason}", "frontend: dropped %s at t = %.9g s: %s (the clock is at %s) "
                          "[%d dropped on %s so far]", _WHAT[stream], t, self.clock.why(reason),
                          "none yet" if self.clock.t is None else f"{self.clock.t:.9g} s", n, stream)

    def _restart(self, gap_s: float, run: tuple) -> None:
        """The sensor's clock went back: its source started again. A fresh front end; the back end's
        answers and the player's order start again too."""
        log.warning("frontend: the sensor's data clock went back %.2f s (%d consistent samples): its source "
                    "started again; the front end (LTKF, windows) starts afresh", -gap_s, len(run))
        self._fe_shed_base = self._fe_shed_counters()
        self.fe = FrontEnd(self.rig, self.config)
        self._fe_level = 0
        self._apply_shed_level()
        self._last_t = None
        with self._fb_cond:
            self._feedback = None
            self._rover_rates.clear()
            self._answered_t = -float("inf")
        self._done = {s: max((r.msg.seq for st, _t, r, _d in run if st == s), default=0) for s in ("events", "imu")}

    def _events(self, ev: np.ndarray) -> None:
        self.stats.events += int(ev.shape[0])
        out = self.fe.process_events(ev)
        self._publish_nvbms(out.nvbms)

    def _imu_sample(self, r: Received, s: np.ndarray) -> None:
        """One IMU sample: relayed, then the LTKF with the back end's latest answer, then tracks and NVBMs out."""
        offset = self.fe.rig.camera_imu.time_offset_s
        picked = time.time_ns()
        self.put_imu(imu_batch(s, self._next("imu"), picked))  # first: the back end predicts meanwhile
        if self._last_t is not None:
            if picked - r.recv_ns <= self.sync_max_lag_ns:
                self._wait_answer(self._last_t, self.sync_s)
            else:  # behind real time: no wait for the answer (see the module docstring)
                self.stats.sync_behind += 1
        with self._fb_lock:
            fb = self._feedback
        self._take_calibration()
        self.fe.set_estimate(fb)
        self._last_t = float(s["t"][0]) + offset
        out = self.fe.process_imu(self._relative_gyro(s, self._last_t))
        stamp = time.time_ns()
        self.stats.imu += 1
        if self.fe.ltkf.mode != "full":
            self.stats.gyro_only_imu += 1
        self.put_tracks(track_set(out.tracks, float(s["t"][0]) + offset, self._next("tracks"), stamp,
                                  window_closed=bool(out.nvbms.shape[0]),
                                  calibration_version=self.fe.calibration_version))
        self.stats.tracks += 1
        self.hops.add("imu", r.msg.stamp_ns, r.recv_ns, picked, stamp)
        self._publish_nvbms(out.nvbms, stamp)

    def _publish_nvbms(self, nv: np.ndarray, stamp: int | None = None) -> None:
        if nv.shape[0] == 0:
            return
        stamp = stamp or time.time_ns()
        for t in np.unique(nv["t"]):
            self.put_nvbm(nvbm_batch(nv[nv["t"] == t], self._next("nvbm"), stamp, self.fe.calibration_version))
            self.stats.nvbm_windows += 1

    def counters(self) -> dict[str, float]:
        s = self.stats
        return {"events": s.events, "imu": s.imu, "nvbm_windows": s.nvbm_windows, "tracks": s.tracks,
                "feedback_rx": s.feedback_rx, "gyro_only_imu": s.gyro_only_imu, "process_ms_max": s.process_ms_max,
                "unordered": s.unordered, "sync_timeouts": s.sync_timeouts, "sync_behind": s.sync_behind,
                "errors": s.errors, "ltkf_full": float(self.fe.ltkf.mode == "full"),
                "calibration_rx": s.calibration_rx, "calibration_changes": s.calibration_changes,
                "calibration_version": float(self.fe.calibration_version), "relative_gyro_imu": self.relative_gyro_imu,
                **{f"time_dropped.{k}": v for k, v in s.time_dropped.items()}, **self.clock.counters(),
                **self.shed_counters(), **(self.source.counters() if self.source is not None else {})}

    def shed_counters(self) -> dict[str, float]:
        """The overload counters (module docstring): the level now and at most, what was shed, the inbox."""
        s, c = self.stats, self.shed
        out = {"shed.level": c.level, "shed.level_max": c.level_max, "shed.level_changes": c.changes,
               "shed.packets": s.shed_packets, "shed.events": s.shed_events,
               "inbox.age_ms": s.inbox_age_ms, "inbox.age_ms_max": s.inbox_age_ms_max,
               "inbox.depth": s.inbox_depth, "inbox.depth_max": s.inbox_depth_max,
               **{f"shed.time_s.{k}": round(t, 3) for k, t in enumerate(c.time_at)}}
        out.update({f"shed.{k}": v for k, v in self._fe_shed_counters().items()})
        return out

    def _fe_sheds(self) -> bool:
        return callable(getattr(self.fe, "set_shed_level", None))

    def _fe_shed_counters(self) -> dict[str, int]:
        """The front end's region-of-interest counters (``status["roi"]``), plus those of the front ends
        before a restart: ``windows`` (shed whole), ``roi_events_in`` / ``roi_events_kept``."""
        st = getattr(self.fe, "status", None)
        st = st() if callable(st) else st
        roi = st.get("roi") if isinstance(st, dict) else None
        now = {}
        if isinstance(roi, dict):
            now = {"windows": int(roi.get("shed_windows", 0)), "roi_events_in": int(roi.get("events_in", 0)),
                   "roi_events_kept": int(roi.get("events_kept", 0))}
        base = self._fe_shed_base
        return {k: base.get(k, 0) + now.get(k, 0) for k in set(base) | set(now)}

    def _apply_shed_level(self) -> None:
        """Tell the front end the shed level (capped at its 2) when it changed."""
        want = min(self.shed.level, 2)
        if want != self._fe_level and self._fe_sheds():
            self.fe.set_shed_level(want)
            self._fe_level = want

    def run(self, stop: threading.Event, hold_s: float = 0.05) -> None:
        """Process the local inbox until ``stop`` is set; heartbeats once a second.

        Zenoh does not keep the order across the ``events`` and ``imu`` keys: each message names
        the last one of the other stream that preceded it (``events_seq`` / ``imu_seq``) and waits
        for it (at most ``hold_s``), so that the :class:`FrontEnd` sees the player's order.
        """
        last_hb = 0.0
        t_data = 0.0
        q: dict[str, deque[Received]] = {"events": deque(), "imu": deque()}
        after = {"events": "imu", "imu": "events"}  # which stream's seq a message waits for
        while not stop.is_set():
            for r in drain(self.local.inbox, 0.005 if (q["events"] or q["imu"]) else 0.05):
                if r.stream in q:
                    q[r.stream].append(r)
            now_ns = time.time_ns()
            self._watch_inbox(q, now_ns)
            while not stop.is_set():
                r = self._next_in_order(q, self._done, after, now_ns, hold_s)
                if r is None:
                    break
                # the last seq, not the largest: one stray message with a huge seq must not let every later
                # one skip its wait for its predecessor (a restart of the source resets _done too)
                self._done[r.stream] = r.msg.seq
                self._safely(r)
                if r.stream == "imu" and r.msg.t:
                    t_data = r.msg.t[-1]
                now_ns = time.time_ns()
                self._watch_inbox(q, now_ns)
            now = time.monotonic()
            if now - last_hb >= 1.0:
                last_hb = now
                self.link.heartbeat("running", t_data, self.counters())

    @staticmethod
    def _born_ns(r: Received) -> int:
        """A message's publish time on this host (its ``stamp_ns``) when plausible, else its arrival."""
        st = r.msg.stamp_ns
        return st if 0 <= r.recv_ns - st < 10_000_000_000 else r.recv_ns

    def _watch_inbox(self, q: dict[str, deque], now_ns: int) -> None:
        """Measure the inbox (age of its oldest message, depth), update the shed level and shed: event
        packets the level drops, and -- at level 3 -- those an IMU sample has waited for too long."""
        heads = [q[s][0] for s in ("events", "imu") if q[s]]
        if not heads:
            with self.local.inbox.mutex:
                if self.local.inbox.queue:
                    heads = [self.local.inbox.queue[0]]
        s, c = self.stats, self.shed
        age_s = max(0.0, (now_ns - min(self._born_ns(r) for r in heads)) * 1e-9) if heads else 0.0
        s.inbox_age_ms = age_s * 1e3
        s.inbox_age_ms_max = max(s.inbox_age_ms_max, s.inbox_age_ms)
        s.inbox_depth = len(q["events"]) + len(q["imu"]) + self.local.inbox.qsize()
        s.inbox_depth_max = max(s.inbox_depth_max, s.inbox_depth)
        level = c.level
        c.update(now_ns * 1e-9, age_s)
        if c.level != level:
            log.info("frontend: inbox %.0f ms behind, %d queued: shed level %d -> %d (%s)", s.inbox_age_ms,
                     s.inbox_depth, level, c.level, SHED_LEVELS[c.level])
            self._apply_shed_level()
        ev = q["events"]
        if len(ev) > 1 and c.drop((now_ns - self._born_ns(ev[0])) * 1e-9):
            for _ in range(c.to_drop([(now_ns - self._born_ns(r)) * 1e-9 for r in ev])):
                self._shed_packet(ev.popleft())
        if q["imu"]:
            r = q["imu"][0]
            if not c.imu_waits((now_ns - self._born_ns(r)) * 1e-9):
                while ev and ev[0].msg.seq <= r.msg.events_seq:
                    self._shed_packet(ev.popleft())

    def _shed_packet(self, r: Received) -> None:
        """Drop an event packet unprocessed (counted); what waits for it goes on."""
        self._done["events"] = r.msg.seq
        self.stats.shed_packets += 1
        self.stats.shed_events += int(r.msg.n)

    def _next_in_order(self, q, done, after, now_ns: int, hold_s: float) -> Received | None:
        """The next message whose predecessor is processed; else the oldest one past ``hold_s``."""
        for stream in ("imu", "events"):
            if q[stream]:
                r = q[stream][0]
                need = r.msg.events_seq if stream == "imu" else r.msg.imu_seq
                if need <= done[after[stream]]:
                    return q[stream].popleft()
        heads = [q[s][0] for s in ("imu", "events") if q[s]]
        if heads:
            r = min(heads, key=lambda x: x.recv_ns)
            if now_ns - r.recv_ns > hold_s * 1e9:
                self.stats.unordered += 1  # what it waits for is lost or very late
                return q[r.stream].popleft()
        return None

    def _safely(self, r: Received) -> None:
        try:
            self.handle(r)
        except Exception:  # a bad sample must not end the node; it is logged and skipped
            self.stats.errors += 1
            self._log.exception(f"error/{r.stream}", "frontend: failed on a %s message [%d errors so far]", r.stream,
                                self.stats.errors)
