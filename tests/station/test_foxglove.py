"""The station's Foxglove view, live and recorded (``station/foxglove.py``).

The station is fed a seeded synthetic flight in-process (its message handler, no Zenoh, as the
other station tests), with its Foxglove server on a free loopback port. A WebSocket client (the
``websockets`` package) reads the advertised channels, subscribes to every one and decodes every
message with its advertised JSON schema; the content is checked against what was fed (the
transforms' translations are the estimates', the LEDs are the rig's, the annotated pixels the
NVBMs', the errors the noise put on the estimates). The recorded MCAP has the same channels and
schemas, and the same bytes for the same messages. A client that never reads, one that sends
garbage and one that drops its connection do not stop the station's recording.
"""

from __future__ import annotations

import json
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from nvbm.messages.errors import NvbmError
from nvbm.messages.keys import Keys
from nvbm.messages.transport import Received
from nvbm.messages.wire import Estimate, ImuBatch, NvbmBatch, Status, TrackSet, TruthBatch
from nvbm.sim.scenarios import get_scenario
from nvbm.station import foxglove as fx
from nvbm.station.node import StationNode

websockets_sync = pytest.importorskip("websockets.sync.client")

BASE_NS = 1_700_000_000_000_000_000
STEP_NS = 5_000_000  # 200 Hz
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]  # foxglove-sdk >= 0.30 speaks the first
REPO = Path(__file__).resolve().parents[2]


class FakeIO:
    stats: dict = {}

    def subscribe(self, stream, key, cls, callback=None, limits=None):
        pass

    def watch_alive(self, cb):
        pass


