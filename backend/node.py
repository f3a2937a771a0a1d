"""The back-end node (rover): IMU, tracks and NVBMs from the UAV in; filter and smoother estimates out.

The session is the hub (a router, DESIGN.md). The filter (IMU, tracks -> :class:`BackEnd`, the
TDKF, one estimate per IMU sample, 200 Hz) steps in Zenoh's callback threads as each message
arrives (under one lock), so an estimate leaves as soon as its inputs are in; the smoother (IMU,
NVBMs -> :class:`FixedLagSmoother`, one keyframe estimate per NVBM window) is fed from the
inbox by the node's loop, which also publishes the prediction of a sample whose tracks never
came (after ``hold_s``). A smoother update (1-7 ms, more on a loaded machine) holds the GIL
(GTSAM keeps it), so where the filter's latency matters run the two estimators as two processes
(``--estimators tdkf`` on the hub, ``--estimators smoother`` as a client), as ``nvbm up`` does.
Every estimate's path is stamped (:attr:`BackendNode.hops`, the per-hop figures of
``bench/latency.py``). A smoother that falls behind drops NVBM windows older than
``max_backlog_s`` behind the newest one (``smoother_dropped``) instead of lagging further.

Order: Zenoh keeps the order of one key only, so the filter pairs samples and tracks by time:
sample j waits (``hold_s`` from its arrival, not from its turn: a backlog never waits once per
sample) for its tracks before sample j+1 is predicted, and not at all once later tracks are in
(one key keeps its order: its own are lost); an NVBM waits for the IMU sample that closed its
window.

Input boundary: IMU samples, tracks and NVBMs all carry the UAV's data clock and pass through one
:class:`~nvbm.messages.streamclock.StreamClock` before anything else sees them: a sample far from
the clock (``t = 1e6`` once stopped the filter for good) is dropped and counted
(``time_dropped.<stream>``, reasons ``clock.*``), logged at most once a second; a run of
consistent samples more than a second behind is the source starting again (the same recording
replayed into a running back end): logged once, and the TDKF, Madgwick, PnP and the smoother
start afresh (``clock.restarts``). Payloads over the rig's limits (an IMU batch of more than 1 s)
are rejected by the codec (``rx_errors``).

The TDKF wiring is the offline runner's: per IMU sample ``process_imu`` then ``process_tracks``
with the tracks of that sample; the published row is the corrected one if there is one, else the
prediction (also when that sample's tracks never arrive). An IMU gap longer than ``gap_reset_s``
(link outage, front-end restart) starts a fresh :class:`BackEnd`: re-initialised from the next
PnP fix instead of coasting seconds on a stale velocity. The smoother resets itself after its
``max_keyframe_gap_s``.

Calibration (``options.calibration``): ``"fixed"`` runs on the rig file (version 0, nothing
published). ``"online"``: the node that runs the smoother polls its ``calibration()`` (a
:class:`~nvbm.messages.calibration.Calibration` whose version increases when it changes; a
smoother without it, or a ``calibration_source`` given to the node, is asked instead) and puts it
on ``nvbm/<rover>/calibration`` at each new version and every ``calibration_period_s``; the
TDKF takes every newer version, from its own smoother or from that key (the smoother in another
process), and rebuilds what depends on the rig (:meth:`BackEnd.set_calibration`: PnP's camera,
extrinsic, lever arm and map; gravity), also after a restart or a gap reset. Tracks undistorted
with another version than the TDKF's (the front end switches at its own pace) are carried to the
TDKF's camera through their raw pixels (``tracks_recalibrated``; an unknown version is used as
it is and counted in ``tracks_calibration_unknown``).

Moving rover (``options.rover_model``, :mod:`nvbm.backend.rover_live`, :mod:`nvbm.backend.rover_node`:
the smoother's rover, in its own process too, falls back to ``static`` without a TDKF beside it; a
keyframe waits up to ``rover_hold_s`` for the rover IMU to reach it): the TDKF host subscribes
the rover's own IMU (``nvbm/<rover>/rover_imu``, the rover's bus, put by its IMU driver or ``nvbm
play --role rover``) and hands it to a :class:`~nvbm.backend.rover_live.LiveRover` that the
filter holds as its ``rover`` (the offline runner's relative kinematics, fed sample by sample).
Default (``None``): ``static`` until a rover IMU is heard, then ``imu`` as soon as its first
``tilt_init_s`` (0.5 s) give gravity's direction -- the node never waits for it at start. A stream
silent for more than ``rover_stale_s`` (wall time of arrival, checked by the loop at least every
50 ms) is ``stale``: logged once, the filter falls back to the constant-velocity model with the
rover's last rate and gravity direction carried over, and returns to ``imu`` when samples come
again. Each change is put at once in an extra heartbeat (``rover_imu.state``, ``rover_model``:
indices of :data:`~nvbm.messages.feedback.ROVER_IMU_STATES` / ``ROVER_MODEL_CODES``), so the
station sees it within a loop period and a transit. Every TDKF estimate carries the rover's rate in
L (``Estimate.rover_w_L``) for the front end's LTKF.

Clocks (:mod:`nvbm.messages.clocksync`): a node with a rover model (the TDKF host, a moving-rover
smoother's own process) puts a clock-sync request on
``<rover>/clock/ping`` every ``clock_ping_s``; the front end answers on ``<uav>/clock/pong``; the
estimate of ``clock_UAV - clock_rover`` (offset and drift, heartbeat ``clock.*``) is added to the
rig's ``[rover_imu] time_offset_s`` to put the rover IMU's stamps on the camera clock.
``clock_offset_s`` shifts this node's clock for the exchange (a test hook: two "computers" on one
host; ``nvbm play --role rover --clock-offset-s`` shifts the rover IMU's stamps by the same).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from nvbm.messages.calibration import Calibration
from nvbm.messages.camera import distort_pixels, undistort_pixels
from nvbm.messages.events import ESTIMATE_DTYPE, STATUS_OK
from nvbm.messages.keys import Keys
from nvbm.messages.ratelimit import RateLimitedLog
from nvbm.messages.rig import Rig
from nvbm.messages.streamclock import JUMP, RESTART, ClockConfig, StreamClock
from nvbm.messages.transport import HopLog, NodeIO, Received
from nvbm.messages.wire import CalibrationMsg, ImuBatch, NvbmBatch, TrackSet, WireLimits, calibration_msg, estimate_from_row

from .pipeline import BackEnd, BackEndConfig
from .rover_node import RoverLinks

log = logging.getLogger(__name__)

ESTIMATORS = ("tdkf", "smoother")
CALIBRATION_MODES = ("fixed", "online")
_WAKE = Received("wake", None, 0, 0)  # wakes the node's loop (an awaited input came in by a callback)
_WHAT = {"imu": "an IMU sample", "tracks": "a track set", "nvbm": "an NVBM window"}


@dataclass(frozen=True)
class BackendNodeOptions:
    estimators: tuple[str, ...] = ESTIMATORS
    gap_reset_s: float = 0.5
    hold_s: float = 0.02  # how long a message waits for the one that must precede it
    max_backlog_s: float = 0.1  # the smoother drops NVBM windows this much older than the newest (stays real time)
    clock: ClockConfig = ClockConfig()  # the input boundary (messages/streamclock.py)
    calibration: str = "fixed"  # "online": publish and use the smoother's calibration (module docstring)
    calibration_period_s: float = 1.0  # the calibration is re-published this often (and at each new version)
    rover_model: str | None = None  # --rover-model: None (auto), static, constant-velocity, imu (module docstring)
    rover_stale_s: float = 0.3  # the rover IMU is stale after this long without a sample (wall time)
    rover_hold_s: float = 0.05  # a smoother keyframe waits this long for the rover IMU to reach it (rover_node.py)
    clock_ping_s: float = 0.2  # clock-sync requests this often
    clock_offset_s: float = 0.0  # this node's clock offset for the exchange (a test hook; module docstring)

    def __post_init__(self) -> None:
        bad = [e for e in self.estimators if e not in ESTIMATORS]
        if bad or not self.estimators:
            raise ValueError(f"BackendNodeOptions.estimators: expected a non-empty subset of {ESTIMATORS}, got "
                             f"{self.estimators!r}")
        if self.calibration not in CALIBRATION_MODES:
            raise ValueError(f"BackendNodeOptions.calibration: expected one of {CALIBRATION_MODES}, got "
                             f"{self.calibration!r}")
        if not (self.calibration_period_s > 0):
            raise ValueError(f"BackendNodeOptions.calibration_period_s: expected > 0, got {self.calibration_period_s!r}")
        for name in ("rover_stale_s", "clock_ping_s", "rover_hold_s"):
            if not (getattr(self, name) > 0):
                raise ValueError(f"BackendNodeOptions.{name}: expected > 0, got {getattr(self, name)!r}")


class RigCalibration:
    """A calibration source that never changes: the rig file's (version 0), for a smoother without
    ``calibration()`` and for the fixed case."""

    def __init__(self, rig: Rig):
        self._cal = Calibration.from_rig(rig)

    def calibration(self) -> Calibration:
        return self._cal


def smoother_row(est) -> np.ndarray:
    """An ``ESTIMATE_DTYPE`` row of a :class:`backend.smoother.SmootherEstimate`."""
    out = np.zeros(1, ESTIMATE_DTYPE)
    var = np.full(3, np.nan) if est.cov_pose is None else np.diag(est.cov_pose)[3:6]
    out[0] = (est.t_s, *est.p_LB, *est.q_xyzw, *est.v_L, *var, STATUS_OK, 0)
    return out


class BackendNode(RoverLinks):
    _wake = _WAKE

    def __init__(self, rig: Rig, keys: Keys, io: NodeIO, options: BackendNodeOptions = BackendNodeOptions(),
                 config: BackEndConfig | None = None, smoother_config=None, calibration_source=None):
        self.rig, self.keys, self.io, self.options = rig, keys, io, options
        self._config = config
        self._smoother_config = smoother_config
        self.online = options.calibration == "online"
        self._cal_source = calibration_source  # None: the smoother's calibration() (online, smoother here)
        self.calibration: Calibration | None = None  # the newest calibration the TDKF takes (None: the rig's)
        self._cameras = {0: rig.camera}  # calibration version -> camera, to carry tracks of another version
        self._cal_seq = 0
        self._cal_last_put = -np.inf  # monotonic time of the last put
        self._cal_last_version = -1
        self.be = BackEnd(rig, config) if "tdkf" in options.estimators else None
        self._setup_rover(config)  # the rover's model and its IMU stream's state (rover_node.py), the clock sync
        self._attach_rover(self.be)
        self.smoother = self._new_smoother() if "smoother" in options.estimators else None
        # the smoother lives in the loop's thread only: a restart (in a callback thread) raises _sm_gen, and
        # the loop builds a fresh smoother and drops the input of older generations (_sm_built)
        self._sm_gen = self._sm_built = 0
        self.offset = rig.camera_imu.time_offset_s
        prio = {"tdkf": "interactive_high", "smoother": "data_high"}  # the filter's path first on every link
        self.put = {name: io.publisher(name, keys.estimate(name), drop=True, priority=prio[name])
                    for name in options.estimators}
        self.seq = {name: 0 for name in options.estimators}
        self.imu_q: deque = deque()  # (sample, t_cam, stamp_ns, recv_ns, picked_ns) not yet in the filter
        self.tracks_by_t: dict[int, tuple[TrackSet, int, int]] = {}  # by t_cam in us: (msg, recv_ns, picked_ns)
        self.slow_imu: deque = deque()  # (generation, t_cam, sample) for the smoother
        self.slow_nvbm: deque = deque()  # (generation, message, picked_ns)
        self._sm_imu_t = -np.inf
        # (t_cam, prediction, compute ms, wall ns its hold started, imu stamp, imu recv ns, imu picked ns): the
        # sample waiting for its tracks
        self._pending: tuple | None = None
        # wall-clock stamps of each estimate's path (the latency figures of bench/latency.py)
        self.hops = HopLog(("origin", "recv", "picked", "start", "publish"),
                           {"uav_to_rover": ("origin", "recv"), "inbox": ("recv", "picked"),
                            "wait": ("picked", "start"), "estimator": ("start", "publish"),
                            "to_publish": ("origin", "publish")})
        self._last_imu_t: float | None = None
        self.t_data = 0.0
        self.counters: dict[str, float] = {"imu": 0, "tracks": 0, "tracks_late": 0, "tracks_missing": 0,
                                           "nvbm": 0, "smoother_dropped": 0, "gap_resets": 0, "tdkf_ms_max": 0.0,
                                           "smoother_ms_max": 0.0, "errors": 0, "time_dropped.imu": 0,
                                           "time_dropped.tracks": 0, "time_dropped.nvbm": 0,
                                           "calibration_published": 0, "calibration_rx": 0, "calibration_changes": 0,
                                           "tracks_recalibrated": 0, "tracks_calibration_unknown": 0}
        self.clock = StreamClock(options.clock)  # the UAV's data clock (camera clock), all three inputs
        self._log = RateLimitedLog(log)
        self._filter_lock = threading.Lock()  # the filter's state and the clock
        limits = WireLimits.for_rig(rig)
        # the filter runs in Zenoh's callback threads (no hand-over to the loop: one thread wake-up less
        # per message); the smoother's IMU samples wait in slow_imu, its NVBMs wake the loop (inbox)
        if self.be is not None:
            io.subscribe("imu", keys.imu, ImuBatch, callback=self._on_fast, limits=limits)
            io.subscribe("tracks", keys.tracks, TrackSet, callback=self._on_fast, limits=limits)
        else:
            io.subscribe("imu", keys.imu, ImuBatch, callback=self._on_smoother_imu, limits=limits)
        if self.smoother is not None:
            io.subscribe("nvbm", keys.nvbm, NvbmBatch, limits=limits)
        self.put_calibration = None
        if self.online and (self.smoother is not None or calibration_source is not None):
            # DROP: a blocked put during a link outage would stall the smoother's loop; a lost one is re-sent
            # within calibration_period_s
            self.put_calibration = io.publisher("calibration", keys.calibration, drop=True, priority="data_low")
        if self.online and self.be is not None:
            io.subscribe("calibration", keys.calibration, CalibrationMsg, callback=self._on_calibration, limits=limits)
        self._subscribe_rover(limits)

    def _new_smoother(self):
        from dataclasses import fields, replace

        from .smoother import FixedLagSmoother, SmootherConfig

        cfg = self._smoother_config or SmootherConfig()
        if "calibration" in {f.name for f in fields(cfg)} and self._smoother_config is None:
            cfg = replace(cfg, calibration=self.options.calibration)  # the node's mode unless configured
        return FixedLagSmoother(self.rig, cfg, rover=self.sm_rover)

    def _new_backend(self) -> BackEnd:
        """A fresh filter on the rig, then the newest calibration (restart, gap reset)."""
        be = BackEnd(self.rig, self._config)
        if self.calibration is not None:
            be.set_calibration(self.calibration)
        if self.rover is not None:
            self.rover.reset()
        self._attach_rover(be)
        return be

    # ------------------------------------------------------------------ calibration
    def calibration_source(self):
        """What ``calibration()`` is asked (module docstring), or ``None`` when nothing is published."""
        if self._cal_source is not None:
            return self._cal_source
        if self.smoother is not None and callable(getattr(self.smoother, "calibration", None)):
            return self.smoother
        if self.smoother is not None:
            self._cal_source = RigCalibration(self.rig)
            return self._cal_source
        return None

    def step_calibration(self, now_s: float) -> None:
        """Online: ask the source; put the calibration at a new version or once ``calibration_period_s``
        has passed (``now_s``: monotonic seconds), and hand a new version to this node's TDKF."""
        if self.put_calibration is None:
            return
        src = self.calibration_source()
        cal = src.calibration()
        new = cal.version != self._cal_last_version
        if not new and now_s - self._cal_last_put < self.options.calibration_period_s:
            return
        self._cal_seq += 1
        self.put_calibration(calibration_msg(cal, self._cal_seq, time.time_ns()))
        self.counters["calibration_published"] += 1
        self._cal_last_put, self._cal_last_version = now_s, cal.version
        if new and self.be is not None:
            with self._filter_lock:
                self._take_calibration(cal)

    def _on_calibration(self, r: Received) -> None:
        """A calibration message (Zenoh's thread): a newer version goes to the TDKF."""
        self.counters["calibration_rx"] += 1
        if self.calibration is not None and r.msg.version <= self.calibration.version:
            return
        cal = r.msg.calibration()
        with self._filter_lock:
            self._take_calibration(cal)

    def _take_calibration(self, cal: Calibration) -> None:
        """The TDKF takes ``cal`` if newer (the caller holds ``_filter_lock``)."""
        if cal.version <= (0 if self.calibration is None else self.calibration.version):
            return
        self.calibration = cal
        self._cameras[int(cal.version)] = cal.apply(self.rig, with_sigmas=False).camera
        while len(self._cameras) > 8:  # the rig's and the newest few
            del self._cameras[min(v for v in self._cameras if v != 0)]
        if self.be is not None and self.be.set_calibration(cal):
            self.counters["calibration_changes"] += 1
            log.info("backend: TDKF and PnP on calibration version %d", cal.version)

    def _track_rows(self, ts: TrackSet) -> np.ndarray:
        """The tracks' rows in the TDKF's calibration (carried through their raw pixels when the front end
        undistorted them with another version)."""
        rows = ts.rows()
        v, mine = int(ts.calibration_version), self.be.calibration_version
        if v == mine or rows.shape[0] == 0:
            return rows
        old, new = self._cameras.get(v), self._cameras.get(mine)
        if old is None or new is None:
            self.counters["tracks_calibration_unknown"] += 1
            return rows
        uv = np.stack([rows["u_px"], rows["v_px"]], axis=-1)
        raw = distort_pixels(old, uv) if old.has_distortion else uv
        uv = undistort_pixels(new, raw) if new.has_distortion else raw
        rows["u_px"], rows["v_px"] = uv[:, 0], uv[:, 1]
        self.counters["tracks_recalibrated"] += 1
        return rows

    def _on_smoother_imu(self, r: Received) -> None:
        """An IMU sample for the smoother alone (Zenoh's callback thread): queued; if an NVBM waits
        for it (its window's closing sample), the loop is woken at once instead of at its next 2 ms
        poll (the ``wait`` hop: p50 0.4 ms before)."""
        with self._filter_lock:
            self._admit(r)
        if self.slow_nvbm:
            self.io.inbox.put(_WAKE)

    # ------------------------------------------------------------------ the input boundary
    def _admit(self, r: Received) -> None:
        """Pass each sample of ``r`` through the clock and use what it accepts (the caller holds
        ``_filter_lock``)."""
        picked_ns = time.time_ns()
        msg = r.msg
        if r.stream == "imu":
            s = msg.samples()
            ts = (s["t"] + self.offset).tolist()
            for j, t in enumerate(ts):
                self._check(t, ("imu", t, s[j : j + 1], msg.stamp_ns, r.recv_ns, picked_ns))
        elif r.stream == "tracks":
            self._check(msg.t_s, ("tracks", msg.t_s, msg, r.recv_ns, picked_ns))
        elif r.stream == "nvbm":
            self._check(msg.t_s, ("nvbm", msg.t_s, r, picked_ns))

    def _check(self, t: float, item: tuple) -> None:
        a = self.clock.check(t, item)
        for it, reason in a.dropped:
            stream = it[0]
            self.counters[f"time_dropped.{stream}"] += 1
            self._log.warning(f"{stream}/{reason}", "backend: dropped %s at t = %.9g s: %s (the clock is at %s) "
                              "[%d dropped on %s so far]", _WHAT[stream], it[1], self.clock.why(reason),
                              "none yet" if self.clock.t is None else f"{self.clock.t:.9g} s",
                              self.counters[f"time_dropped.{stream}"], stream)
        if a.event == RESTART:
            self._restart(a.gap_s, len(a.accepted))
        elif a.event == JUMP:
            log.info("backend: the UAV's data clock jumped %.2f s ahead (%d consistent samples)", a.gap_s,
                     len(a.accepted))
        for it in a.accepted:
            self._use(it)

    def _use(self, item: tuple) -> None:
        """One accepted sample into the estimators' queues."""
        stream = item[0]
        if stream == "imu":
            _, t, sample, stamp, recv_ns, picked_ns = item
            if self.be is not None:
                self.counters["imu"] += 1
                self.imu_q.append((sample, t, stamp, recv_ns, picked_ns))
            if self.smoother is not None:
                self.slow_imu.append((self._sm_gen, t, sample))
        elif stream == "tracks" and self.be is not None:
            _, _t, msg, recv_ns, picked_ns = item
            self.on_tracks(msg, recv_ns, picked_ns)
        elif stream == "nvbm" and self.smoother is not None:
            _, _t, r, picked_ns = item
            self.slow_nvbm.append((self._sm_gen, r, picked_ns))

    def _restart(self, gap_s: float, n: int) -> None:
        """The UAV's data clock went back: its source started again (e.g. the recording replayed). Fresh
        estimators; the smoother is rebuilt by the loop (its thread)."""
        log.warning("backend: the UAV's data clock went back %.2f s (%d consistent samples): its source started "
                    "again; the %s start afresh", -gap_s, n,
                    " and ".join(x for x, on in (("TDKF, Madgwick and PnP", self.be is not None),
                                                 ("smoother", self.smoother is not None)) if on))
        if self.be is not None:
            self.be = self._new_backend()
        self.imu_q.clear()
        self.tracks_by_t.clear()
        self._pending = None
        self._last_imu_t = None
        self._sm_gen += 1

    # ------------------------------------------------------------------ the filter (fast queue)
    def _on_fast(self, r: Received) -> None:
        """An IMU sample or a track set, in Zenoh's callback thread: the filter steps right away."""
        with self._filter_lock:
            self._admit(r)
            self._safely(self.step_filter, time.time_ns())

    def _publish(self, name: str, row: np.ndarray, compute_ms: float, origin_ns: int, hops: tuple = (), **kw) -> None:
        """Publish one estimate; ``hops`` = (recv_ns, picked_ns, start_ns) of its input for :attr:`hops`."""
        self.seq[name] += 1
        stamp = time.time_ns()
        self.put[name](estimate_from_row(row, name, self.seq[name], stamp, compute_ms=compute_ms,
                                         origin_stamp_ns=origin_ns, **kw))
        if hops:
            self.hops.add(name, origin_ns, *hops, stamp)

    def _publish_tdkf(self, row: np.ndarray, compute_ms: float, origin_ns: int, hops: tuple = ()) -> None:
        if row.shape[0] == 0:
            return
        fb = self.be.feedback()
        self._publish("tdkf", row[-1:], compute_ms, origin_ns, hops, feedback=fb is not None,
                      gyro_bias_B=None if fb is None else fb.gyro_bias_B, rover_w_L=self.be.rover_rate_L())
        self.counters["tdkf_ms_max"] = max(self.counters["tdkf_ms_max"], compute_ms)

    def on_tracks(self, msg: TrackSet, recv_ns: int = 0, picked_ns: int = 0) -> None:
        self.counters["tracks"] += 1
        self.tracks_by_t[round(msg.t_s * 1e6)] = (msg, recv_ns, picked_ns)

    def step_filter(self, now_ns: int) -> None:
        """Run the filter as far as the order allows: sample j's tracks before sample j+1.

        A sample waits for its tracks at most until ``hold_s`` after it was taken in (then its
        prediction is published) -- counted from its arrival, so that a backlog of samples waits
        once, not once per sample -- and not at all once tracks of a later time are in.
        """
        hold_ns = self.options.hold_s * 1e9
        while True:
            if self._pending is not None:
                t, pred, ms, since_ns, stamp, i_recv, i_picked = self._pending
                key = round(t * 1e6)
                got = self.tracks_by_t.pop(key, None)
                if got is not None:
                    ts, t_recv, t_picked = got
                    self._pending = None
                    start_ns = time.time_ns()
                    t0 = time.perf_counter()
                    corr = self.be.process_tracks(self._track_rows(ts))
                    ms += (time.perf_counter() - t0) * 1e3
                    # the later of the two inputs is what the estimate waited for
                    hops = (max(i_recv, t_recv), max(i_picked, t_picked), start_ns)
                    self._publish_tdkf(corr if corr.shape[0] else pred, ms, ts.stamp_ns, hops)
                    continue
                if now_ns - since_ns > hold_ns or any(k > key for k in self.tracks_by_t):
                    self._pending = None
                    self.counters["tracks_missing"] += 1
                    self._publish_tdkf(pred, ms, stamp)
                    continue
                break
            if not self.imu_q:
                break
            s, t, stamp, i_recv, i_picked = self.imu_q.popleft()
            if self._last_imu_t is not None and t <= self._last_imu_t:
                continue  # a repeated or older sample
            if self._last_imu_t is not None and t - self._last_imu_t > self.options.gap_reset_s:
                log.info("backend: %.2f s without IMU; the filter re-initialises from the next fix", t - self._last_imu_t)
                self.be = self._new_backend()
                self.counters["gap_resets"] += 1
            self._last_imu_t = t
            t0 = time.perf_counter()
            pred = self.be.process_imu(s)
            self._pending = (t, pred, (time.perf_counter() - t0) * 1e3, min(i_picked or now_ns, now_ns), stamp, i_recv,
                             i_picked)
            self.t_data = t
        if self._last_imu_t is not None and self.tracks_by_t:
            current = round(self._last_imu_t * 1e6)
            for k in [k for k in self.tracks_by_t if k < current]:
                del self.tracks_by_t[k]
                self.counters["tracks_late"] += 1

    # ------------------------------------------------------------------ the smoother (slow queue)
    def step_smoother(self, now_ns: int, budget: int = 1) -> None:
        """Feed the smoother: every waiting IMU sample, then at most ``budget`` NVBM windows -- each once
        the IMU sample that closed its window is in (or after ``hold_s``). Runs in the loop's thread
        only (the smoother's own); after a restart it first builds a fresh smoother."""
        gen = self._sm_gen
        if gen != self._sm_built:
            self.smoother = self._new_smoother()
            self._sm_built = gen
            self._sm_imu_t = -np.inf
        sm = self.smoother
        while self.slow_imu:
            g, t, s = self.slow_imu[0]
            if g > gen:
                break  # a newer restart: its smoother is built at the next call
            self.slow_imu.popleft()
            if g < gen:
                continue  # input of the run before the restart
            # (predict=False: only keyframe estimates are published)
            sm.add_imu(t, np.array([s["ax"][0], s["ay"][0], s["az"][0]]),
                       np.array([s["gx"][0], s["gy"][0], s["gz"][0]]), predict=False)
            self._sm_imu_t = max(self._sm_imu_t, t)
        while budget > 0 and self.slow_nvbm:
            g, r, picked_ns = self.slow_nvbm[0]
            if g > gen:
                return
            if g < gen:
                self.slow_nvbm.popleft()
                continue
            if r.msg.t_s > self._sm_imu_t + 1e-6 and now_ns - r.recv_ns < self.options.hold_s * 1e9:
                return
            if not self.smoother_keyframe_ready(r.msg.t_s, r.recv_ns, now_ns):
                return  # (the rover IMU's samples for it, rover_node.py)
            self.slow_nvbm.popleft()
            if self.slow_nvbm and self.slow_nvbm[-1][1].msg.t_s - r.msg.t_s > self.options.max_backlog_s:
                self.counters["smoother_dropped"] += 1  # behind: skip windows rather than lag further
                continue
            budget -= 1
            self._safely(self.on_nvbm, r, picked_ns)

    def on_nvbm(self, r: Received, picked_ns: int = 0) -> None:
        start_ns = time.time_ns()
        msg: NvbmBatch = r.msg
        self.counters["nvbm"] += 1
        rows = msg.rows()
        uv = undistort_pixels(self.rig.camera, np.stack([rows["u_px"], rows["v_px"]], axis=-1))
        sm = self.smoother
        est = sm.add_nvbm(msg.t_s, rows["landmark_id"].astype(np.int64), uv)
        if est is None:
            return
        row = smoother_row(est)
        row["n_landmarks"] = min(rows.shape[0], 255)
        cov_p = None if est.cov_pose is None else est.cov_pose[3:6, 3:6]
        self._publish("smoother", row, est.update_ms, msg.stamp_ns, (r.recv_ns, picked_ns or r.recv_ns, start_ns),
                      cov_p_m2=cov_p, cov_pose=est.cov_pose)
        self.counters["smoother_ms_max"] = max(self.counters["smoother_ms_max"], est.update_ms)
        sm.maintain()  # the deferred marginalisation, now that the estimate is out

    # ------------------------------------------------------------------ loop
    def all_counters(self) -> dict[str, float]:
        """The node's counters and its estimators' statistics."""
        c = dict(self.counters)
        c.update(self.clock.counters())
        if self.be is not None:
            c.update({f"tdkf.{k}": v for k, v in self.be.stats.items()})
        c.update(self.rover_counters())
        if self.smoother is not None:
            c.update({f"smoother.{k}": v for k, v in self.smoother.stats.items() if isinstance(v, (int, float))})
        return c

    def route(self, r: Received) -> None:
        """A message from the inbox (NVBMs; the loop's thread)."""
        if r is _WAKE:
            return
        with self._filter_lock:
            self._admit(r)

    def _safely(self, fn, *args) -> None:
        try:
            fn(*args)
        except Exception:  # one bad message never ends the node
            self.counters["errors"] += 1
            name = getattr(fn, "__name__", str(fn))
            self._log.exception(f"error/{name}", "backend: %s failed [%d errors so far]", name,
                                self.counters["errors"])

    def run(self, stop: threading.Event) -> None:
        import queue

        inbox = self.io.inbox
        last_hb = last_cal = last_ping = 0.0
        hold_poll = max(self.options.hold_s / 4, 0.001)
        while not stop.is_set():
            # the smoother's waits are short; the filter's loop part is only its hold_s timeout
            timeout = 0.002 if self.slow_nvbm else hold_poll if self._pending is not None else 0.05
            try:
                self.route(inbox.get(timeout=timeout))
            except queue.Empty:
                pass
            while True:  # take all that waits
                try:
                    self.route(inbox.get_nowait())
                except queue.Empty:
                    break
            if self.be is not None and self._pending is not None:
                with self._filter_lock:  # a sample whose tracks never came: its prediction after hold_s
                    self._safely(self.step_filter, time.time_ns())
            if self.smoother is not None and inbox.empty():
                self._safely(self.step_smoother, time.time_ns())
            now = time.monotonic()
            if self.rover is not None:
                with self._filter_lock:
                    self._safely(lambda: self._rover_changed(self.rover.check(now)))
                if self.put_ping is not None and now - last_ping >= self.options.clock_ping_s:
                    last_ping = now
                    self._safely(self.step_clock)
            if self._beat_now:
                self._beat_now = False
                last_hb = 0.0  # the change goes out now, not at the next second
            if self.put_calibration is not None and now - last_cal >= 0.1:  # polled at 10 Hz, put at 1 Hz or new
                last_cal = now
                self._safely(self.step_calibration, now)
            if now - last_hb >= 1.0:
                last_hb = now
                with self._filter_lock:
                    c = self.all_counters()
                for n, k in self.seq.items():
                    c[f"published.{n}"] = k
                if self.smoother is not None:
                    c["smoother_keyframes"] = self.smoother.stats["keyframes"]
                    c["smoother_resets"] = self.smoother.stats["resets"]
                    c["slow_queue"] = len(self.slow_nvbm)
                self.io.heartbeat("running", self.t_data, c)
