"""The station's Foxglove view: a 3D scene in L, time series and the NVBM pixels, live and recorded.

:class:`FoxgloveView` turns the messages the station receives into Foxglove's well-known message
types, in JSON with JSON schemas -- the encoding of the rest of the station's recording
(:mod:`station.recorder`), so every message is encoded once and its bytes go both to the MCAP and,
with ``nvbm station --foxglove [HOST:]PORT``, to the Foxglove WebSocket server (:class:`LiveServer`,
the ``foxglove-sdk`` package): the live view and the recording carry the same channels, and one
layout (``deploy/foxglove/nvbm-layout.json``, :func:`layout`) shows either.

Channels (frames: ``L`` the rover's landmark frame, ``uav_<source>`` the UAV's body B as each
estimator has it, ``uav_truth``, ``camera`` the camera on the filter's UAV):

- ``/tf`` (``foxglove.FrameTransform``): ``L -> uav_tdkf``, ``L -> uav_smoother``, ``L -> uav_truth``
  at most :data:`TF_HZ` each (camera clock), and the rig's ``uav_<filter> -> camera`` with the scene.
- ``/scene`` (``foxglove.SceneUpdate``, :data:`SCENE_HZ`, wall clock): the rover's LEDs (spheres at the
  rig's landmark positions, green when seen in an NVBM window of the last :data:`SEEN_S`, grey when
  not; a label each) and the camera's frustum (lines in ``camera``).
- ``/camera/calibration`` (``foxglove.CameraCalibration``) and ``/camera/image`` (``foxglove.CompressedImage``,
  a black PNG of the sensor's size: the Image panel's canvas for the annotations), once a second.
- ``/camera/nvbm`` (``foxglove.ImageAnnotations``, at most :data:`ANNOTATION_HZ`): the NVBM pixels of a
  window (circles, with the landmark id) and the newest LTKF tracks (points).
- ``/nvbm/estimator/<source>`` (``nvbm.EstimatorSample``, at most :data:`SERIES_HZ`): latency, compute
  time, landmarks used, status.
- ``/nvbm/error/<source>`` (``nvbm.PositionError``): the position error against the ground truth, one
  sample a truth message per estimator (at the newest truth sample its estimates cover).
- ``/nvbm/rates`` (``nvbm.StationRates``) and ``/nvbm/link_state`` (``nvbm.LinkState``), once a second:
  each stream's rate, and how many nodes of each role are alive.

Without a rig (``--rig``) there are no LEDs, frustum, calibration or canvas; the rest is the same.
The view never stops the station: it runs in the station's message handler at the bounded rates
above, and :class:`LiveServer` only hands bytes to the SDK's server, whose threads send them (a slow
client's oldest messages are dropped; a failing server is logged and left). Live, each received
stream (IMU, tracks, estimates, ...: the recording keeps every message) goes out at most
:data:`LIVE_STREAM_HZ`, and the messages reach the server in batches every :data:`FLUSH_S`.
"""

from __future__ import annotations

import logging
import math
import struct
import time
import zlib
from base64 import b64encode
from typing import Callable

import numpy as np

from nvbm.messages.errors import NvbmError
from nvbm.messages.ratelimit import RateLimitedLog
from nvbm.messages.rotations import quat_xyzw_from_R_3x3
from nvbm.messages.wire import Estimate, NvbmBatch, TrackSet, TruthBatch

# the channels (names, frames, schemas) and the layout live in their own modules; the names the view
# uses are imported here, and the rest of the station and the tests read them from this module too
from .foxglove_layout import FRUSTUM_DEPTH_M, layout, layout_topics  # noqa: F401
from .foxglove_schema import (ANNOTATIONS_TOPIC, CALIBRATION_TOPIC, CAMERA_CALIBRATION, CAMERA_FRAME,  # noqa: F401
                              COMPRESSED_IMAGE, ESTIMATOR_SAMPLE, FRAME_TRANSFORM, IMAGE_ANNOTATIONS, IMAGE_TOPIC,
                              LINK_ROLES, LINK_STATE, LINK_TOPIC, POSITION_ERROR, RATE_STREAMS, RATES_TOPIC,
                              ROOT_FRAME, SCENE_TOPIC, SCENE_UPDATE, STATION_RATES, TF_TOPIC, _COLOR, error_topic,
                              estimator_topic, uav_frame)