# ---------------------------------------------------------------- a seeded flight
class Flight:
    """200 Hz: IMU, tracks, a tdkf and a smoother estimate each step (the truth plus seeded noise);
    an NVBM window every 2nd step (landmarks 1-3 up to ``k_switch``, then only 2 and 4); ten truth
    samples every 10th step; a status heartbeat every 200th."""

    def __init__(self, seed: int, rig, k_switch: int):
        self.rng = np.random.default_rng(seed)
        self.rig = rig
        self.k_switch = k_switch
        self.fed: dict[int, list] = {}  # recv_ns -> messages fed at that time
        self.noise: dict[tuple[str, int], np.ndarray] = {}

    @staticmethod
    def truth(k: int):
        t = 0.005 * k
        p = (float(2.0 * np.cos(0.3 * t)), float(2.0 * np.sin(0.3 * t)), 5.0 + 0.1 * t)
        a = 0.05 * t
        return t, p, (0.0, 0.0, float(np.sin(a / 2)), float(np.cos(a / 2)))

    def messages(self, k: int) -> list:
        t, p, q = self.truth(k)
        recv = BASE_NS + STEP_NS * k
        out = [("imu", ImuBatch(k + 1, recv - 2_000_000, [t], [(0.0, 0.0, 9.81)], [(0.0, 0.0, 0.01)]))]
        ids = [1, 2, 3] if k < self.k_switch else [2, 4]
        u = self.rng.uniform(10, 300, len(ids)).tolist()
        v = self.rng.uniform(10, 230, len(ids)).tolist()
        out.append(("tracks", TrackSet(k + 1, recv - 1_500_000, t, ids, u, v, [0.01] * len(ids), window_closed=k % 2 == 0)))
        if k % 2 == 0:
            out.append(("nvbm", NvbmBatch(k // 2 + 1, recv - 1_800_000, t, 0.01, ids, [400.0] * len(ids), u, v,
                                          [6] * len(ids))))
        for i, src in enumerate(("tdkf", "smoother")):
            n = 1e-3 * (i + 1) * self.rng.normal(size=3)
            self.noise[(src, k)] = n
            pe = tuple((np.asarray(p) + n).tolist())
            out.append((src, Estimate(k + 1, recv - 1_000_000, src, t, pe, q, (0.0, 0.0, 0.0), [1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-4],
                                      2, len(ids), 0.2 + 0.1 * i, recv - 4_000_000 - 1_000_000 * i)))
        if k % 10 == 9:
            ks = range(k - 9, k + 1)
            tr = [self.truth(j) for j in ks]
            out.append(("truth", TruthBatch(k // 10 + 1, recv - 500_000, [x[0] for x in tr], [x[1] for x in tr],
                                            [x[2] for x in tr])))
        if k % 200 == 0:
            out.append(("status", Status(k // 200 + 1, recv, "frontend", "uav", "running", t, {"imu": float(k)})))
        return [(stream, m, recv) for stream, m in out]

    def feed(self, node: StationNode, k0: int, k1: int, client=None) -> None:
        """Steps ``k0..k1``; with ``client``, 20 at a time, each time until it has what the server sent
        (the server keeps a bounded backlog for a client that falls behind)."""
        for k in range(k0, k1):
            for stream, m, recv in self.messages(k):
                self.fed.setdefault(recv, []).append(m)
                node.handle(Received(stream, m, recv, 100))
            if client is not None and (k % 20 == 19 or k == k1 - 1):
                n = sum(node.live.sent.values()) - client.sent0
                client.wait(lambda: len(client.frames) >= n, f"{n} messages")


# ---------------------------------------------------------------- a JSON-schema check (the subset the schemas use)
def schema_errors(obj, s: dict, where: str = "$") -> list[str]:
    if "anyOf" in s:
        return [] if any(not schema_errors(obj, o, where) for o in s["anyOf"]) else [f"{where}: matches no anyOf"]
    errs = []
    tp = s.get("type")
    checks = {"object": lambda x: isinstance(x, dict), "array": lambda x: isinstance(x, list),
              "string": lambda x: isinstance(x, str), "boolean": lambda x: isinstance(x, bool),
              "integer": lambda x: isinstance(x, int) and not isinstance(x, bool),
              "number": lambda x: isinstance(x, (int, float)) and not isinstance(x, bool), "null": lambda x: x is None}
    if tp is not None and not checks[tp](obj):
        return [f"{where}: expected {tp}, got {type(obj).__name__}"]
    if "enum" in s and obj not in s["enum"]:
        errs.append(f"{where}: {obj!r} not in {s['enum']}")
    if tp == "object":
        errs += [f"{where}: missing {k}" for k in s.get("required", []) if k not in obj]
        for k, sub in s.get("properties", {}).items():
            if k in obj:
                errs += schema_errors(obj[k], sub, f"{where}.{k}")
    if tp == "array":
        if len(obj) < s.get("minItems", 0) or len(obj) > s.get("maxItems", 1 << 30):
            errs.append(f"{where}: {len(obj)} items")
        for i, x in enumerate(obj):
            errs += schema_errors(x, s.get("items", {}), f"{where}[{i}]")
    return errs


def test_schema_check_can_fail():
    assert schema_errors({"x": 1.0}, fx.FRAME_TRANSFORM)  # missing fields
    assert schema_errors({"r": 1, "g": "x", "b": 0, "a": 1}, fx._COLOR)
    assert not schema_errors({"r": 1, "g": 0.5, "b": 0, "a": 1}, fx._COLOR)


# ---------------------------------------------------------------- a client
class Client:
    """A Foxglove WebSocket client: collects the advertised channels and, once subscribed, every
    message (a reader thread)."""

    def __init__(self, port: int):
        self.ws = _connect(port, max_size=None)
        assert self.ws.subprotocol in SUBPROTOCOLS
        self.channels: dict[int, dict] = {}
        self.server_info = None
        self.frames: list[tuple[int, int, bytes]] = []  # (subscription id, log time, payload)
        self.sent0 = 0  # the server's count of messages sent when this client subscribed
        self._stop = False
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop:
            try:
                m = self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:
                return
            with self._lock:
                if isinstance(m, bytes):
                    assert m[0] == 1, m[:1]  # message data
                    sub, log_ns = struct.unpack("<IQ", m[1:13])
                    self.frames.append((sub, log_ns, m[13:]))
                else:
                    d = json.loads(m)
                    if d["op"] == "serverInfo":
                        self.server_info = d
                    elif d["op"] == "advertise":
                        for c in d["channels"]:
                            self.channels[c["id"]] = c

    def wait(self, cond, what: str, timeout_s: float = 30.0) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with self._lock:
                if cond():
                    return
            time.sleep(0.02)
        raise AssertionError(f"timed out waiting for {what}")

    def subscribe_all(self) -> dict[int, dict]:
        with self._lock:
            subs = {cid: c for cid, c in self.channels.items()}
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": cid, "channelId": cid} for cid in subs]}))
        return subs

    def close(self) -> None:
        self._stop = True
        self._thread.join(5)
        self.ws.close()


def _connect(port: int, **kw):
    """An open client connection (``websockets``' sync client, entered as its context manager wants)."""
    return websockets_sync.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, proxy=None, open_timeout=20,
                                   **kw).__enter__()


def _wait_sinks(node: StationNode, n: int) -> None:
    end = time.monotonic() + 30
    chans = [c for c in node.recorder._live_ch if c is not None]
    while time.monotonic() < end:
        if sum(c.has_sinks() for c in chans) >= n:
            return
        time.sleep(0.02)
    raise AssertionError("the server never saw the subscriptions")


def _mcap(path) -> tuple[dict, list]:
    with open(path, "rb") as f:
        r = make_reader(f)
        summ = r.get_summary()
        chans = {c.topic: (summ.schemas[c.schema_id].name, summ.schemas[c.schema_id].encoding,
                           json.loads(summ.schemas[c.schema_id].data), c.message_encoding) for c in summ.channels.values()}
        msgs = [(ch.topic, m.log_time, m.data) for _s, ch, m in r.iter_messages(log_time_order=False)]
    return chans, msgs


@pytest.fixture
def rig():
    return get_scenario("tiny").rig


def test_live_channels_decode_with_their_schemas_and_carry_what_was_fed(tmp_path, rig):
    node = StationNode(Keys(), FakeIO(), tmp_path / "st", rig=rig, foxglove=("127.0.0.1", 0))
    flight = Flight(11, rig, k_switch=500)
    node._on_alive("frontend", "uav", True)
    node._on_alive("backend", "rover", True)
    flight.feed(node, 0, 300)  # every channel exists now
    client = Client(node.live.port)
    try:
        want = node.recorder.topics()
        client.wait(lambda: {c["topic"] for c in client.channels.values()} >= set(want), "the advertisements")
        subs = client.subscribe_all()
        _wait_sinks(node, len(subs))
        sent0 = dict(node.live.sent)
        client.sent0 = sum(sent0.values())
        flight.feed(node, 300, 600, client)  # the NVBM windows change at 500: LED 4 seen, 1 and 3 no longer
        node._on_alive("backend", "rover", False)
        flight.feed(node, 600, 820, client)
        sent = {t: n - sent0.get(t, 0) for t, n in node.live.sent.items()}
        assert sum(sent.values()) > 1300  # ~1500-1650: the live channels let a varying few go (see below)
        time.sleep(0.2)  # nothing more arrives
        assert len(client.frames) == sum(sent.values())
    finally:
        client.close()
    rep = node.finish()

    # every channel advertised: JSON with a JSON schema, the station's own set
    adv = {c["topic"]: c for c in subs.values()}
    assert set(adv) == set(want)
    assert fx.layout_topics() <= set(adv)
    for c in adv.values():
        assert (c["encoding"], c["schemaEncoding"]) == ("json", "jsonschema"), c["topic"]
        assert c["schemaName"] == want[c["topic"]]
    # every message decodes and validates
    got: dict[str, list] = {}
    for sub, log_ns, payload in client.frames:
        c = subs[sub]
        obj = json.loads(payload)
        errs = schema_errors(obj, json.loads(c["schema"]))
        assert not errs, (c["topic"], errs[:3])
        got.setdefault(c["topic"], []).append((log_ns, obj, payload))
    assert set(got) == set(adv)
    assert {t: len(v) for t, v in got.items()} == {t: n for t, n in sent.items() if n}

    # the received streams go out at most LIVE_STREAM_HZ (the recording keeps them all, below)
    span_s = 520 * 0.005
    for key in (Keys().imu, Keys().tracks, Keys().estimate("tdkf"), "/tdkf/pose"):
        assert 0.8 * span_s * fx.LIVE_STREAM_HZ <= len(got[key]) <= span_s * fx.LIVE_STREAM_HZ + 1, key

    # transforms: each estimator's and the truth's pose, as fed; the camera on the filter's UAV
    tfs = [(ns, o) for ns, o, _ in got[fx.TF_TOPIC]]
    by_child: dict[str, list] = {}
    for ns, o in tfs:
        assert o["timestamp"] == {"sec": ns // 10**9, "nsec": ns % 10**9}
        by_child.setdefault((o["parent_frame_id"], o["child_frame_id"]), []).append((ns, o))
    assert set(by_child) == {("L", "uav_tdkf"), ("L", "uav_smoother"), ("L", "uav_truth"), ("uav_tdkf", "camera")}
    for src in ("tdkf", "smoother"):
        rows = by_child[("L", f"uav_{src}")]
        assert 0.8 * 520 * 0.005 * fx.TF_HZ <= len(rows) <= 520 * 0.005 * fx.TF_HZ + 1  # decimated to TF_HZ
        for ns, o in rows:
            (est,) = [m for m in flight.fed[ns] if isinstance(m, Estimate) and m.source == src]
            assert tuple(o["translation"][k] for k in "xyz") == est.p_LB
            assert tuple(o["rotation"][k] for k in "xyzw") == est.q_xyzw
    for ns, o in by_child[("L", "uav_truth")]:
        (tb,) = [m for m in flight.fed[ns] if isinstance(m, TruthBatch)]
        assert tuple(o["translation"][k] for k in "xyz") in set(tb.p)
    cam = by_child[("uav_tdkf", "camera")][-1][1]
    T = rig.camera_imu.T_BC
    assert np.allclose([cam["translation"][k] for k in "xyz"], T[:3, 3])

    # the scene: the rig's LEDs, seen = found by the NVBM windows of the last SEEN_S
    scene = got[fx.SCENE_TOPIC][-1][1]
    leds = next(e for e in scene["entities"] if e["id"] == "leds")
    assert leds["frame_id"] == "L"
    assert np.array_equal([[s["pose"]["position"][k] for k in "xyz"] for s in leds["spheres"]], rig.landmark_positions)
    seen = [s["color"] == fx._rgba(fx.SEEN_RGBA) for s in leds["spheres"]]
    assert seen == [False, True, False, True]  # windows of the last 0.5 s (from k=500, 1.6 s before) found 2 and 4
    early = [o for ns, o, _ in got[fx.SCENE_TOPIC] if ns < BASE_NS + STEP_NS * 500]
    early_leds = next(e for e in early[-1]["entities"] if e["id"] == "leds")
    assert [s["color"] == fx._rgba(fx.SEEN_RGBA) for s in early_leds["spheres"]] == [True, True, True, False]
    frustum = next(e for e in scene["entities"] if e["id"] == "frustum")
    assert frustum["frame_id"] == "camera" and len(frustum["lines"][0]["points"]) == 16
    assert 4.0 <= len(got[fx.SCENE_TOPIC]) / (520 * 0.005) <= fx.SCENE_HZ + 1  # bounded

    # the NVBM pixels of the 2D panel
    for ns, o, _ in got[fx.ANNOTATIONS_TOPIC]:
        (nv,) = [m for m in flight.fed[ns] if isinstance(m, NvbmBatch)]
        assert [(c["position"]["x"], c["position"]["y"]) for c in o["circles"]] == list(zip(nv.u_px, nv.v_px))
        assert [t["text"] for t in o["texts"]] == [str(i) for i in nv.landmark_id]
        (tr,) = [m for m in flight.fed[ns] if isinstance(m, TrackSet)]
        assert [(p["x"], p["y"]) for p in o["points"][0]["points"]] == list(zip(tr.u_px, tr.v_px))

    # errors against the truth: the noise put on each estimate
    for src in ("tdkf", "smoother"):
        errs = got[fx.error_topic(src)]
        # 52 truth batches are fed while subscribed; 47-52 error samples arrive from run to run (the
        # server side lets a few go when the feed outpaces it), each checked exactly below
        assert len(errs) >= 42, len(errs)
        for _ns, o, _ in errs:
            k = int(round(o["t_s"] / 0.005))
            n = flight.noise[(src, k)]
            assert o["err_m"] == pytest.approx(float(np.linalg.norm(n)), rel=1e-6, abs=1e-9)
            assert [o["dx_m"], o["dy_m"], o["dz_m"]] == pytest.approx(n.tolist(), abs=1e-9)
        for ns, o, _ in got[fx.estimator_topic(src)]:
            (est,) = [m for m in flight.fed[ns] if isinstance(m, Estimate) and m.source == src]
            assert o["latency_ms"] == pytest.approx((ns - est.origin_stamp_ns) * 1e-6)
            assert o["t_s"] == est.t_s
    # link state: the back end gone at step 600
    links = [(ns, o) for ns, o, _ in got[fx.LINK_TOPIC]]
    assert [o["backend"] for ns, o in links if ns < BASE_NS + STEP_NS * 600][-1] == 1
    assert links[-1][1]["backend"] == 0 and links[-1][1]["frontend"] == 1
    rates = got[fx.RATES_TOPIC][-1][1]
    assert rates["imu"] == pytest.approx(200.0, abs=1.0) and rates["nvbm"] == pytest.approx(100.0, abs=1.0)
    cal = got[fx.CALIBRATION_TOPIC][-1][1]
    assert cal["K"] == [rig.camera.fx, 0.0, rig.camera.cx, 0.0, rig.camera.fy, rig.camera.cy, 0.0, 0.0, 1.0]
    assert (cal["width"], cal["height"]) == (rig.camera.width, rig.camera.height)
    import base64
    png = base64.b64decode(got[fx.IMAGE_TOPIC][-1][1]["data"])
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and struct.unpack(">II", png[16:24]) == (rig.camera.width, rig.camera.height)

    # the recording: the same channels and schemas; the live messages are the recorded ones
    chans, msgs = _mcap(rep["files"]["mcap"])
    assert {t: (c[0], c[1], c[2], c[3]) for t, c in chans.items()} == {
        t: (c["schemaName"], c["schemaEncoding"], json.loads(c["schema"]), c["encoding"]) for t, c in adv.items()}
    recorded = {(t, ns, data) for t, ns, data in msgs}
    assert sum(1 for t, _ns, _d in msgs if t == Keys().imu) == 820
    for topic, rows in got.items():
        for ns, _o, payload in rows:
            assert (topic, ns, payload) in recorded, topic


def test_recording_without_a_live_server_has_the_same_channels(tmp_path, rig):
    node = StationNode(Keys(), FakeIO(), tmp_path / "rec", rig=rig)
    node._on_alive("frontend", "uav", True)
    Flight(11, rig, k_switch=500).feed(node, 0, 400)
    topics = node.recorder.topics()
    chans, msgs = _mcap(node.finish()["files"]["mcap"])
    assert set(chans) == set(topics) and fx.layout_topics() <= set(chans)
    assert node.live is None
    # no rig: no LEDs, frustum, calibration or canvas; the transforms and series still
    node = StationNode(Keys(), FakeIO(), tmp_path / "norig")
    node._on_alive("frontend", "uav", True)
    Flight(11, rig, k_switch=500).feed(node, 0, 400)
    chans2, _ = _mcap(node.finish()["files"]["mcap"])
    assert set(chans) - set(chans2) == {fx.SCENE_TOPIC, fx.CALIBRATION_TOPIC, fx.IMAGE_TOPIC}
    tf = [json.loads(d) for t, _ns, d in _mcap(tmp_path / "norig" / "recording.mcap")[1] if t == fx.TF_TOPIC]
    assert {o["child_frame_id"] for o in tf} == {"uav_tdkf", "uav_smoother", "uav_truth"}


def test_no_record_with_foxglove_serves_without_a_file(tmp_path, rig):
    node = StationNode(Keys(), FakeIO(), tmp_path / "live", record=False, rig=rig, foxglove=("127.0.0.1", 0))
    Flight(3, rig, k_switch=10).feed(node, 0, 50)
    assert node.recorder.path is None and fx.TF_TOPIC in node.recorder.topics()
    rep = node.finish()
    assert "mcap" not in rep["files"] and not list((tmp_path / "live").glob("*.mcap*"))


def test_bad_clients_do_not_stop_the_recording(tmp_path, rig):
    node = StationNode(Keys(), FakeIO(), tmp_path / "st", rig=rig, foxglove=("127.0.0.1", 0))
    flight = Flight(5, rig, k_switch=100)
    flight.feed(node, 0, 100)
    port = node.live.port
    # 1: subscribes to everything, then never reads (its socket buffers fill; the server drops for it)
    stuck = _connect(port)
    stuck.recv(timeout=10)
    adv = json.loads(stuck.recv(timeout=10))
    assert adv["op"] == "advertise"
    stuck.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": c["id"], "channelId": c["id"]}
                                                                for c in adv["channels"]]}))
    _wait_sinks(node, len(adv["channels"]))
    # 2: garbage (not JSON, an unknown op, a subscription to no channel, a binary frame)
    bad = _connect(port)
    for m in ("{not json", json.dumps({"op": "nonsense"}),
              json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": 99999}]}), b"\xff" * 64):
        try:
            bad.send(m)
        except Exception:
            break
    # 3: a raw TCP connection dropped half-way through its handshake
    s = socket.create_connection(("127.0.0.1", port))
    s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\n")
    s.close()
    n0 = node.recorder.messages
    flight.feed(node, 100, 3100)  # 15 s of flight, ~20,000 messages: far past the stuck client's backlog
    recorded = node.recorder.messages - n0
    assert recorded > 15_000
    # the server still serves a good client
    good = Client(port)
    try:
        good.wait(lambda: {c["topic"] for c in good.channels.values()} >= {fx.TF_TOPIC}, "the advertisements")
        good.subscribe_all()
        k = 3100
        end = time.monotonic() + 30
        while len(good.frames) <= 100:  # its subscriptions take effect in the server's threads
            assert time.monotonic() < end, "no messages for the good client"
            flight.feed(node, k, k + 10)
            k += 10
            time.sleep(0.02)
    finally:
        good.close()
        for ws in (stuck, bad):
            try:
                ws.close()
            except Exception:
                pass
    rep = node.finish()
    _chans, msgs = _mcap(rep["files"]["mcap"])
    assert len(msgs) == node.recorder.messages  # every message fed is in the file
    assert rep["estimates"]["tdkf"]["received"] == k


def test_foxglove_flag_errors(tmp_path, rig):
    assert fx.parse_bind("8765") == ("127.0.0.1", 8765)
    assert fx.parse_bind("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert fx.parse_bind("[::1]:0") == ("::1", 0)
    for bad in ("abc", "host:", ":8765", "70000", "1.2.3.4:-1", ""):
        with pytest.raises(NvbmError, match=r"--foxglove .*expected \[HOST:\]PORT"):
            fx.parse_bind(bad)
    # a port in use: one clear error
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        with pytest.raises(NvbmError, match=r"--foxglove 127\.0\.0\.1:\d+: cannot serve there"):
            fx.LiveServer("127.0.0.1", s.getsockname()[1])
    # the CLI: exit 2 and the message, before any session opens
    rig.save(tmp_path / "rig.toml")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        busy = f"127.0.0.1:{s.getsockname()[1]}"
        cases = ((["--foxglove", "nope", "--rig", "x.toml"], "PORT 'nope' is not a port"),
                 (["--foxglove", "8765"], "--foxglove needs --rig RIG"),
                 (["--foxglove", busy, "--rig", str(tmp_path / "rig.toml")], f"--foxglove {busy}: cannot serve there"))
        for args, msg in cases:
            p = subprocess.run([sys.executable, "-m", "nvbm.cli", "station", "--out", str(tmp_path / "o"), *args],
                               capture_output=True, text=True, timeout=120, cwd=REPO)
            assert p.returncode == 2, p.stderr
            assert "nvbm: error:" in p.stderr and msg in p.stderr


def test_saved_layout_is_the_generated_one_and_reads_only_station_channels():
    path = REPO / "deploy" / "foxglove" / "nvbm-layout.json"
    saved = json.loads(path.read_text())
    assert saved == fx.layout()
    text = json.dumps(saved)
    for panel, cfg in saved["configById"].items():
        for p in cfg.get("paths", []):
            assert p["value"].split(".")[0] in fx.layout_topics(), (panel, p["value"])
    for t in fx.layout_topics():
        assert t in text


def test_error_interpolates_the_estimates_at_the_truth_sample(tmp_path):
    from nvbm.station.live import StationState

    st = StationState(spill_dir=tmp_path)
    out = []
    view = fx.FoxgloveView(lambda topic, title, schema, ns, obj: out.append((topic, obj)))
    q = (0.0, 0.0, 0.0, 1.0)
    for k in range(20):  # p = (100 t, 0, 200 t) at t = 0.01 k
        t = 0.01 * k
        st.on_estimate(Estimate(k + 1, 0, "tdkf", t, (100 * t, 0.0, 200 * t), q, (0.0,) * 3, [0.0] * 9, 2, 4, 0.1, 0),
                       1000 + k)
    assert st.sources["tdkf"].rows.n >= 10
    tb = TruthBatch(1, 0, [0.0725, 0.0775, 0.5], [(9.0, 9.0, 9.0), (7.5, 0.3, 15.5), (9.0, 9.0, 9.0)], [q] * 3)
    view.on_message(tb, 2000, st)
    (err,) = [o for t, o in out if t == fx.error_topic("tdkf")]
    # the newest truth sample the estimates cover is 0.0775 s (0.5 s is past them): p = (7.75, 0, 15.5)
    assert err["t_s"] == 0.0775
    assert [err["dx_m"], err["dy_m"], err["dz_m"]] == pytest.approx([0.25, -0.3, 0.0])
    assert err["err_m"] == pytest.approx(float(np.hypot(0.25, 0.3)))
    st.close()
