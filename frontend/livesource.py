"""Live event input for ``nvbm frontend --source``: a DV camera or DV network streams, read in a child process.

Sources (:func:`parse_source`):

- ``dv`` / ``dv:SERIAL``: a DVXplorer / DAVIS on USB through dv-processing's camera capture
  (``dv.io.camera``): its events and its own IMU. :func:`check_camera` runs ``discover()`` first, so
  that a missing camera is one clear error before the node starts.
- ``dvnet://HOST:PORT[?imu=PORT]``: DV's network streams (DV's "Network TCP server" output modules,
  or any ``dv.io.NetworkWriter``). dv-processing carries one stream per connection: the events on
  ``PORT``, the IMU on ``?imu=PORT``. Without ``?imu=`` only events are read: the IMU must then come
  from another driver publishing ``imu`` on the front end's local bus (an external IMU).

The reader runs in a child process (:mod:`nvbm.frontend.livechild`): dv-processing is C++, and a
stream of an unexpected type or a USB fault can abort the whole process; the front end must outlive
that. The child publishes the events and IMU on the front end's own local Zenoh bus exactly as
``nvbm play`` does (the same keys, packets and ``events_seq`` / ``imu_seq`` ordering), so the rest of
the node is unchanged: its input boundary (the stream clock, the ordering), its warm-up and its
counters treat a camera as they treat a replay. (A pipe or shared memory would save one loopback hop,
tens of microseconds a packet, but would need a second input path in the node.) The child reports
its state as JSON lines on its stdout to :class:`SourceSupervisor` in the front end, which restarts it
with back-off when it exits -- a camera unplugged, a stream that stopped (``isRunning()`` false or no
data for ``stall_s``), a connection refused, a stream of the wrong type -- and puts the state in the
front end's status (``source.connected``, ``source.reconnects``, ...; :meth:`SourceSupervisor.counters`).
Each child's sequence numbers start at ``generation * SEQ_STRIDE``, so the node's per-stream order
goes on across restarts.

Clocks and units. DV timestamps are integer microseconds on the camera's clock; they become seconds
unchanged (``t = us * 1e-6``), as the AEDAT4 reader (:mod:`nvbm.messages.formats.aedat4`) reads DV
files: events on the camera clock, the recording format's convention. IMU samples are published as
the IMU clock (``IMU_DTYPE``), and the node maps them to the camera clock with the rig's
``t_camera = t_imu + camera_imu.time_offset_s`` as it does for every source. A DV camera's own IMU is
stamped on the camera's clock, so its rig should say ``time_offset_s = 0`` (or a calibrated latency of
a few ms, e.g. Kalibr's): :func:`clock_note` warns otherwise. An external IMU keeps its calibrated
``time_offset_s``. DV's accelerometer is in g and its gyroscope in deg/s: converted to m/s^2 with
:data:`~nvbm.messages.formats.aedat4.DV_G_MS2` (dv-processing's own factor) and to rad/s.

Axes. The IMU's axes are taken as they come: the rig's body frame B *is* the frame the IMU reports
in, and ``camera_imu.R_CB`` / ``t_CB`` map it to the camera frame C (OpenCV: x right, y down, z
forward). No axis remapping is applied; the rig of a DV camera must therefore come from a
camera-IMU calibration of that camera with its own IMU as dv-processing delivers it (Kalibr's
``T_cam_imu`` gives ``R_CB``, ``t_CB``), not from a data sheet's nominal axes.

``--record DIR``: the raw input is kept on the UAV (:mod:`nvbm.frontend.liverecord`).
"""

from __future__ import annotations

import json
import logging
import math
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence
from urllib.parse import parse_qs, urlsplit

import numpy as np

from nvbm.messages.errors import NvbmError
from nvbm.messages.events import EVENT_DTYPE, IMU_DTYPE

from .liverecord import LiveRecorder, check_record_dir  # noqa: F401  (the --record parts, re-exported)

