"""``nvbm play``: the sensor source -- a recording replayed at real time x ``rate`` over Zenoh.

Events and IMU are published on the UAV's *local* session (``events`` never crosses a vehicle
link: the local session listens/connects on this host only), merged on the camera clock exactly
as the offline runner feeds them: every event with ``t <= t_camera`` of an IMU sample is published
(one packet) before that sample. Ground truth, when the recording has it, goes on the *link*
session (``truth/<uav>``), in batches of 10 samples, as the time it describes is reached.

Pacing: the IMU sample at camera time ``t`` is published at wall time ``t0 + (t - t_first)/rate``.
IMU samples are published up to ``tail_s`` past the last event (the runner's rule), then a
heartbeat with state ``done``.

Loop (``PlayOptions.loop``, ``nvbm play --loop``): the recording is replayed pass after pass with
continuous time -- pass ``k`` has every time (events, IMU, ground truth) shifted by ``k`` times
:func:`loop_period` (the pass's span plus one IMU sample interval), and the sequence numbers go on
counting -- so that no node sees a restart of its source: a long run (a soak) from a short
recording. ``loop_s`` bounds it (seconds of replayed time), else it runs until stopped.

The rover-side player (:func:`play_rover`, ``nvbm play --role rover``) runs on the rover and
publishes only the recording's rover IMU (``rover_imu.txt``) on the rover's key ``<rover>/rover_imu``,
one :class:`~nvbm.messages.wire.ImuBatch` a sample, paced like the UAV's player: the sample at rover
IMU time ``t`` is due at camera time ``t + [rover_imu].time_offset_s`` and published at wall time
``t0 + (t_camera - t_first)/rate`` with the same ``t_first`` as the UAV's player (the earlier of the
first event and the first UAV IMU sample), so two players started together replay in step. The UAV's
player never publishes a rover key (the UAV's certificate may not, once the links are secured).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from nvbm.messages.events import EVENT_DTYPE
from nvbm.messages.keys import Keys
from nvbm.messages.recording import Recording
from nvbm.messages.wire import MAX_EVENTS, event_packet, imu_batch, rover_imu_batch, truth_batch

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlayOptions:
    rate: float = 1.0
    tail_s: float = 0.01  # IMU past the last event (the front end's window, as in the runner)
    truth_every: int = 10  # ground-truth samples per message
    batch_events: int = 100_000
    wait_for: tuple[str, ...] = ("frontend",)  # roles to wait for before starting
    wait_s: float = 180.0  # a front end's first start compiles its kernels (about a minute)
    loop: bool = False  # replay pass after pass with continuous time (see the module docstring)
    loop_s: float | None = None  # with ``loop``: stop after this many seconds of replayed time

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate) and self.rate > 0):
            raise ValueError(f"PlayOptions.rate must be finite and > 0, got {self.rate}")
        if self.loop_s is not None and not (math.isfinite(self.loop_s) and self.loop_s > 0):
            raise ValueError(f"PlayOptions.loop_s must be finite and > 0, got {self.loop_s}")


@dataclass
class PlayResult:
    events: int = 0
    imu: int = 0
    truth: int = 0
    wall_s: float = 0.0
    late_ms_max: float = 0.0  # how far behind schedule the player fell (ms)
    stopped: bool = False
    passes: int = 0  # passes over the recording begun (1 without a loop)


def loop_period(t_start: float, t_end: float, dt: float) -> float:
    """The time shift between two passes of a looped replay: the pass's span ``t_end - t_start``
    (its first and last published time, camera clock) plus one sample interval ``dt``, so that the
    next pass's first sample comes one interval after this pass's last one."""
    if not (math.isfinite(t_start) and math.isfinite(t_end) and t_end >= t_start):
        raise ValueError(f"loop_period: expected finite t_start <= t_end, got {t_start}, {t_end}")
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"loop_period: expected a finite sample interval dt > 0, got {dt}")
    return t_end - t_start + dt


def shifted(rows: np.ndarray, k: int, period_s: float) -> np.ndarray:
    """``rows`` (any structured array with a ``t`` field: events, IMU, poses) of pass ``k`` of a
    looped replay: a copy with ``t + k * period_s`` (pass 0: ``rows`` itself, not copied)."""
    if k == 0:
        return rows
    out = rows.copy()
    out["t"] += k * period_s
    return out


def sample_interval(t: np.ndarray, fallback_s: float) -> float:
    """The median interval of the sample times ``t`` (``fallback_s`` with fewer than two)."""
    d = np.diff(t)
    d = d[d > 0]
    return float(np.median(d)) if d.size else float(fallback_s)


class _EventCursor:
    """Events up to a time, from the recording's batches (bounded memory)."""

    def __init__(self, batches: Iterator[np.ndarray]):
        self._it = batches
        self._buf = np.empty(0, EVENT_DTYPE)
        self._done = False

    def take_until(self, t: float) -> np.ndarray:
        parts = []
        while True:
            k = int(np.searchsorted(self._buf["t"], t, side="right"))
            if k < self._buf.shape[0] or self._done:
                parts.append(self._buf[:k])
                self._buf = self._buf[k:]
                break
            parts.append(self._buf)
            nxt = next(self._it, None)
            if nxt is None:
                self._done = True
                self._buf = np.empty(0, EVENT_DTYPE)
            else:
                self._buf = nxt
        parts = [p for p in parts if p.shape[0]]
        if not parts:
            return np.empty(0, EVENT_DTYPE)
        return parts[0] if len(parts) == 1 else np.concatenate(parts)


