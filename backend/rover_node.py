"""The back-end node's moving rover: the rover IMU stream, the clock sync, and the live smoother's rover.

:class:`RoverLinks` is the part of :class:`~nvbm.backend.node.BackendNode` that deals with the
rover's own IMU (``nvbm/<rover>/rover_imu``) and the clock-sync exchange
(:mod:`nvbm.messages.clocksync`); :class:`SmootherRover` is what the live fixed-lag smoother holds
as its ``rover`` (:mod:`nvbm.backend.smoother.relative`).

Which process has a rover model: the one that runs the TDKF (as before), and one that runs the
fixed-lag smoother when the rig has ``[rover_imu]`` and ``--rover-model`` is not ``static`` (in
``nvbm up`` the smoother's own process: it subscribes the rover IMU and runs its own clock-sync
exchange -- the front end answers every request; a process ignores the answers to another's).
One :class:`~nvbm.backend.rover_live.LiveRover` per process: its stream state (``absent``, ``ok``,
``stale``), its :class:`~nvbm.backend.rover_live.LiveRoverMotion` (the rover IMU on the camera
clock: the rig's ``[rover_imu] time_offset_s`` plus the clock-sync estimate, as the TDKF's) and the
model in use, shared by the TDKF and the smoother of that process.

The live smoother on a moving rover (:class:`SmootherRover`): the offline fixed-lag's relative
preintegration (``relative.py``, the same kinematics as ``rover.py``), fed by the live rover model:

- ``imu``: before each keyframe, the rover IMU's rows over the keyframe's interval are copied from
  :class:`~nvbm.backend.rover_live.LiveRoverMotion` under the node's lock (its callback thread
  appends and trims them while the smoother reads), and the preintegration reads ``w_L``,
  ``alpha_L``, ``f_L`` from the copy. Ordering: the NVBM window of time ``t`` waits, after the UAV
  IMU sample that closed it, for a rover IMU sample at or after ``t`` (on the camera clock) -- at
  most ``rover_hold_s`` from the window's arrival (then the keyframe is made with the rover's
  rows held at its newest, counted in ``smoother_rover_uncovered``); it never waits for a stream
  that is not ``ok``. (``alpha_L`` of the newest rows is the Savitzky-Golay end fit, as in the
  TDKF: waiting half its window for the centred value would add 50 ms to every keyframe.)
- fallback while the IMU model cannot run (the stream ``stale`` past its last sample, or not yet
  heard with ``--rover-model imu``): beside a TDKF in the same process, its constant-velocity model
  (offline, the fixed-lag's constant-velocity form is the TDKF-driven one); alone, ``static``
  -- ``w_L = 0``, ``alpha_L = 0``, ``f_L = -g_L`` with the rover IMU's last gravity direction
  carried over (the rig's before any) -- since nothing would update a held rate without the TDKF's
  PnP fixes. Once a rover IMU has been heard (the rover is known to move), the fallback's
  preintegration also carries what its model leaves out of the rover's motion
  (:data:`FALLBACK_UNMODELLED`, read by ``relative.py``'s params), so that vision carries the
  keyframes instead of an IMU factor that is confidently wrong by the rover's acceleration and
  rate. The smoother is not rebuilt at the fallback: what its preintegration reads changes from the
  next keyframe's interval on.
- return: at the first keyframe the IMU model can serve again, a fresh smoother (re-initialised
  from PnP at that window, as at start): its bias states took the rover's unmodelled motion during
  the fallback and would need seconds to shed it. The cost: the keyframe-to-keyframe history, the
  warm-up of a new window (about 0.5 s of a few mm more), and no estimate at a window PnP cannot
  solve (counted in ``smoother_rover_rebuilds``).
- auto (``--rover-model`` not given) and ``imu``: the rover IMU's rows from its first sample on (the
  relative preintegration needs no gravity direction, so the smoother does not wait the
  ``tilt_init_s`` the TDKF's model waits for), the static values before any; on a rig with
  ``[rover_imu]`` the smoother runs the relative preintegration from the start (with the rover's
  terms at their static values it is the static model, but without the self-calibration's
  gravity-direction variable and with the rover IMU's noise and bias walks added, ``relative.py``);
  a rig without ``[rover_imu]`` or ``--rover-model static``: the smoother of before, bit for bit.

Status: a smoother-only process puts its model and stream state in its heartbeat as
``smoother.rover_model`` and ``smoother.rover_imu.state`` (indices of
:data:`~nvbm.messages.feedback.ROVER_MODEL_CODES` / ``ROVER_IMU_STATES``; not ``rover_model``,
which the station reads as the TDKF host's), with an extra heartbeat at each change; a process
with both estimators adds ``smoother.rover_model`` beside the TDKF's ``rover_model``.
"""