log = logging.getLogger(__name__)

__all__ = ["SourceSpec", "SourceError", "parse_source", "check_camera", "events_from_dv", "imu_from_dv",
           "imu_to_dv_units", "Merger", "SourceSupervisor", "LiveRecorder", "clock_note", "SEQ_STRIDE",
           "EXIT_REASONS"]

#: Sequence numbers of child generation ``k`` start at ``k * SEQ_STRIDE`` (the node's order goes on).
SEQ_STRIDE = 1_000_000_000

#: The child's exit codes and what they mean (its last stdout line says more).
EXIT_STOPPED, EXIT_CONNECT, EXIT_ENDED, EXIT_WRONG, EXIT_NO_CAMERA, EXIT_ERROR = 0, 3, 4, 5, 6, 7
EXIT_REASONS = {EXIT_STOPPED: "stopped", EXIT_CONNECT: "could not connect", EXIT_ENDED: "the stream stopped",
                EXIT_WRONG: "a stream of the wrong type or size", EXIT_NO_CAMERA: "no camera",
                EXIT_ERROR: "an error in the reader"}

#: What ``--source dv`` looks for (dv-processing's camera capture: iniVation USB cameras).
DV_CAMERAS = "an iniVation USB camera (DVXplorer, DVXplorer Mini/S, DAVIS346/240, DVS128) through dv-processing"


class SourceError(NvbmError):
    """A ``--source`` that cannot be used: malformed, or a camera that is not there."""


@dataclass(frozen=True)
class SourceSpec:
    """A parsed ``--source``: ``kind`` ``"dv"`` (``serial`` or None: the first camera) or ``"dvnet"``
    (``host``, ``port`` of the events, ``imu_port`` or None: no IMU from DV)."""

    kind: str
    serial: str | None = None
    host: str | None = None
    port: int | None = None
    imu_port: int | None = None

    def text(self) -> str:
        """The ``--source`` text of this spec (what the child process is given)."""
        if self.kind == "dv":
            return "dv" if self.serial is None else f"dv:{self.serial}"
        q = "" if self.imu_port is None else f"?imu={self.imu_port}"
        host = f"[{self.host}]" if ":" in (self.host or "") else self.host
        return f"dvnet://{host}:{self.port}{q}"

    @property
    def has_imu(self) -> bool:
        return self.kind == "dv" or self.imu_port is not None


def _port(text: str, what: str, source: str) -> int:
    try:
        p = int(text)
    except (TypeError, ValueError):
        p = -1
    if not 1 <= p <= 65535:
        raise SourceError(f"--source {source!r}: {what} {text!r} is not a port; expected an integer 1-65535")
    return p


def parse_source(text: str) -> SourceSpec:
    """``dv``, ``dv:SERIAL`` or ``dvnet://HOST:PORT[?imu=PORT]`` -> :class:`SourceSpec`.

    Raises:
        SourceError: anything else, naming the part that is wrong and the forms expected.
    """
    forms = "expected dv, dv:SERIAL or dvnet://HOST:PORT[?imu=PORT]"
    if not isinstance(text, str) or not text.strip():
        raise SourceError(f"--source {text!r}: empty; {forms}")
    s = text.strip()
    if s == "dv":
        return SourceSpec("dv")
    if s.startswith("dv:") and not s.startswith("dv://"):
        serial = s[3:]
        if not serial or any(c.isspace() for c in serial):
            raise SourceError(f"--source {text!r}: the serial after dv: is empty or has spaces; {forms}")
        return SourceSpec("dv", serial=serial)
    if s.startswith("dvnet://"):
        u = urlsplit(s)
        host = u.hostname
        if not host:
            raise SourceError(f"--source {text!r}: no host; {forms}")
        port_text = u.netloc.rsplit("]", 1)[-1].rpartition(":")[2] if ":" in u.netloc.rsplit("]", 1)[-1] else ""
        if not port_text:
            raise SourceError(f"--source {text!r}: no port after the host; {forms}")
        port = _port(port_text, "the events port", text)
        if u.path not in ("", "/"):
            raise SourceError(f"--source {text!r}: unexpected path {u.path!r}; {forms}")
        q = parse_qs(u.query, keep_blank_values=True, strict_parsing=False)
        unknown = sorted(set(q) - {"imu"})
        if unknown or (u.query and not q):
            raise SourceError(f"--source {text!r}: unknown query {u.query!r}; {forms} (imu is the only option)")
        imu = None
        if "imu" in q:
            if len(q["imu"]) != 1:
                raise SourceError(f"--source {text!r}: imu given {len(q['imu'])} times; {forms}")
            imu = _port(q["imu"][0], "the imu port", text)
            if imu == port:
                raise SourceError(f"--source {text!r}: the imu port is the events port; dv-processing carries one "
                                  "stream per connection, so the IMU needs a port of its own")
        return SourceSpec("dvnet", host=host, port=port, imu_port=imu)
    raise SourceError(f"--source {text!r}: unknown source; {forms}")


