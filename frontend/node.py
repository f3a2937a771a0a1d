"""The front-end node (UAV): events + IMU from the local sensor source in, NVBMs, tracks and IMU out.

Two sessions: the *local* one (same host: the player or a driver publishes ``events`` and
``imu`` there) and the *link* one (to the rover: ``imu``, ``nvbm``, ``tracks`` out, the back end's
``estimate/tdkf`` in). Raw events are only ever subscribed on the local session.

Per IMU sample, in this order: ``imu`` (the sample relayed), ``tracks`` (every live LTKF track at
that sample, possibly none), then the ``nvbm`` windows it closed -- the back end answers the
tracks first and the smoother's keyframe comes after. The back end's latest estimate is handed
to the LTKF before each sample; the :class:`FrontEnd` itself falls back to the gyro-only
prediction when it is older than ``LtkfConfig.stale_s`` (start-up, back-end restart, link loss),
and the estimate is forgotten when the back end's liveliness token goes away.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from messages.feedback import BackendFeedback
from messages.keys import Keys
from messages.rig import Rig
from messages.transport import NodeIO, Received, drain
from messages.wire import Estimate, EventPacket, ImuBatch, imu_batch, nvbm_batch, track_set

from .pipeline import FrontEnd, FrontEndConfig

log = logging.getLogger(__name__)


def feedback_from_estimate(est: Estimate) -> BackendFeedback | None:
    """The LTKF's :class:`BackendFeedback` from a back-end estimate (``None`` if it is not usable)."""
    if not est.feedback:
        return None
    R_LB = Rotation.from_quat(np.asarray(est.q_xyzw, dtype=np.float64)).as_matrix()
    bias = None if est.gyro_bias_B is None else np.asarray(est.gyro_bias_B, dtype=np.float64)
    return BackendFeedback(est.t_s, R_LB, np.asarray(est.p_LB, dtype=np.float64),
                           np.asarray(est.v_L, dtype=np.float64), bias)


@dataclass
class FrontendStats:
    events: int = 0
    imu: int = 0
    nvbm_windows: int = 0
    tracks: int = 0
    feedback_rx: int = 0
    gyro_only_imu: int = 0
    process_ms_max: float = 0.0
    imu_unordered: int = 0  # IMU processed without its event packet (lost or > hold)
    errors: int = 0


class FrontendNode:
    """The node's state: one :class:`FrontEnd` fed from ``local`` and published on ``link``."""

    def __init__(self, rig: Rig, keys: Keys, local: NodeIO, link: NodeIO, config: FrontEndConfig | None = None):
        self.fe = FrontEnd(rig, config)
        self.keys = keys
        self.local, self.link = local, link
        self.stats = FrontendStats()
        self._feedback: BackendFeedback | None = None
        self._fb_lock = threading.Lock()
        self._seq = {"imu": 0, "tracks": 0, "nvbm": 0}
        self.put_imu = link.publisher("imu", keys.imu)
        self.put_tracks = link.publisher("tracks", keys.tracks)
        self.put_nvbm = link.publisher("nvbm", keys.nvbm)
        local.subscribe("events", keys.events, EventPacket)
        local.subscribe("imu", keys.imu, ImuBatch)
        link.subscribe("tdkf", keys.estimate("tdkf"), Estimate, callback=self._on_estimate)
        link.watch_alive(self._on_alive)

    def _on_estimate(self, r: Received) -> None:
        fb = feedback_from_estimate(r.msg)
        with self._fb_lock:
            self._feedback = fb
        self.stats.feedback_rx += 1

    def _on_alive(self, role: str, name: str, alive: bool) -> None:
        if role == "backend" and not alive:
            log.info("frontend: back end %s went away; LTKF on the gyro alone", name)
            with self._fb_lock:
                self._feedback = None

    def _next(self, stream: str) -> int:
        self._seq[stream] += 1
        return self._seq[stream]

    def handle(self, r: Received) -> None:
        t0 = time.perf_counter()
        if r.stream == "events":
            ev = r.msg.events()
            self.stats.events += int(ev.shape[0])
            out = self.fe.process_events(ev)
            self._publish_nvbms(out.nvbms)
        elif r.stream == "imu":
            samples = r.msg.samples()
            offset = self.fe.rig.camera_imu.time_offset_s
            for j in range(samples.shape[0]):
                with self._fb_lock:
                    fb = self._feedback
                self.fe.set_estimate(fb)
                s = samples[j : j + 1]
                out = self.fe.process_imu(s)
                stamp = time.time_ns()
                self.put_imu(imu_batch(s, self._next("imu"), stamp))
                self.stats.imu += 1
                if self.fe.ltkf.mode != "full":
                    self.stats.gyro_only_imu += 1
                self.put_tracks(track_set(out.tracks, float(s["t"][0]) + offset, self._next("tracks"), stamp,
                                          window_closed=bool(out.nvbms.shape[0])))
                self.stats.tracks += 1
                self._publish_nvbms(out.nvbms, stamp)
        self.stats.process_ms_max = max(self.stats.process_ms_max, (time.perf_counter() - t0) * 1e3)

    def _publish_nvbms(self, nv: np.ndarray, stamp: int | None = None) -> None:
        if nv.shape[0] == 0:
            return
        stamp = stamp or time.time_ns()
        for t in np.unique(nv["t"]):
            self.put_nvbm(nvbm_batch(nv[nv["t"] == t], self._next("nvbm"), stamp))
            self.stats.nvbm_windows += 1

    def counters(self) -> dict[str, float]:
        s = self.stats
        return {"events": s.events, "imu": s.imu, "nvbm_windows": s.nvbm_windows, "tracks": s.tracks,
                "feedback_rx": s.feedback_rx, "gyro_only_imu": s.gyro_only_imu, "process_ms_max": s.process_ms_max, "imu_unordered": s.imu_unordered, "errors": s.errors,
                "ltkf_full": float(self.fe.ltkf.mode == "full")}

    def run(self, stop: threading.Event, hold_s: float = 0.05) -> None:
        """Process the local inbox until ``stop`` is set; heartbeats once a second.

        An IMU message waits (at most ``hold_s``) for the event packet it names (``events_seq``):
        Zenoh does not keep the order across the two keys.
        """
        last_hb = 0.0
        t_data = 0.0
        ev_seq = 0
        waiting: deque[Received] = deque()
        while not stop.is_set():
            for r in drain(self.local.inbox, 0.005 if waiting else 0.05):
                if r.stream == "events":
                    ev_seq = max(ev_seq, r.msg.seq)
                    self._safely(r)
                elif r.stream == "imu":
                    waiting.append(r)
            now_ns = time.time_ns()
            while waiting and (waiting[0].msg.events_seq <= ev_seq or now_ns - waiting[0].recv_ns > hold_s * 1e9):
                r = waiting.popleft()
                if r.msg.events_seq > ev_seq:
                    self.stats.imu_unordered += 1
                self._safely(r)
                if r.msg.t:
                    t_data = r.msg.t[-1]
            now = time.monotonic()
            if now - last_hb >= 1.0:
                last_hb = now
                self.link.heartbeat("running", t_data, self.counters())

    def _safely(self, r: Received) -> None:
        try:
            self.handle(r)
        except Exception:  # a bad sample must not end the node; it is logged and skipped
            self.stats.errors += 1
            log.exception("frontend: failed on a %s message", r.stream)