from __future__ import annotations

import logging
import time
from collections import deque

import numpy as np

from nvbm.messages.feedback import ROVER_MODEL_CODES
from nvbm.messages.streamclock import StreamClock
from nvbm.messages.transport import Received
from nvbm.messages.wire import ClockSync, ImuBatch, WireLimits

from .rover import RoverMotion
from .rover_live import LiveRover

log = logging.getLogger(__name__)

__all__ = ["RoverLinks", "SmootherRover"]

#: What the smoother's fallback model (static or constant-velocity) leaves out of the rover's motion, added
#: to its preintegration (``relative.py``): accelerometer m/s²/√Hz, gyro rad/s/√Hz, accelerometer-bias
#: walk m/s³/√Hz. A weaving UGV's unmeasured acceleration (1-2 m/s², centripetal ~2.4 m/s² at 5 m and
#: 40°/s) and rate (0.7 rad/s) over a 10 ms keyframe: 0.02 m/s and 7 mrad, i.e. ~0.2 and ~0.07 densities;
#: the bias walk is the TDKF's constant-velocity one. Vision then carries the keyframes.
FALLBACK_UNMODELLED = (3.0, 1.0, 0.5)


class _Rows:
    """A copy of the rover IMU's rows (camera clock): what :meth:`RoverMotion.at` reads."""

    at = RoverMotion.at

    def __init__(self, t: np.ndarray, table: np.ndarray):
        self.t, self._table = t, table


class SmootherRover:
    """The live fixed-lag smoother's ``rover`` (module docstring): ``at(t)`` from the copy that
    :meth:`prepare` made for the keyframe's interval.

    Args:
        live: the process's :class:`~nvbm.backend.rover_live.LiveRover`.
        drives_time: no TDKF in the process: the smoother's keyframe times tell the rover model how
            far the UAV's data has come (whether a stopped stream's samples still reach it).
    """

    def __init__(self, live: LiveRover, *, drives_time: bool):
        self.live = live
        self.cfg = live.cfg  # (relative.py: the rover IMU's noise densities and t_LR)
        self.drives_time = drives_time
        self.model = "static"  # what the next keyframe uses (the status)
        self.used = "static"  # what the last keyframe used
        self._rows: _Rows | None = None
        self._const = self._static(live.cv.g_L)
        self.uncovered = 0  # keyframes made before the rover IMU reached their time (rover_hold_s)
        self.rebuilds = 0  # fresh smoothers when the IMU model came back (module docstring)
        self.unmodelled = None  # relative.py: what the fallback model leaves out (None under the IMU model)

    @staticmethod
    def _static(g_L) -> tuple:
        g = np.array(g_L, dtype=np.float64)
        return np.zeros(3), np.zeros(3), -g, g

    def covers(self, t: float) -> bool:
        """Nothing to wait for at ``t``: the IMU model is not in use or its stream is not ``ok``, or a
        sample at or after ``t`` is in (the caller holds the node's lock)."""
        live = self.live
        if self._model() != "imu" or live.state != "ok":
            return True
        last = live.imu.t_cam_last
        return last is not None and last >= t

    def refresh(self) -> bool:
        """The model after a change of the stream (the caller holds the node's lock); True if it changed."""
        old, self.model = self.model, self._model()
        return old != self.model

    def _model(self) -> str:
        """The live model, but ``imu`` as soon as the rover IMU has rows (auto or ``imu`` asked): the
        relative preintegration needs no gravity direction, so it does not wait the ``tilt_init_s``
        that the TDKF's model waits for."""
        live = self.live
        m = live.model
        if m == "imu" or live.requested not in (None, "imu") or live.imu is None or live.imu.t.shape[0] == 0:
            return m
        return "imu" if live.state == "ok" or (live.state == "stale" and live.covered()) else m

    def prepare(self, t0: float, t1: float) -> str:
        """The rover's motion for the keyframe over ``[t0, t1]`` (camera clock), copied from the live
        model (the caller holds the node's lock); returns the model used."""
        live = self.live
        if self.drives_time:
            live.t_uav = t1 if live.t_uav is None else max(live.t_uav, t1)
        m = self._model()
        if m == "imu":
            imu = live.imu
            tt = imu.t
            i0 = max(0, int(np.searchsorted(tt, t0 - imu.offset_s)) - 2)
            self._rows = _Rows(tt[i0:] + imu.offset_s, imu._table[i0:].copy())
        elif m == "constant-velocity":
            w, _alpha, f, g = live.cv.at(t1)
            self._const = (np.array(w), np.zeros(3), np.array(f), np.array(g))
        else:
            self._const = self._static(live.cv.g_L)
        # (a rover never heard is the paper's static rover: its model leaves nothing out)
        self.unmodelled = FALLBACK_UNMODELLED if m != "imu" and live.heard else None
        self.model = self.used = m
        return m

    def at(self, t: float):
        # (``used``, not ``model``: a change of the stream during the keyframe waits for the next one)
        if self.used == "imu" and self._rows is not None:
            return self._rows.at(t)
        return self._const