def check_camera(spec: SourceSpec, discover: Callable[[], Sequence] | None = None) -> str:
    """The serial number of the camera ``spec`` (kind ``dv``) will open, from dv-processing's
    ``dv.io.camera.discover()`` (``discover`` replaces it in tests).

    Raises:
        SourceError: no camera at all, or none with ``spec.serial`` (naming what was looked for and
            what was found).
    """
    if discover is None:
        import dv_processing as dv

        discover = dv.io.camera.discover
    found = list(discover())
    serials = [str(getattr(d, "serialNumber", d)) for d in found]
    names = [f"{getattr(d, 'cameraModel', '?')} {s}" for d, s in zip(found, serials)]
    if not found:
        raise SourceError(f"--source {spec.text()}: no camera found; looked for {DV_CAMERAS} (discover() lists none: "
                          "is it plugged in, powered, and readable by this user -- the udev rules of "
                          "iniVation's dv-runtime / libcaer?)")
    if spec.serial is None:
        return serials[0]
    if spec.serial not in serials:
        raise SourceError(f"--source {spec.text()}: no camera with serial {spec.serial!r}; looked for {DV_CAMERAS} "
                          f"and found {', '.join(names)}")
    return spec.serial


def clock_note(spec: SourceSpec, time_offset_s: float, limit_s: float = 0.01) -> str | None:
    """A warning when a DV camera's own IMU is used with a rig whose ``time_offset_s`` is far from 0
    (that IMU is stamped on the camera's clock), else None."""
    if spec.kind == "dv" and abs(time_offset_s) > limit_s:
        return (f"--source {spec.text()}: the rig's camera_imu.time_offset_s is {time_offset_s:g} s, but a DV "
                "camera's own IMU is stamped on the camera's clock (expected 0, or a calibrated latency of a few ms); "
                "the offset is applied as given")
    return None


# ----------------------------------------------------------------------------- units


#: The fields of dv-processing's ``EventStore.numpy()``.
DV_EVENT_FIELDS = ("timestamp", "x", "y", "polarity")


def events_from_dv(arr: np.ndarray) -> np.ndarray:
    """``EVENT_DTYPE`` events (seconds, camera clock) from dv-processing's ``EventStore.numpy()``
    (``timestamp`` int64 microseconds, ``x``, ``y`` int16, ``polarity`` uint8/bool)."""
    ev = np.empty(arr.shape[0], EVENT_DTYPE)
    ev["t"] = arr["timestamp"].astype(np.float64) * 1e-6
    ev["x"], ev["y"], ev["p"] = arr["x"], arr["y"], arr["polarity"].astype(np.uint8)
    return ev