def wait_for_roles(seen: dict, roles: tuple[str, ...], timeout_s: float, stop: threading.Event,
                   say_every_s: float = 10.0) -> bool:
    """Wait until every role in ``roles`` has a live token in ``seen`` ({(role, name): alive}); says
    which it still waits for every ``say_every_s``. False on the timeout or ``stop``."""
    t0 = time.monotonic()
    t_say = t0 + say_every_s
    while not stop.is_set():
        alive = {r for (r, _n), a in list(seen.items()) if a}
        if all(r in alive for r in roles):
            return True
        now = time.monotonic()
        if now > t0 + timeout_s:
            return False
        if now > t_say:  # a front end's first start compiles its kernels: about a minute (nvbm compile)
            t_say = now + say_every_s
            log.warning("play: waiting for %s (%.0f of %.0f s; a front end's first start compiles its kernels)",
                        ",".join(r for r in roles if r not in alive), now - t0, timeout_s)
        time.sleep(0.02)
    return False


def play(rec: Recording, local_io, link_io, keys: Keys, options: PlayOptions, stop: threading.Event,
         seen: dict, on_start=None) -> PlayResult:
    """Replay ``rec`` (see the module docstring). ``local_io``/``link_io``: :class:`messages.transport.NodeIO`
    (``link_io`` may be ``None``: no truth is published). ``seen``: liveliness state kept by the caller;
    ``on_start()`` is called when the replay starts (after the waits)."""
    res = PlayResult()
    imu = rec.imu()
    offset = rec.rig.camera_imu.time_offset_s
    t_cam = imu["t"] + offset
    t_first, t_last = rec.duration_s()
    n_imu = int(np.searchsorted(t_cam, t_last + options.tail_s, side="right"))
    if options.loop and not n_imu:
        raise ValueError("play: a looped replay needs IMU samples (they pace it); the recording has none")
    t_start = min(t_first, float(t_cam[0])) if n_imu else t_first
    period = (loop_period(t_start, max(t_last, float(t_cam[n_imu - 1])),
                          sample_interval(t_cam[:n_imu], 1.0 / rec.rig.imu.rate_hz)) if options.loop else 0.0)
    put_events = local_io.publisher("events", keys.events)  # express like imu: the order must hold
    put_imu = local_io.publisher("imu", keys.imu)
    if options.wait_for and not wait_for_roles(seen, options.wait_for, options.wait_s, stop):
        log.warning("play: %s not all alive after %.0f s; starting anyway", ",".join(options.wait_for), options.wait_s)
    t_end = time.monotonic() + options.wait_s
    while not (local_io.matching["events"]() and local_io.matching["imu"]()) and time.monotonic() < t_end:
        stop.wait(0.02)  # the token can come before the subscribers are known here
    put_truth = link_io.publisher("truth", keys.truth, drop=True, priority="data_low") if link_io is not None else None
    gt = rec.groundtruth() if put_truth is not None else None
    if on_start is not None:
        on_start()
    wall0 = time.perf_counter()
    seq_ev = seq_imu = seq_gt = 0
    last_hb = 0.0
    t_sent = t_last if not n_imu else float(t_cam[0])  # the last published camera time
    t_gt_sent = -np.inf  # the last published ground-truth time
    for k in range(2**62 if options.loop else 1):
        res.passes += 1
        tc = t_cam + k * period
        imu_k = shifted(imu, k, period)
        gt_k = shifted(gt, k, period) if gt is not None else None
        gt_i = int(np.searchsorted(gt_k["t"], t_gt_sent, side="right")) if gt_k is not None else 0
        cursor = _EventCursor(shifted(b, k, period) for b in rec.events(batch_events=options.batch_events))
        ended = False  # stopped, or loop_s reached
        for j in range(n_imu):
            if stop.is_set():
                res.stopped = ended = True
                break
            if options.loop_s is not None and tc[j] - t_start > options.loop_s:
                ended = True
                break
            target = wall0 + (float(tc[j]) - t_start) / options.rate
            delay = target - time.perf_counter()
            if delay > 0:
                stop.wait(delay)
            else:
                res.late_ms_max = max(res.late_ms_max, -delay * 1e3)
            ev = cursor.take_until(float(tc[j]))
            for i0 in range(0, ev.shape[0], MAX_EVENTS):  # (one packet unless the IMU has a gap: the codec's limit)
                seq_ev += 1
                put_events(event_packet(ev[i0 : i0 + MAX_EVENTS], seq_ev, time.time_ns(), imu_seq=seq_imu))
            res.events += int(ev.shape[0])
            seq_imu += 1
            put_imu(imu_batch(imu_k[j : j + 1], seq_imu, time.time_ns(), events_seq=seq_ev))
            res.imu += 1
            t_sent = float(tc[j])
            if gt_k is not None:
                n = int(np.searchsorted(gt_k["t"], tc[j], side="right"))
                if n - gt_i >= options.truth_every or (j == n_imu - 1 and n > gt_i):
                    seq_gt += 1
                    put_truth(truth_batch(gt_k[gt_i:n], seq_gt, time.time_ns()))
                    res.truth += n - gt_i
                    gt_i = n
                    t_gt_sent = float(gt_k["t"][n - 1])
            now = time.monotonic()
            if now - last_hb > 1.0:
                last_hb = now
                counters = {"events": res.events, "imu": res.imu, "late_ms_max": res.late_ms_max,
                            "passes": res.passes}
                for io in (local_io, link_io):
                    if io is not None:
                        io.heartbeat("running", t_sent, counters)
        if ended:
            break
        # events after the pass's last IMU sample (a recording with no IMU): the last packets
        ev = cursor.take_until(np.inf)
        if ev.shape[0] and not stop.is_set():
            for i0 in range(0, ev.shape[0], MAX_EVENTS):
                seq_ev += 1
                put_events(event_packet(ev[i0 : i0 + MAX_EVENTS], seq_ev, time.time_ns(), imu_seq=seq_imu))
            res.events += int(ev.shape[0])
    res.wall_s = time.perf_counter() - wall0
    counters = {"events": res.events, "imu": res.imu, "late_ms_max": res.late_ms_max, "passes": res.passes}
    for io in (local_io, link_io):
        if io is not None:
            io.heartbeat("done", t_sent, counters)
    return res