log = logging.getLogger(__name__)

TF_HZ = 50.0  # transforms of each frame, camera clock
SCENE_HZ = 5.0  # the LEDs and the frustum, wall clock
CAMERA_EVERY_S = 1.0  # calibration, canvas, rates and link state
ANNOTATION_HZ = 20.0  # NVBM pixels, camera clock
SERIES_HZ = 20.0  # estimator samples, camera clock
ERROR_ROWS = 64  # an estimator's newest rows searched for the time of a truth sample
SEEN_S = 0.5  # an LED counts as seen when an NVBM window of the last this many seconds found it
DEFAULT_HOST = "127.0.0.1"
#: the live view of each received stream (IMU, tracks, estimates, their poses...: the recording keeps
#: every message): at most this many a second, enough for a plot and a quarter of the 200 Hz streams'
#: messages through the server (``bench/station.py --foxglove``)
LIVE_STREAM_HZ = 50.0
FLUSH_S = 0.05  # the live messages go to the server in batches this far apart (wall clock)
MAX_PENDING = 4096  # ... or when this many wait

SEEN_RGBA = (0.1, 0.9, 0.2, 1.0)
UNSEEN_RGBA = (0.55, 0.55, 0.55, 0.6)
FRUSTUM_RGBA = (1.0, 0.8, 0.1, 1.0)
TRACK_RGBA = (0.2, 0.7, 1.0, 1.0)