def imu_from_dv(samples) -> np.ndarray:
    """``IMU_DTYPE`` rows (seconds; m/s^2; rad/s; axes as the IMU reports them, the rig's B) from a
    sequence of dv-processing ``IMU`` samples (``timestamp`` us, ``accelerometerX..Z`` g,
    ``gyroscopeX..Z`` deg/s)."""
    from nvbm.messages.formats.aedat4 import DV_G_MS2

    rows = [(s.timestamp, s.accelerometerX, s.accelerometerY, s.accelerometerZ, s.gyroscopeX, s.gyroscopeY,
             s.gyroscopeZ) for s in samples]
    a = np.asarray(rows, dtype=np.float64).reshape(-1, 7)
    out = np.empty(a.shape[0], IMU_DTYPE)
    out["t"] = a[:, 0] * 1e-6
    for i, k in enumerate(("ax", "ay", "az")):
        out[k] = a[:, 1 + i] * DV_G_MS2
    for i, k in enumerate(("gx", "gy", "gz")):
        out[k] = np.radians(a[:, 4 + i])
    return out


def imu_to_dv_units(imu: np.ndarray) -> np.ndarray:
    """(N, 7) ``timestamp us, accel g, gyro deg/s`` of ``IMU_DTYPE`` rows: the inverse of
    :func:`imu_from_dv` (what a DV writer is given)."""
    from nvbm.messages.formats.aedat4 import DV_G_MS2

    out = np.empty((imu.shape[0], 7))
    out[:, 0] = np.rint(imu["t"] * 1e6)
    for i, k in enumerate(("ax", "ay", "az")):
        out[:, 1 + i] = imu[k] / DV_G_MS2
    for i, k in enumerate(("gx", "gy", "gz")):
        out[:, 4 + i] = np.degrees(imu[k])
    return out


# ----------------------------------------------------------------------------- merge order


class Merger:
    """Events and IMU samples from two independent streams, put in ``nvbm play``'s order: every event
    with ``t <= t_camera`` of an IMU sample before that sample (``t_camera = t_imu + offset_s``).

    An IMU sample waits until the event stream has reached its time, or ``hold_s`` (wall clock)
    at most: a quiet or lagging event stream delays the IMU by ``hold_s``, never more. Events that
    come after their sample was released go out with the next one. Without an IMU stream
    (``with_imu`` False) events go out as they come; with one that has stalled, events older than
    ``max_buffer_s`` (camera time) before the newest go out on their own. Pure: the caller gives the
    wall time ``now`` (seconds, monotonic)."""

    def __init__(self, offset_s: float, hold_s: float = 0.03, with_imu: bool = True, max_buffer_s: float = 0.5):
        self.offset_s, self.hold_s, self.with_imu, self.max_buffer_s = offset_s, hold_s, with_imu, max_buffer_s
        self._ev: list[np.ndarray] = []
        self._imu: deque[tuple[np.ndarray, float]] = deque()
        self.t_events = -math.inf  # the newest event time seen (camera clock)
        self.held_out = 0  # IMU samples released by hold_s before the events reached them

    def push_events(self, ev: np.ndarray) -> None:
        if ev.shape[0]:
            self._ev.append(ev)
            self.t_events = max(self.t_events, float(ev["t"][-1]))

    def push_imu(self, imu: np.ndarray, now: float) -> None:
        for j in range(imu.shape[0]):
            self._imu.append((imu[j : j + 1], now))

    def _take(self, t: float) -> np.ndarray | None:
        if not self._ev:
            return None
        ev = self._ev[0] if len(self._ev) == 1 else np.concatenate(self._ev)
        k = int(np.searchsorted(ev["t"], t, side="right"))
        self._ev = [ev[k:]] if k < ev.shape[0] else []
        return ev[:k] if k else None

    def pop(self, now: float) -> list[tuple[str, np.ndarray]]:
        """What may go out now, in order: ``("events", EVENT_DTYPE)`` and ``("imu", one IMU_DTYPE row)``."""
        out: list[tuple[str, np.ndarray]] = []
        while self._imu:
            s, t_arrived = self._imu[0]
            tc = float(s["t"][0]) + self.offset_s
            if self.t_events < tc:
                if now - t_arrived < self.hold_s:
                    break
                self.held_out += 1
            self._imu.popleft()
            ev = self._take(tc)
            if ev is not None:
                out.append(("events", ev))
            out.append(("imu", s))
        if not self.with_imu:
            ev = self._take(math.inf)
        elif not self._imu and self._ev and self.t_events - float(self._ev[0]["t"][0]) > self.max_buffer_s:
            ev = self._take(self.t_events - self.max_buffer_s)
        else:
            ev = None
        if ev is not None:
            out.append(("events", ev))
        return out