@dataclass
class RoverPlayResult:
    rover_imu: int = 0
    wall_s: float = 0.0
    late_ms_max: float = 0.0
    stopped: bool = False


def play_start_time(rec: Recording) -> float:
    """The camera time a replay of ``rec`` starts at (both players'): the earlier of the first event
    and the first UAV IMU sample."""
    t_first, _ = rec.duration_s()
    imu = rec.imu()
    return min(t_first, float(imu["t"][0]) + rec.rig.camera_imu.time_offset_s) if imu.shape[0] else t_first


def play_rover(rec: Recording, io, keys: Keys, options: PlayOptions, stop: threading.Event, seen: dict,
               on_start=None, clock_offset_s: float = 0.0) -> RoverPlayResult:
    """Replay the rover IMU of ``rec`` on ``keys.rover_imu`` (see the module docstring).

    ``clock_offset_s`` (``--clock-offset-s``): the rover computer's clock runs this far ahead of the
    recording's -- its samples' times and stamps are shifted by it (pacing unchanged), as a rover whose
    clock disagrees with the UAV's would stamp them; the back end's clock sync is to find it (a test
    and demo hook; give the back end the same ``--clock-offset-s``).

    ``io``: a :class:`messages.transport.NodeIO` on the rover's bus; ``seen``: liveliness state kept by the
    caller (``options.wait_for`` roles are waited for). Raises ValueError when the recording has no rover
    IMU or its rig no ``[rover_imu]`` table."""
    rover = rec.rover_imu() if hasattr(rec, "rover_imu") else None
    if rover is None or rec.rig.rover_imu is None:
        raise ValueError(f"play --role rover: {rec.path} has no rover IMU (rover_imu.txt and the rig's [rover_imu])")
    res = RoverPlayResult()
    shift_ns = int(round(float(clock_offset_s) * 1e9))
    t_cam = rover["t"] + rec.rig.rover_imu.time_offset_s
    t_start = play_start_time(rec)
    put = io.publisher("rover_imu", keys.rover_imu)
    if options.wait_for and not wait_for_roles(seen, options.wait_for, options.wait_s, stop):
        log.warning("play: %s not all alive after %.0f s; starting anyway", ",".join(options.wait_for), options.wait_s)
    t_end = time.monotonic() + options.wait_s
    while options.wait_for and not io.matching["rover_imu"]() and time.monotonic() < t_end and not stop.is_set():
        stop.wait(0.02)  # the token can come before the subscriber is known here
    if on_start is not None:
        on_start()
    wall0 = time.perf_counter()
    last_hb, t_sent = 0.0, float(t_cam[0]) if t_cam.shape[0] else t_start
    for j in range(rover.shape[0]):
        if stop.is_set():
            res.stopped = True
            break
        delay = wall0 + (float(t_cam[j]) - t_start) / options.rate - time.perf_counter()
        if delay > 0:
            stop.wait(delay)
        else:
            res.late_ms_max = max(res.late_ms_max, -delay * 1e3)
        row = rover[j : j + 1]
        if shift_ns:
            row = row.copy()
            row["t"] += clock_offset_s
        put(rover_imu_batch(row, j + 1, time.time_ns() + shift_ns))
        res.rover_imu += 1
        t_sent = float(t_cam[j])
        now = time.monotonic()
        if now - last_hb > 1.0:
            last_hb = now
            io.heartbeat("running", t_sent, {"rover_imu": res.rover_imu, "late_ms_max": res.late_ms_max})
    res.wall_s = time.perf_counter() - wall0
    io.heartbeat("done", t_sent, {"rover_imu": res.rover_imu, "late_ms_max": res.late_ms_max})
    return res