# ---------------------------------------------------------------- message builders
def _time(ns: int) -> dict:
    return {"sec": int(ns // 1_000_000_000), "nsec": int(ns % 1_000_000_000)}


def _rgba(c) -> dict:
    return dict(zip("rgba", map(float, c)))


def _pose(p=(0.0, 0.0, 0.0), q=(0.0, 0.0, 0.0, 1.0)) -> dict:
    return {"position": dict(zip("xyz", map(float, p))), "orientation": dict(zip("xyzw", map(float, q)))}


def frame_transform(ns: int, parent: str, child: str, p, q_xyzw) -> dict:
    return {"timestamp": _time(ns), "parent_frame_id": parent, "child_frame_id": child,
            "translation": dict(zip("xyz", map(float, p))), "rotation": dict(zip("xyzw", map(float, q_xyzw)))}


def _entity(ns: int, frame: str, eid: str, **prims) -> dict:
    e = {"timestamp": _time(ns), "frame_id": frame, "id": eid, "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": True,
         "metadata": []}
    for k in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        e[k] = prims.get(k, [])
    return e


def _black_png(width: int, height: int) -> bytes:
    """A black 8-bit grey PNG of ``width`` x ``height`` (the Image panel's canvas; ~1 kB)."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    raw = (b"\x00" + bytes(width)) * height
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


_PALETTE = ((0.95, 0.3, 0.3), (0.3, 0.85, 0.3), (0.35, 0.55, 1.0), (1.0, 0.8, 0.2), (0.85, 0.4, 0.95), (0.2, 0.9, 0.9),
            (1.0, 0.55, 0.2), (0.7, 0.7, 0.7))


def landmark_rgba(index: int, alpha: float = 1.0) -> tuple:
    return (*_PALETTE[index % len(_PALETTE)], alpha)


class _Every:
    """True at most once per ``period`` of a clock (the first call is always True)."""

    __slots__ = ("period", "last")

    def __init__(self, period: float):
        self.period, self.last = period, None

    def __call__(self, t: float) -> bool:
        if self.last is not None and self.last <= t < self.last + self.period * (1.0 - 1e-9):
            return False  # (a clock that went back starts afresh)
        self.last = t
        return True


class RigScene:
    """What the scene needs of the rig: landmark ids and positions in L, the camera and ``T_BC``."""

    def __init__(self, rig):
        self.ids = [int(i) for i in rig.landmark_ids]
        self.freqs = [float(f) for f in rig.frequencies_hz]
        self.positions = rig.landmark_positions
        self.index = {lid: k for k, lid in enumerate(self.ids)}
        cam = rig.camera
        self.camera = cam
        T = rig.camera_imu.T_BC
        self.t_BC = T[:3, 3].copy()
        q = quat_xyzw_from_R_3x3(T[:3, :3])
        self.q_BC = (0.0, 0.0, 0.0, 1.0) if q is None else q
        d = FRUSTUM_DEPTH_M
        corners = [((u - cam.cx) / cam.fx * d, (v - cam.cy) / cam.fy * d, d)
                   for u, v in ((0, 0), (cam.width, 0), (cam.width, cam.height), (0, cam.height))]
        pts = []
        for k, c in enumerate(corners):  # apex to each corner, and the far rectangle
            pts += [(0.0, 0.0, 0.0), c, c, corners[(k + 1) % 4]]
        self.frustum_points = [dict(zip("xyz", map(float, p))) for p in pts]
        self.png_b64 = b64encode(_black_png(cam.width, cam.height)).decode()


class FoxgloveView:
    """Derives the Foxglove channels from the station's messages and writes them through ``write``
    (``write(topic, title, schema, log_ns, obj)``: :meth:`station.recorder.McapRecorder.write_json`)."""

    def __init__(self, write: Callable[[str, str, dict, int, dict], None], rig=None):
        self._write = write
        self.scene = RigScene(rig) if rig is not None else None
        self._tf: dict[str, _Every] = {}
        self._series: dict[str, _Every] = {}
        self._scene_every = _Every(1e9 / SCENE_HZ)
        self._slow_every = _Every(CAMERA_EVERY_S * 1e9)
        self._due_ns = -math.inf  # no wall-clock output is due before this (ns)
        self._annot_every = _Every(1.0 / ANNOTATION_HZ)
        self._seen_t: dict[int, float] = {}  # landmark id -> camera time of the newest window that found it
        self._t_nvbm = -math.inf
        self._tracks: TrackSet | None = None
        self._camera_source: str | None = None
        self._log = RateLimitedLog(log)

    # ------------------------------------------------------------ inputs
    def on_message(self, msg, recv_ns: int, state) -> None:
        """One received message (``state``: the station's :class:`~station.live.StationState`, already
        fed it)."""
        try:
            if isinstance(msg, Estimate):
                self._on_estimate(msg, recv_ns, state)
            elif isinstance(msg, TruthBatch):
                self._on_truth(msg, recv_ns, state)
            elif isinstance(msg, NvbmBatch):
                self._on_nvbm(msg, recv_ns)
            elif isinstance(msg, TrackSet):
                self._tracks = msg
            self._periodic(recv_ns, state)
        except Exception as exc:  # a view is never worth the station's recording
            self._log.warning("foxglove", "station: the Foxglove view failed on a %s message (%s)",
                              type(msg).__name__, exc)

    def tick(self, now_ns: int, state) -> None:
        """The wall-clock outputs (scene, rates, link state) when no message arrives (the station's loop)."""
        try:
            self._periodic(now_ns, state)
        except Exception as exc:
            self._log.warning("foxglove", "station: the Foxglove view failed (%s)", exc)

    def _periodic(self, ns: int, state) -> None:
        due = self._due_ns
        if due - 2e9 <= ns < due:  # one comparison a message until the next is due (a clock that went back: see)
            return
        if self._scene_every(ns):
            self._emit_scene(ns)
        if self._slow_every(ns):
            self._emit_slow(ns, state)
        sc, sl = self._scene_every, self._slow_every
        self._due_ns = min(sc.last + sc.period, sl.last + sl.period)

    def _on_estimate(self, msg: Estimate, recv_ns: int, state) -> None:
        src = msg.source
        if self._camera_source is None or (src == "tdkf" and self._camera_source != "tdkf"):
            self._camera_source = src
        tf = self._tf.get(src)
        if tf is None:
            tf = self._tf[src] = _Every(1.0 / TF_HZ)
        if tf(msg.t_s):
            self._write(TF_TOPIC, "foxglove.FrameTransform", FRAME_TRANSFORM, recv_ns,
                        frame_transform(recv_ns, ROOT_FRAME, uav_frame(src), msg.p_LB, msg.q_xyzw))
        se = self._series.get(src)
        if se is None:
            se = self._series[src] = _Every(1.0 / SERIES_HZ)
        if se(msg.t_s):
            self._write(estimator_topic(src), "nvbm.EstimatorSample", ESTIMATOR_SAMPLE, recv_ns,
                        {"t_s": float(msg.t_s), "latency_ms": (recv_ns - msg.origin_stamp_ns) * 1e-6,
                         "to_publish_ms": (msg.stamp_ns - msg.origin_stamp_ns) * 1e-6,
                         "compute_ms": float(msg.compute_ms), "n_landmarks": int(msg.n_landmarks),
                         "status": int(msg.status)})

    def _on_truth(self, msg: TruthBatch, recv_ns: int, state) -> None:
        if not msg.t:
            return
        tf = self._tf.get("truth")
        if tf is None:
            tf = self._tf["truth"] = _Every(1.0 / TF_HZ)
        for t, p, q in zip(msg.t, msg.p, msg.q_xyzw):
            if tf(t):
                self._write(TF_TOPIC, "foxglove.FrameTransform", FRAME_TRANSFORM, recv_ns,
                            frame_transform(recv_ns, ROOT_FRAME, uav_frame("truth"), p, q))
        t_gt = np.asarray(msg.t)
        p_gt = np.asarray(msg.p, dtype=np.float64)
        for name, src in sorted(state.sources.items()):
            last = src.rows.last()
            if last is None:
                continue
            j = int(np.searchsorted(t_gt, float(last["t"]), side="right")) - 1  # the newest truth sample it covers
            if j < 0:
                continue
            rows = src.rows.newest(ERROR_ROWS)
            i = int(np.searchsorted(rows["t"], t_gt[j]))  # rows[i - 1] < t <= rows[i]
            if i >= rows.shape[0] or (i == 0 and rows["t"][0] != t_gt[j]):
                continue  # not covered by the rows in memory
            r1 = rows[i]
            if r1["t"] == t_gt[j] or i == 0:
                p = np.array([r1["px"], r1["py"], r1["pz"]])
            else:
                r0 = rows[i - 1]
                w = (t_gt[j] - r0["t"]) / (r1["t"] - r0["t"])
                p = np.array([r0[k] + w * (r1[k] - r0[k]) for k in ("px", "py", "pz")])
            d = p - p_gt[j]
            self._write(error_topic(name), "nvbm.PositionError", POSITION_ERROR, recv_ns,
                        {"t_s": float(t_gt[j]), "err_m": float(np.linalg.norm(d)), "dx_m": float(d[0]),
                         "dy_m": float(d[1]), "dz_m": float(d[2])})

    def _on_nvbm(self, msg: NvbmBatch, recv_ns: int) -> None:
        self._t_nvbm = msg.t_s
        for lid in msg.landmark_id:
            self._seen_t[int(lid)] = msg.t_s
        if not self._annot_every(msg.t_s):
            return
        ts = _time(recv_ns)
        circles, texts = [], []
        index = self.scene.index if self.scene is not None else {}
        for k, (lid, u, v) in enumerate(zip(msg.landmark_id, msg.u_px, msg.v_px)):
            c = _rgba(landmark_rgba(index.get(int(lid), k)))
            circles.append({"timestamp": ts, "position": {"x": float(u), "y": float(v)}, "diameter": 10.0,
                            "thickness": 2.0, "fill_color": _rgba((0, 0, 0, 0)), "outline_color": c})
            texts.append({"timestamp": ts, "position": {"x": float(u) + 7.0, "y": float(v) - 7.0}, "text": str(int(lid)),
                          "font_size": 12.0, "text_color": c, "background_color": _rgba((0, 0, 0, 0.5))})
        points = []
        tr = self._tracks
        if tr is not None and tr.landmark_id:
            points.append({"timestamp": ts, "type": 1,
                           "points": [{"x": float(u), "y": float(v)} for u, v in zip(tr.u_px, tr.v_px)],
                           "outline_color": _rgba(TRACK_RGBA), "outline_colors": [], "fill_color": _rgba(TRACK_RGBA),
                           "thickness": 4.0})
        self._write(ANNOTATIONS_TOPIC, "foxglove.ImageAnnotations", IMAGE_ANNOTATIONS, recv_ns,
                    {"circles": circles, "points": points, "texts": texts})

    # ------------------------------------------------------------ outputs on the wall clock
    def seen(self) -> set[int]:
        """The landmark ids found by an NVBM window within :data:`SEEN_S` of the newest one."""
        return {lid for lid, t in self._seen_t.items() if t >= self._t_nvbm - SEEN_S}

    def _emit_scene(self, ns: int) -> None:
        sc = self.scene
        if sc is None:
            return
        seen = self.seen()
        spheres, texts = [], []
        for lid, f, p in zip(sc.ids, sc.freqs, sc.positions):
            c = _rgba(SEEN_RGBA if lid in seen else UNSEEN_RGBA)
            spheres.append({"pose": _pose(p), "size": {"x": 0.12, "y": 0.12, "z": 0.12}, "color": c})
            texts.append({"pose": _pose((p[0], p[1], p[2] + 0.15)), "billboard": True, "font_size": 14.0,
                          "scale_invariant": True, "color": c, "text": f"{lid} ({f:g} Hz)"})
        entities = [_entity(ns, ROOT_FRAME, "leds", spheres=spheres, texts=texts)]
        if self._camera_source is not None:
            self._write(TF_TOPIC, "foxglove.FrameTransform", FRAME_TRANSFORM, ns,
                        frame_transform(ns, uav_frame(self._camera_source), CAMERA_FRAME, sc.t_BC, sc.q_BC))
            entities.append(_entity(ns, CAMERA_FRAME, "frustum", lines=[{
                "type": 2, "pose": _pose(), "thickness": 2.0, "scale_invariant": True, "points": sc.frustum_points,
                "color": _rgba(FRUSTUM_RGBA), "colors": [], "indices": []}]))
        self._write(SCENE_TOPIC, "foxglove.SceneUpdate", SCENE_UPDATE, ns, {"deletions": [], "entities": entities})

    def _emit_slow(self, ns: int, state) -> None:
        snap_rates = {}
        now = ns
        for name in RATE_STREAMS:
            s = state.streams.get(name)
            snap_rates[name] = (sum(1 for r in s.recent if r[0] >= now - 2e9) / 2.0) if s is not None else 0.0
        self._write(RATES_TOPIC, "nvbm.StationRates", STATION_RATES, ns, snap_rates)
        nodes = [{"role": r, "name": n, "alive": bool(a)} for (r, n), a in sorted(state.alive.items())]
        counts = {role: sum(1 for d in nodes if d["role"] == role and d["alive"]) for role in LINK_ROLES}
        self._write(LINK_TOPIC, "nvbm.LinkState", LINK_STATE, ns, {**counts, "nodes": nodes})
        sc = self.scene
        if sc is None:
            return
        c = sc.camera
        K = [c.fx, 0.0, c.cx, 0.0, c.fy, c.cy, 0.0, 0.0, 1.0]
        self._write(CALIBRATION_TOPIC, "foxglove.CameraCalibration", CAMERA_CALIBRATION, ns,
                    {"timestamp": _time(ns), "frame_id": CAMERA_FRAME, "width": int(c.width), "height": int(c.height),
                     "distortion_model": "plumb_bob", "D": [float(d) for d in c.distortion], "K": [float(k) for k in K],
                     "R": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                     "P": [c.fx, 0.0, c.cx, 0.0, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0]})
        self._write(IMAGE_TOPIC, "foxglove.CompressedImage", COMPRESSED_IMAGE, ns,
                    {"timestamp": _time(ns), "frame_id": CAMERA_FRAME, "data": sc.png_b64, "format": "png"})


# ---------------------------------------------------------------- the live server
def parse_bind(value: str) -> tuple[str, int]:
    """``[HOST:]PORT`` -> (host, port); host :data:`DEFAULT_HOST` when omitted. PORT 0: any free port."""
    text = str(value).strip()
    host, sep, port = text.rpartition(":")
    if not sep:
        host = DEFAULT_HOST
    host = host.strip("[]")  # [::1]:8765
    if sep and not host:
        raise NvbmError(f"--foxglove {value!r}: empty HOST; expected [HOST:]PORT (e.g. 8765 or 0.0.0.0:8765)")
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise NvbmError(f"--foxglove {value!r}: PORT {port!r} is not a port; expected [HOST:]PORT with PORT in 0..65535 "
                        "(e.g. 8765 or 0.0.0.0:8765)")
    return host, int(port)


class _LiveChannel:
    __slots__ = ("ch", "topic", "min_ns", "last_ns")

    def __init__(self, ch, topic: str, max_hz: float | None):
        self.ch, self.topic = ch, topic
        self.min_ns = int(1e9 / max_hz * (1.0 - 1e-6)) if max_hz else 0
        self.last_ns: int | None = None

    def has_sinks(self) -> bool:
        """Whether a client subscribes to the channel now."""
        return self.ch.has_sinks()


class LiveServer:
    """The Foxglove WebSocket server (``foxglove-sdk``) in a context of its own: channels are made as
    the station's recorder registers them (:meth:`channel`), and :meth:`log` hands a message's JSON
    bytes to the channel only while a client subscribes to it (the received streams' at most
    :data:`LIVE_STREAM_HZ`; the view's own channels have their bounded rates already), in batches
    every :data:`FLUSH_S`. The SDK's own threads serve the clients and keep at most ``backlog``
    messages for each (the oldest dropped), so neither a slow nor a bad client holds up the
    station; a failure of the server is logged, not raised."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = 8765, *, name: str = "nvbm station", backlog: int = 1024):
        try:
            import foxglove
        except ImportError as exc:
            raise NvbmError(f"--foxglove needs the foxglove-sdk package ({exc}); pip install 'foxglove-sdk>=0.30'") from None
        self._fg = foxglove
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context,
                                                message_backlog_size=backlog)
        except Exception as exc:
            raise NvbmError(f"--foxglove {host}:{port}: cannot serve there ({exc}); expected a free port on an "
                            "address of this host") from None
        self.host, self.port = host, int(self.server.port)
        self._log = RateLimitedLog(log)
        self.failures = 0
        self.sent: dict[str, int] = {}  # messages handed to the server, by topic (while a client subscribed)
        self._pending: list = []
        self._flushed = time.monotonic()

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def channel(self, topic: str, title: str, schema: dict | bytes, max_hz: float | None = None):
        """A server channel for ``topic`` (None if the server refused it); ``max_hz``: at most this
        many messages a second of it go out (log time), the rest are left out of the live view only."""
        import json

        data = schema if isinstance(schema, bytes) else json.dumps(schema).encode()
        try:
            ch = self._fg.Channel(topic, schema=self._fg.Schema(name=title, encoding="jsonschema", data=data),
                                  message_encoding="json", context=self.context)
        except Exception as exc:
            self._failed(topic, exc)
            return None
        return _LiveChannel(ch, topic, max_hz)

    def log(self, lc: "_LiveChannel", data: bytes, log_ns: int) -> None:
        """Queue ``data`` for the server when a client subscribes to the channel (and its rate allows);
        the queue goes to the server every :data:`FLUSH_S` (:meth:`flush`)."""
        try:
            if lc.min_ns and lc.last_ns is not None and 0 <= log_ns - lc.last_ns < lc.min_ns:
                return
            if not lc.ch.has_sinks():
                return
            lc.last_ns = log_ns
            self._pending.append((lc, data, log_ns))
            if time.monotonic() - self._flushed >= FLUSH_S or len(self._pending) >= MAX_PENDING:
                self.flush()
        except Exception as exc:
            self._failed(lc.topic, exc)

    def flush(self) -> None:
        """Hand the queued messages to the server at once: its threads then send them in one wake-up
        (one message at a time costs a wake-up of its sender each: ``bench/station.py --foxglove``)."""
        pending, self._pending = self._pending, []
        self._flushed = time.monotonic()
        for lc, data, log_ns in pending:
            try:
                lc.ch.log(data, log_time=int(log_ns))
                self.sent[lc.topic] = self.sent.get(lc.topic, 0) + 1
            except Exception as exc:
                self._failed(lc.topic, exc)

    def _failed(self, topic: str, exc: Exception) -> None:
        self.failures += 1
        self._log.warning("foxglove/" + topic, "station: Foxglove server: %s not sent (%s) [%d failures]", topic, exc,
                          self.failures)

    def close(self) -> None:
        self.flush()
        try:
            self.server.stop()
        except Exception as exc:
            log.warning("station: Foxglove server did not stop cleanly (%s)", exc)


def main(argv: list[str] | None = None) -> int:
    """``python -m nvbm.station.foxglove [PATH]``: write the layout (default: print it)."""
    import json
    import sys

    args = sys.argv[1:] if argv is None else argv
    text = json.dumps(layout(), indent=2) + "\n"
    if args:
        with open(args[0], "w") as f:
            f.write(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
