"""The station's cheaper per-message path records and counts exactly what it did before.

The recorder's messages are strict JSON of ``messages.wire.to_builtins(msg)`` (the reference
written out here: the same values, NaN and infinities as ``null``), each schema is built once per title, and ``StationState.on_stream``
keeps the rate window the old search-and-cut did. All data seeded; comparisons exact.
"""

from __future__ import annotations

import json

import numpy as np
from mcap.reader import make_reader

from nvbm.messages.events import ESTIMATE_DTYPE, EVENT_DTYPE, TRACK_DTYPE
from nvbm.messages.wire import (Estimate, EventPacket, ImuBatch, NvbmBatch, Status, TrackSet, TruthBatch, event_packet, to_builtins,
                           track_set)
from nvbm.station import mcap_out
from nvbm.station.live import RATE_WINDOW_S, StationState
from nvbm.station.recorder import McapRecorder, json_schema


def _messages(rng: np.random.Generator) -> list:
    ev = np.zeros(5, EVENT_DTYPE)
    ev["t"] = np.sort(rng.uniform(0, 1, 5))
    tr = np.zeros(3, TRACK_DTYPE)
    tr["landmark_id"], tr["u_px"], tr["v_px"], tr["var_px2"] = [1, 2, 3], rng.normal(size=3), rng.normal(size=3), np.nan
    qa = rng.normal(size=4)
    q = tuple((qa / np.linalg.norm(qa)).tolist())
    mq = tuple(-x for x in q)
    out = [
        ImuBatch(1, 10, [0.005], [tuple(rng.normal(size=3).tolist())], [tuple((rng.normal(size=3) * 1e-7).tolist())]),
        NvbmBatch(2, 20, 0.01, 0.01, [1, 2], [500.0, 612.5], rng.uniform(0, 320, 2).tolist(), [1e-5, 3e16], [3, 4]),
        track_set(tr, 0.01, 3, 30, window_closed=True),
        TrackSet(4, 40, 0.015, [], [], [], []),
        Estimate(5, 50, "tdkf", 0.015, (1.0, -2.5, 3e-9), q, (0.1, 0.2, float("inf")), [float("nan")] * 9, 2,
                 7, 0.31, 45, True, (1e-4, -2e-4, 0.0)),
        Estimate(6, 60, "smoother", 0.02, (1.0, 2.0, 3.0), (0.0, 0.0, -0.0, 1.0), (0.0, 0.0, 0.0),
                 rng.normal(size=9).tolist(), 2, 4, 2.5, 55, cov_pose=rng.normal(size=36).tolist()),
        TruthBatch(7, 70, [0.0, 0.005], [(1.0, 2.0, 3.0), (1.1, 2.1, 3.1)], [q, mq]),
        Status(8, 80, "backend", "rover", "running", 0.02, {"imu": 4.0, "tdkf_ms_max": 0.123456789}),
        event_packet(ev, 9, 90),
    ]
    return out


def _strict(data: bytes):
    def refuse(name):
        raise AssertionError(f"non-JSON constant {name} in {data[:80]!r}")

    return json.loads(data, parse_constant=refuse)


def _nulls(x):
    """``x`` as JSON carries it: tuples as lists, every non-finite float as ``None``."""
    if isinstance(x, dict):
        return {k: _nulls(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_nulls(v) for v in x]
    return None if isinstance(x, float) and not np.isfinite(x) else x


def test_recorder_writes_strict_json_of_to_builtins(tmp_path):
    rng = np.random.default_rng(4)
    msgs = _messages(rng)
    path = tmp_path / "rec.mcap"
    want: dict[str, list[bytes]] = {}
    with McapRecorder(path) as rec:
        for k, m in enumerate(msgs * 3):
            topic = f"topic/{type(m).__name__}"
            rec.write(topic, m, recv_ns=1000 + k)
            want.setdefault(topic, []).append(_nulls(to_builtins(m)))
        rec.link_event("uav", "frontend", True, 5000)
    got: dict[str, list[bytes]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            got.setdefault(channel.topic, []).append(_strict(message.data))
    links = got.pop("/nvbm/links")
    assert links == [{"role": "uav", "name": "frontend", "alive": True}]
    poses = {t: got.pop(t) for t in ("/tdkf/pose", "/smoother/pose", "/truth/pose")}
    assert got == want
    assert all(len(v) == 3 for v in poses.values())
    # one schema per title, with the struct's schema
    titles = [s.name for s in summary.schemas.values()]
    assert len(titles) == len(set(titles))
    by_title = {s.name: json.loads(s.data) for s in summary.schemas.values()}
    for m in msgs:
        assert by_title[m.SCHEMA] == json.loads(json.dumps(json_schema(type(m))))


def test_run_writer_builds_each_schema_once(tmp_path, monkeypatch):
    calls = []
    real = mcap_out.dtype_json_schema

    def counting(dtype, title):
        calls.append(title)
        return real(dtype, title)

    monkeypatch.setattr(mcap_out, "dtype_json_schema", counting)
    est = np.zeros(3, ESTIMATE_DTYPE)
    est["t"] = [0.0, 0.005, 0.01]
    est["qw"] = 1.0
    with mcap_out.RunMcapWriter(tmp_path / "run.mcap") as w:
        for _ in range(20):
            w.write_estimates("tdkf", est)
    assert calls == ["nvbm.EstimateRow"]
    with open(tmp_path / "run.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    (schema,) = [s for s in summary.schemas.values() if s.name == "nvbm.EstimateRow"]
    assert json.loads(schema.data) == real(ESTIMATE_DTYPE, "nvbm.EstimateRow")


def test_on_stream_keeps_the_rate_window_of_the_old_search_and_cut():
    """Reference: the code before (a search over the window's stamps, then a cut), seeded stamps."""
    rng = np.random.default_rng(9)
    st = StationState()
    ref: dict[str, list] = {}
    rx: dict[str, int] = {}
    nbytes: dict[str, int] = {}
    t = {"imu": 1_000_000_000, "status": 1_000_000_000}
    for k in range(3000):
        stream = "imu" if rng.random() < 0.95 else "status"
        t[stream] += int(rng.uniform(0.5e6, 9e6)) if stream == "imu" else int(rng.uniform(0.5e9, 1.5e9))
        size = int(rng.integers(50, 300))
        st.on_stream(stream, size, t[stream])
        rx[stream] = rx.get(stream, 0) + 1
        nbytes[stream] = nbytes.get(stream, 0) + size
        r = ref.setdefault(stream, [])
        r.append((t[stream], size))
        if len(r) > 64 and r[0][0] < t[stream] - RATE_WINDOW_S * 1e9:
            del r[: int(np.searchsorted([x[0] for x in r], t[stream] - RATE_WINDOW_S * 1e9))]
        assert list(st.streams[stream].recent) == r
    assert {k: (s.rx, s.bytes) for k, s in st.streams.items()} == {k: (rx[k], nbytes[k]) for k in rx}
    snap = st.snapshot(now_ns=max(t.values()))
    assert snap["streams"]["imu"]["rate_hz"] == sum(1 for x in ref["imu"] if x[0] >= max(t.values()) - 2e9) / 2.0


def test_to_builtins_is_the_fields_by_name():
    """messages.wire.to_builtins takes the fields with msgspec.structs.asdict: the same dict as
    reading each field by name."""
    import msgspec

    for m in _messages(np.random.default_rng(5)):
        if isinstance(m, EventPacket):
            continue
        assert to_builtins(m) == msgspec.to_builtins({f: getattr(m, f) for f in m.__struct_fields__})
