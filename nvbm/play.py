"""``nvbm play``: the sensor source -- a recording replayed at real time x ``rate`` over Zenoh.

Events and IMU are published on the UAV's *local* session (``events`` never crosses a vehicle
link: the local session listens/connects on this host only), merged on the camera clock exactly
as the offline runner feeds them: every event with ``t <= t_camera`` of an IMU sample is published
(one packet) before that sample. Ground truth, when the recording has it, goes on the *link*
session (``truth/<uav>``), in batches of 10 samples, as the time it describes is reached.

Pacing: the IMU sample at camera time ``t`` is published at wall time ``t0 + (t - t_first)/rate``.
IMU samples are published up to ``tail_s`` past the last event (the runner's rule), then a
heartbeat with state ``done``.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from nvbm.messages.events import EVENT_DTYPE
from nvbm.messages.keys import Keys
from nvbm.messages.recording import Recording
from nvbm.messages.wire import MAX_EVENTS, event_packet, imu_batch, truth_batch

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlayOptions:
    rate: float = 1.0
    tail_s: float = 0.01  # IMU past the last event (the front end's window, as in the runner)
    truth_every: int = 10  # ground-truth samples per message
    batch_events: int = 100_000
    wait_for: tuple[str, ...] = ("frontend",)  # roles to wait for before starting
    wait_s: float = 180.0  # a front end's first start compiles its kernels (about a minute)

    def __post_init__(self) -> None:
        if not self.rate > 0:
            raise ValueError(f"PlayOptions.rate must be > 0, got {self.rate}")


@dataclass
class PlayResult:
    events: int = 0
    imu: int = 0
    truth: int = 0
    wall_s: float = 0.0
    late_ms_max: float = 0.0  # how far behind schedule the player fell (ms)
    stopped: bool = False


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
    put_events = local_io.publisher("events", keys.events)  # express like imu: the order must hold
    put_imu = local_io.publisher("imu", keys.imu)
    if options.wait_for and not wait_for_roles(seen, options.wait_for, options.wait_s, stop):
        log.warning("play: %s not all alive after %.0f s; starting anyway", ",".join(options.wait_for), options.wait_s)
    t_end = time.monotonic() + options.wait_s
    while not (local_io.matching["events"]() and local_io.matching["imu"]()) and time.monotonic() < t_end:
        stop.wait(0.02)  # the token can come before the subscribers are known here
    put_truth = link_io.publisher("truth", keys.truth, drop=True, priority="data_low") if link_io is not None else None
    imu = rec.imu()
    offset = rec.rig.camera_imu.time_offset_s
    t_cam = imu["t"] + offset
    t_first, t_last = rec.duration_s()
    gt = rec.groundtruth() if put_truth is not None else None
    n_imu = int(np.searchsorted(t_cam, t_last + options.tail_s, side="right"))
    cursor = _EventCursor(rec.events(batch_events=options.batch_events))
    t_start = min(t_first, float(t_cam[0])) if n_imu else t_first
    if on_start is not None:
        on_start()
    wall0 = time.perf_counter()
    seq_ev = seq_imu = seq_gt = 0
    gt_k = 0
    last_hb = 0.0
    for j in range(n_imu):
        if stop.is_set():
            res.stopped = True
            break
        target = wall0 + (float(t_cam[j]) - t_start) / options.rate
        delay = target - time.perf_counter()
        if delay > 0:
            stop.wait(delay)
        else:
            res.late_ms_max = max(res.late_ms_max, -delay * 1e3)
        ev = cursor.take_until(float(t_cam[j]))
        for k in range(0, ev.shape[0], MAX_EVENTS):  # (one packet unless the IMU has a gap: the codec's limit)
            seq_ev += 1
            put_events(event_packet(ev[k : k + MAX_EVENTS], seq_ev, time.time_ns(), imu_seq=seq_imu))
        res.events += int(ev.shape[0])
        seq_imu += 1
        put_imu(imu_batch(imu[j : j + 1], seq_imu, time.time_ns(), events_seq=seq_ev))
        res.imu += 1
        if gt is not None:
            k = int(np.searchsorted(gt["t"], t_cam[j], side="right"))
            if k - gt_k >= options.truth_every or (j == n_imu - 1 and k > gt_k):
                seq_gt += 1
                put_truth(truth_batch(gt[gt_k:k], seq_gt, time.time_ns()))
                res.truth += k - gt_k
                gt_k = k
        now = time.monotonic()
        if now - last_hb > 1.0:
            last_hb = now
            counters = {"events": res.events, "imu": res.imu, "late_ms_max": res.late_ms_max}
            for io in (local_io, link_io):
                if io is not None:
                    io.heartbeat("running", float(t_cam[j]), counters)
    # events after the last IMU sample (a recording with no IMU): the last packets
    ev = cursor.take_until(np.inf)
    if ev.shape[0] and not stop.is_set():
        for k in range(0, ev.shape[0], MAX_EVENTS):
            seq_ev += 1
            put_events(event_packet(ev[k : k + MAX_EVENTS], seq_ev, time.time_ns(), imu_seq=seq_imu))
        res.events += int(ev.shape[0])
    res.wall_s = time.perf_counter() - wall0
    counters = {"events": res.events, "imu": res.imu, "late_ms_max": res.late_ms_max}
    for io in (local_io, link_io):
        if io is not None:
            io.heartbeat("done", float(t_cam[n_imu - 1]) if n_imu else t_last, counters)
    return res