# ----------------------------------------------------------------------------- supervision


class SourceSupervisor:
    """Runs the reader's child process, restarts it with back-off, and keeps its state.

    ``argv_for(generation)``: the child's command line (generation 0, 1, ... : one per start). The
    child prints JSON lines on its stdout: ``{"source_connected": {...}}`` once its streams are open,
    ``{"source_stats": {"events": N, "imu": N, ...}}`` now and then, ``{"source_exit": {"reason",
    "message"}}`` before it ends. Whatever the child does -- exits, crashes, hangs up, never starts
    -- the supervisor only logs, waits and starts it again: ``backoff_s`` doubling from its first to
    its second value, back to the first once a child stayed connected ``stable_s``.

    State (:attr:`state`): ``"connecting"`` until the first connection, then ``"connected"`` /
    ``"reconnecting"``; ``reconnects`` counts the connections after the first. ``on_change(status)``
    is called at each change (the front end prints it as a JSON line).
    """

    def __init__(self, argv_for: Callable[[int], list[str]], *, backoff_s: tuple[float, float] = (0.2, 5.0),
                 stable_s: float = 5.0, on_change: Callable[[dict], None] | None = None, env: dict | None = None,
                 stop_timeout_s: float = 5.0):
        self.argv_for = argv_for
        self.backoff_s, self.stable_s, self.on_change, self.env = backoff_s, stable_s, on_change, env
        self.stop_timeout_s = stop_timeout_s
        self.state = "connecting"
        self.reconnects = 0
        self.starts = 0
        self.exits = 0
        self.connections = 0
        self.last_exit: dict | None = None
        self.camera: str | None = None
        self._totals = {"events": 0, "imu": 0}  # over the children that ended
        self._child_stats: dict = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._proc: subprocess.Popen | None = None
        self._thread: threading.Thread | None = None
        self._said: str | None = None  # the last exit message logged (a retry loop logs a repeat once)

    # --------------------------------------------------------------- control
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="dv-source", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the child (SIGTERM, then SIGKILL after ``stop_timeout_s``) and the supervision."""
        self._stop.set()
        with self._lock:
            p = self._proc
        if p is not None and p.poll() is None:
            try:
                p.send_signal(signal.SIGTERM)
                p.wait(timeout=self.stop_timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(timeout=self.stop_timeout_s + 2.0)

    # --------------------------------------------------------------- state
    def counters(self) -> dict[str, float]:
        """For the front end's status heartbeat (numbers only)."""
        with self._lock:
            st = self._child_stats
            return {"source.connected": float(self.state == "connected"), "source.reconnects": self.reconnects,
                    "source.starts": self.starts, "source.exits": self.exits,
                    "source.events": self._totals["events"] + st.get("events", 0),
                    "source.imu": self._totals["imu"] + st.get("imu", 0),
                    "source.imu_held_out": st.get("imu_held_out", 0)}

    def status(self) -> dict:
        """The state with its words (the front end's summary and its ``source`` lines)."""
        with self._lock:
            return {"state": self.state, "reconnects": self.reconnects, "starts": self.starts, "exits": self.exits,
                    "camera": self.camera, "last_exit": self.last_exit}

    def _set(self, **kw) -> None:
        with self._lock:
            changed = any(getattr(self, k) != v for k, v in kw.items())
            for k, v in kw.items():
                setattr(self, k, v)
        if changed and self.on_change is not None:
            try:
                self.on_change(self.status())
            except Exception:
                log.exception("source: the state callback failed")

    # --------------------------------------------------------------- loop
    def _run(self) -> None:
        delay = self.backoff_s[0]
        gen = 0
        while not self._stop.is_set():
            t_connected = None
            try:
                t_connected = self._one(gen)
            except Exception:  # the supervision itself must never end the front end
                log.exception("source: supervising the reader failed; starting it again")
            gen += 1
            if self._stop.is_set():
                break
            if self.state == "connected":
                self._set(state="reconnecting")
            if t_connected is not None and time.monotonic() - t_connected >= self.stable_s:
                delay = self.backoff_s[0]
            self._stop.wait(delay)
            delay = min(delay * 2.0, self.backoff_s[1])

    def _one(self, gen: int) -> float | None:
        """Run child ``gen`` to its end; the monotonic time it connected (None: it never did)."""
        argv = self.argv_for(gen)
        try:
            p = subprocess.Popen(argv, stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, env=self.env, text=True,
                                 bufsize=1)
        except OSError as exc:
            self._exited({"reason": "could not start", "message": f"{argv[0]}: {exc}"})
            return None
        with self._lock:
            self._proc = p
            self.starts += 1
            self._child_stats = {}
        if self._stop.is_set():  # stop() came while it started: it would not see this child
            p.terminate()
        t_connected = None
        last_exit = None
        for line in p.stdout:
            msg = _json_line(line)
            if msg is None:
                continue
            if "source_connected" in msg:
                t_connected = time.monotonic()
                info = msg["source_connected"]
                with self._lock:
                    self.connections += 1
                    reconnect = self.connections > 1
                    if reconnect:
                        self.reconnects += 1
                self._said = None
                log.info("source: connected to %s (%s)%s", info.get("source"), info.get("camera"),
                         f" [reconnect {self.reconnects}]" if reconnect else "")
                self._set(state="connected", camera=info.get("camera"))
            elif "source_stats" in msg:
                with self._lock:
                    self._child_stats = dict(msg["source_stats"])
            elif "source_exit" in msg:
                last_exit = msg["source_exit"]
        rc = p.wait()
        with self._lock:
            self._proc = None
            for k in self._totals:
                self._totals[k] += int(self._child_stats.get(k, 0))
            self._child_stats = {}
        if last_exit is None:
            last_exit = {"reason": EXIT_REASONS.get(rc, f"exit code {rc}" if rc >= 0 else f"signal {-rc}"),
                         "message": "the reader process ended without saying why"}
        last_exit = dict(last_exit, code=rc)
        if not self._stop.is_set():
            self._exited(last_exit)
        return t_connected

    def _exited(self, info: dict) -> None:
        with self._lock:
            self.exits += 1
            self.last_exit = info
        text = f"{info.get('reason')}: {info.get('message')}"
        if text != self._said:
            self._said = text
            log.warning("source: the reader ended (%s); starting it again with back-off", text)


def _json_line(line: str) -> dict | None:
    line = line.strip()
    if not line.startswith("{"):
        return None
    try:
        msg = json.loads(line)
    except ValueError:
        return None
    return msg if isinstance(msg, dict) else None


def child_argv(spec: SourceSpec, *, rig: Path, local: str, generation: int, prefix: str, uav: str, rover: str,
               record: Path | None = None, stall_s: float = 2.0, python: str = sys.executable) -> list[str]:
    """The command line of reader child ``generation`` (:mod:`nvbm.frontend.livechild`)."""
    argv = [python, "-m", "nvbm.frontend.livechild", "--source", spec.text(), "--rig", str(rig), "--local", local,
            "--seq-base", str(generation * SEQ_STRIDE), "--prefix", prefix, "--uav", uav, "--rover", rover,
            "--stall-s", repr(stall_s)]
    if record is not None:
        argv += ["--record", str(record)]
    return argv