class RoverLinks:
    """The node's rover IMU and clock-sync methods (a mixin of :class:`~nvbm.backend.node.BackendNode`:
    it uses the node's ``rig``, ``io``, ``keys``, ``options``, ``counters``, ``be`` and
    ``_filter_lock``)."""

    def _setup_rover(self, config) -> None:
        """The process's rover model (module docstring) and the smoother's rover, when it has one."""
        from nvbm.messages.clocksync import ClockSyncEstimator, NodeClock

        from .pipeline import BackEndConfig

        o = self.options
        cfg = getattr(self.rig, "rover_imu", None)
        smoother_moving = "smoother" in o.estimators and cfg is not None and o.rover_model != "static"
        self.rover = None
        if self.be is not None or smoother_moving:
            alone = self.be is None
            self.rover = LiveRover(self.rig, o.rover_model, stale_s=o.rover_stale_s,
                                   accel_bias_random_walk=(config or BackEndConfig()).accel_bias_random_walk,
                                   fallback="static" if alone else "constant-velocity",
                                   who="smoother" if alone else "filter")
        self.sm_rover = SmootherRover(self.rover, drives_time=self.be is None) if smoother_moving else None
        self._beat_now = False  # a rover IMU change: the loop puts a heartbeat at once
        self.node_clock = NodeClock(o.clock_offset_s)
        self.clock_sync = ClockSyncEstimator()
        self._pings: deque = deque(maxlen=64)  # t1_ns of the newest requests (an answer to another's is ignored)
        self._ping_seq = 0
        self.put_ping = None

    def _subscribe_rover(self, limits) -> None:
        if self.rover is None:
            return
        io, keys = self.io, self.keys
        self.rover_clock = StreamClock(self.options.clock)  # the rover IMU's data clock, its own boundary
        self.counters["time_dropped.rover_imu"] = 0
        io.subscribe("rover_imu", keys.rover_imu, ImuBatch, callback=self._on_rover_imu,
                     limits=WireLimits.for_rover_imu(self.rig))
        self.put_ping = io.publisher("clock_ping", keys.clock_ping, drop=True, priority="interactive_high")
        io.subscribe("clock_pong", keys.clock_pong, ClockSync, callback=self._on_pong, limits=limits)

    def rover_counters(self) -> dict[str, float]:
        """The rover model's heartbeat counters (module docstring) and the clock sync's."""
        if self.rover is None:
            return {}
        c = self.rover.counters()
        if self.be is None:  # a smoother-only process: its own names (the station reads rover_* as the TDKF's)
            c = {f"smoother.{k}": v for k, v in c.items()}
        if self.sm_rover is not None:
            c["smoother.rover_model"] = ROVER_MODEL_CODES.index(self.sm_rover.model)
            c["smoother_rover_uncovered"] = self.sm_rover.uncovered
            c["smoother_rover_rebuilds"] = self.sm_rover.rebuilds
        c.update(self.clock_sync.counters())
        return c

    def _attach_rover(self, be) -> None:
        """The filter reads the rover model in use (``None`` for static) with its bias random walk."""
        if be is None or self.rover is None:
            return
        be.rover = self.rover if self.rover.model != "static" else None
        rw = self.rover.tdkf_random_walk()
        if be.tdkf.accel_bias_random_walk != rw:
            be.tdkf.accel_bias_random_walk = rw
            be.tdkf._dt_cached = None  # (its matrices are rebuilt at the next step)

    def _rover_changed(self, what: str | None) -> None:
        """A change of the rover IMU's state or of the model (the caller holds ``_filter_lock``)."""
        if what is None:
            return
        (log.warning if self.rover.state == "stale" else log.info)("backend: %s [rover IMU %s, model %s]", what,
                                                                    self.rover.state, self.rover.model)
        be, old, new = self.be, self.rover.last_model, self.rover.model
        if be is not None and be.initialised and be.t_s is not None and old != new:
            # the TDKF's input steps by the difference of the two models' terms: its bias takes the step
            p, v = be.tdkf.position, be.tdkf.velocity
            if {old, new} == {"imu", "constant-velocity"}:  # (from static: its bias never tracked the rover)
                be.tdkf.shift_input(self.rover.model_input(new, be.t_s, p, v) - self.rover.model_input(old, be.t_s, p, v))
        self._attach_rover(self.be)
        if self.sm_rover is not None:
            self.sm_rover.refresh()
        self._beat_now = True

    def _on_rover_imu(self, r: Received) -> None:
        """Rover IMU samples (Zenoh's thread): through their clock, into the rover model."""
        s = r.msg.samples()
        now, wall = time.monotonic(), time.time()
        with self._filter_lock:
            ok = []
            for j, t in enumerate(s["t"].tolist()):
                a = self.rover_clock.check(t, j)
                self.counters["time_dropped.rover_imu"] += len(a.dropped)
                ok.extend(a.accepted)
            if ok:
                self._rover_changed(self.rover.add(s[ok], now, wall))
        if self.sm_rover is not None and self.slow_nvbm:
            self.io.inbox.put(self._wake)  # an NVBM may wait for this sample (rover_hold_s)

    def step_clock(self) -> None:
        """A clock-sync request (the loop, every ``clock_ping_s``)."""
        with self._filter_lock:  # (the answers' callback reads _pings)
            t1 = self.node_clock.now_ns()
            self._ping_seq += 1
            self._pings.append(t1)
        self.put_ping(ClockSync(self._ping_seq, t1, t1))

    def _on_pong(self, r: Received) -> None:
        """The front end's answer (Zenoh's thread): one exchange for the estimate, which the rover model takes."""
        t4 = self.node_clock.now_ns()
        m: ClockSync = r.msg
        with self._filter_lock:
            if m.t1_ns not in self._pings:
                self.counters["clock_foreign"] = self.counters.get("clock_foreign", 0) + 1
                return
            if self.clock_sync.add(m.t1_ns * 1e-9, m.t2_ns * 1e-9, m.t3_ns * 1e-9, t4 * 1e-9):
                self.rover.set_clock_offset(self.clock_sync.offset_s(t4 * 1e-9))

    def smoother_keyframe_ready(self, t: float, recv_ns: int, now_ns: int) -> bool:
        """The NVBM window at ``t`` may become a keyframe as far as the rover IMU goes (module docstring);
        when it is made, the rover's rows for it are copied. The caller is the loop's thread."""
        sm = self.sm_rover
        if sm is None:
            return True
        with self._filter_lock:
            if not sm.covers(t):
                if now_ns - recv_ns < self.options.rover_hold_s * 1e9:
                    return False
                sm.uncovered += 1
            self._rover_changed(self.rover.check(time.monotonic()))
            old, reported = sm.used, sm.model
            t0 = getattr(self.smoother, "_t_kf", -np.inf)
            new = sm.prepare(t0 if np.isfinite(t0) else t - 1.0, t)
        if new != reported:
            self._beat_now = True
        if new != old:
            rebuild = new == "imu" and self.smoother.initialised
            log.info("backend: the smoother's rover model %s (was %s)%s", new, old,
                     "; a fresh smoother from the next PnP fix (its bias states took the rover's motion under "
                     f"the {old} model)" if rebuild else "")
            if rebuild:
                sm.rebuilds += 1
                self.smoother = self._new_smoother()
        return True
