"""``python -m nvbm.frontend.livechild --source SPEC --rig RIG --local ENDPOINT ...``: the live reader process.

Started and restarted by :class:`~nvbm.frontend.livesource.SourceSupervisor` in ``nvbm frontend
--source`` (see :mod:`nvbm.frontend.livesource` for the design). One run is one connection: open the
local bus and wait for the front end's subscribers, open the source (a DV camera or DV network
streams), then read, order (:class:`~nvbm.frontend.livesource.Merger`) and publish events and IMU as
``nvbm play`` does until the source stops -- ``isRunning()`` false, or a stream silent for
``--stall-s`` -- or SIGTERM/SIGINT. It then says why on its stdout (``{"source_exit": ...}``) and
exits with one of :data:`~nvbm.frontend.livesource.EXIT_REASONS`' codes; the supervisor decides
what follows. ``--record DIR``: this connection's raw input also goes to ``DIR/part-NNN``
(:class:`~nvbm.frontend.liverecord.LiveRecorder`).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
import threading
import time
from pathlib import Path

from nvbm.messages.errors import NvbmError

from .livesource import (EXIT_CONNECT, EXIT_ENDED, EXIT_ERROR, EXIT_NO_CAMERA, EXIT_REASONS, EXIT_STOPPED, EXIT_WRONG,
                         LiveRecorder, Merger, SourceError, SourceSpec, check_camera, events_from_dv, imu_from_dv,
                         parse_source)

log = logging.getLogger("nvbm.frontend.livechild")


class _Exit(Exception):
    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code, self.message = code, message


def say(kind: str, body: dict) -> None:
    """One JSON line on stdout for the supervisor."""
    sys.stdout.write(json.dumps({kind: body}, default=str) + "\n")
    sys.stdout.flush()


def _type_of(reader) -> str:
    try:
        return str(reader.getStreamDefinition().mTypeIdentifier)
    except Exception:
        return "an unknown type"


def _check_size(reader, rig, where: str) -> None:
    size = tuple(reader.getEventResolution() or ())
    cam = rig.camera
    if size and size != (cam.width, cam.height):
        raise _Exit(EXIT_WRONG, f"{where}: the event stream is {size[0]}x{size[1]} but the rig's camera is "
                                f"{cam.width}x{cam.height} ({rig.source}); expected the rig of this camera")


class NetInput:
    """DV network streams: events on ``spec.port``, the IMU on ``spec.imu_port`` (one stream per connection)."""

    def __init__(self, spec: SourceSpec, rig):
        import dv_processing as dv

        def connect(port: int, want: str, available: str):
            where = f"{spec.host}:{port}"
            try:
                r = dv.io.NetworkReader(spec.host, port)
            except RuntimeError as exc:
                raise _Exit(EXIT_CONNECT, f"{where}: {str(exc).split(' [', 1)[0]} (is DV's network output running "
                                          "there?)") from None
            if not getattr(r, available)():
                raise _Exit(EXIT_WRONG, f"{where}: carries a stream of type {_type_of(r)}; expected {want} there")
            return r

        self.where = spec.text()
        self.events = connect(spec.port, "events (EVTS)", "isEventStreamAvailable")
        _check_size(self.events, rig, f"{spec.host}:{spec.port}")
        self.imu = connect(spec.imu_port, "IMU samples (IMUS)", "isImuStreamAvailable") if spec.imu_port else None
        self.camera = self.events.getCameraName()

    def poll(self):
        return self.events.getNextEventBatch(), (self.imu.getNextImuBatch() if self.imu is not None else None)

    def running(self) -> bool:
        return bool(self.events.isRunning() and (self.imu is None or self.imu.isRunning()))


class CameraInput:
    """A DV camera on USB (dv-processing's camera capture): its events and its own IMU."""

    def __init__(self, spec: SourceSpec, rig):
        import dv_processing as dv

        try:
            serial = check_camera(spec)
        except SourceError as exc:
            raise _Exit(EXIT_NO_CAMERA, str(exc)) from None
        try:
            self.cam = dv.io.camera.open(serial)
        except RuntimeError as exc:
            raise _Exit(EXIT_CONNECT, f"camera {serial}: cannot be opened ({exc})") from None
        self.where = spec.text()
        if not self.cam.isEventStreamAvailable():
            raise _Exit(EXIT_WRONG, f"camera {serial}: gives no events (a frame-only camera?); expected an event camera")
        _check_size(self.cam, rig, f"camera {serial}")
        self.imu = self.cam.isImuStreamAvailable()
        if not self.imu:
            raise _Exit(EXIT_WRONG, f"camera {serial}: has no IMU stream; expected a DVXplorer / DAVIS with its IMU")
        self.camera = f"{self.cam.getCameraName()}"

    def poll(self):
        return self.cam.getNextEventBatch(), self.cam.getNextImuBatch()

    def running(self) -> bool:
        return bool(self.cam.isRunning())


def open_input(spec: SourceSpec, rig):
    return CameraInput(spec, rig) if spec.kind == "dv" else NetInput(spec, rig)


class Publisher:
    """Events and IMU on the local bus with ``nvbm play``'s packets and order references; sequence
    numbers from ``base`` (0 in a reference: nothing of that stream yet in this connection)."""

    def __init__(self, io, keys, base: int):
        from nvbm.messages.wire import MAX_EVENTS, event_packet, imu_batch

        self._ev, self._imu = io.publisher("events", keys.events), io.publisher("imu", keys.imu)
        self._event_packet, self._imu_batch, self._max = event_packet, imu_batch, MAX_EVENTS
        self.base = base
        self.n_ev = self.n_imu = 0  # packets / samples sent
        self.events = 0

    def _ref(self, n: int) -> int:
        return self.base + n if n else 0

    def put(self, kind: str, data) -> None:
        if kind == "events":
            for i0 in range(0, data.shape[0], self._max):
                self.n_ev += 1
                self._ev(self._event_packet(data[i0 : i0 + self._max], self.base + self.n_ev, time.time_ns(),
                                            imu_seq=self._ref(self.n_imu)))
            self.events += int(data.shape[0])
        else:
            self.n_imu += 1
            self._imu(self._imu_batch(data, self.base + self.n_imu, time.time_ns(), events_seq=self._ref(self.n_ev)))


def pump(inp, spec: SourceSpec, rig, pub: Publisher, stop: threading.Event, stall_s: float,
         recorder: LiveRecorder | None = None, idle_s: float = 0.002) -> int:
    """Read, order and publish until the source stops (raises :class:`_Exit`) or ``stop`` is set (returns)."""
    merger = Merger(rig.camera_imu.time_offset_s, with_imu=spec.has_imu)
    now = time.monotonic()
    last = {"events": now, **({"imu": now} if spec.has_imu else {})}
    t_stats = now
    try:
        return _pump(inp, merger, pub, stop, stall_s, recorder, idle_s, last, t_stats)
    finally:
        say("source_stats", {"events": pub.events, "imu": pub.n_imu, "imu_held_out": merger.held_out})


def _pump(inp, merger, pub, stop, stall_s, recorder, idle_s, last, t_stats) -> int:
    ended = False
    while not stop.is_set():
        got = False
        for _ in range(64):  # what the reader holds, before ordering and publishing (bounded: keep publishing)
            ev_b, imu_b = inp.poll()
            now = time.monotonic()
            more = False
            if ev_b is not None and ev_b.size():
                ev = events_from_dv(ev_b.numpy())
                merger.push_events(ev)
                if recorder is not None:
                    recorder.write_events(ev)
                last["events"] = now
                more = True
            if imu_b is not None and len(imu_b):
                imu = imu_from_dv(imu_b)
                merger.push_imu(imu, now)
                if recorder is not None:
                    recorder.write_imu(imu)
                last["imu"] = now
                more = True
            if not more:
                break
            got = True
        for kind, data in merger.pop(now):
            pub.put(kind, data)
        if now - t_stats >= 0.5:
            t_stats = now
            say("source_stats", {"events": pub.events, "imu": pub.n_imu, "imu_held_out": merger.held_out})
        if got:
            continue
        if not inp.running():
            if not ended:  # what the reader's thread still parses after the end: one more round
                ended = True
                stop.wait(0.2)
                continue
            for kind, data in merger.pop(math.inf):  # what the stream sent before it ended goes out
                pub.put(kind, data)
            raise _Exit(EXIT_ENDED, f"{inp.where}: the stream stopped (isRunning() is false)")
        silent = [k for k, t in last.items() if now - t > stall_s]
        if silent:
            raise _Exit(EXIT_ENDED, f"{inp.where}: no {' or '.join(silent)} for {stall_s:g} s (the stream stalled)")
        stop.wait(idle_s)
    return EXIT_STOPPED


def run(a: argparse.Namespace, stop: threading.Event) -> int:
    from nvbm.messages.keys import Keys
    from nvbm.messages.rig import load_rig
    from nvbm.messages.transport import NodeIO, SessionOptions, make_config, open_session

    spec = parse_source(a.source)
    rig = load_rig(a.rig)
    keys = Keys(a.prefix, a.uav, a.rover)
    cfg = make_config(None, SessionOptions(mode="peer", listen=(), connect=(a.local,)))
    with open_session(cfg) as ls:
        io = NodeIO(ls, keys, "play", f"{a.uav}-{spec.kind}", bus="local")
        pub = Publisher(io, keys, a.seq_base)
        need = ("events", "imu") if spec.has_imu else ("events",)
        while not stop.is_set() and not all(io.matching[s]() for s in need):
            stop.wait(0.02)  # the front end's subscribers (it starts this process once they exist)
        if stop.is_set():
            return EXIT_STOPPED
        inp = open_input(spec, rig)
        say("source_connected", {"source": spec.text(), "camera": inp.camera, "seq_base": a.seq_base})
        recorder = LiveRecorder(a.record, rig) if a.record is not None else None
        try:
            return pump(inp, spec, rig, pub, stop, a.stall_s, recorder)
        finally:
            if recorder is not None:
                parts = recorder.close()
                say("source_recorded", {"parts": [str(p) for p in parts], "events": recorder.events,
                                        "imu": recorder.imu, "dropped": recorder.dropped})
            io.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m nvbm.frontend.livechild")
    p.add_argument("--source", required=True)
    p.add_argument("--rig", type=Path, required=True)
    p.add_argument("--local", required=True)
    p.add_argument("--seq-base", type=int, default=0)
    p.add_argument("--prefix", default="nvbm")
    p.add_argument("--uav", default="uav")
    p.add_argument("--rover", default="rover")
    p.add_argument("--stall-s", type=float, default=2.0)
    p.add_argument("--record", type=Path, default=None)
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        code = run(a, stop)
        if code == EXIT_STOPPED:
            say("source_exit", {"reason": EXIT_REASONS[code], "message": "stopped by the front end"})
        return code
    except _Exit as e:
        say("source_exit", {"reason": EXIT_REASONS[e.code], "message": e.message})
        return e.code
    except NvbmError as e:
        say("source_exit", {"reason": EXIT_REASONS[EXIT_ERROR], "message": str(e)})
        return EXIT_ERROR
    except Exception as e:  # the supervisor restarts this process; say what happened
        log.exception("source reader failed")
        say("source_exit", {"reason": EXIT_REASONS[EXIT_ERROR], "message": f"{type(e).__name__}: {e}"})
        return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
