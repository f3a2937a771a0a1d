"""The wire codec's validation (#14 items 3 and 8): parallel lists, limits, times, field ranges -- and a
property test: arbitrary bytes and mutated valid payloads decode to a usable message or a WireError."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nvbm.messages import wire
from nvbm.messages.events import ESTIMATE_DTYPE, NVBM_DTYPE, POSE_DTYPE, TRACK_DTYPE, make_events, make_imu
from nvbm.messages.wire import MAX_EVENTS, WireError, WireLimits

NAN, INF = float("nan"), float("inf")
Z3 = (0.0, 0.0, 0.0)
Q = (0.0, 0.0, 0.0, 1.0)


def _valid_messages() -> list[wire.Message]:
    rng = np.random.default_rng(21)
    ev = make_events(np.sort(rng.uniform(0, 1, 40)), rng.integers(0, 640, 40), rng.integers(0, 480, 40),
                     rng.integers(0, 2, 40))
    imu = make_imu(np.sort(rng.uniform(0, 1, 3)), rng.normal(size=(3, 3)), rng.normal(size=(3, 3)))
    nv = np.zeros(3, NVBM_DTYPE)
    nv["t"], nv["window_s"], nv["landmark_id"], nv["freq_hz"] = 0.5, 0.01, [1, 2, 3], [200.0, 250.0, 300.0]
    tr = np.zeros(2, TRACK_DTYPE)
    tr["t"], tr["landmark_id"], tr["u_px"], tr["v_px"] = 0.5, [4, 5], [10.0, 11.0], [12.0, 13.0]
    est = np.zeros(1, ESTIMATE_DTYPE)
    est[0] = (1.25, 1, 2, 3, 0, 0, 0, 1, 0.1, 0.2, 0.3, 1e-4, 2e-4, 3e-4, 2, 7)
    gt = np.zeros(2, POSE_DTYPE)
    gt["t"], gt["qw"] = [0.0, 0.005], 1.0
    return [wire.event_packet(ev, 1, 10), wire.imu_batch(imu, 2, 11, events_seq=1), wire.nvbm_batch(nv, 3, 12),
            wire.track_set(tr, 0.5, 4, 13),
            wire.estimate_from_row(est, "tdkf", 5, 14, compute_ms=0.5, origin_stamp_ns=9, cov_pose=np.eye(6)),
            wire.truth_batch(gt, 6, 15), wire.Status(7, 16, "backend", "rover", "running", 1.0, {"imu": 3.0})]


VALID = [wire.encode(m) for m in _valid_messages()]


def _use(msg: wire.Message) -> None:
    """Everything a node does with a decoded message's fields must work on any message the codec accepts."""
    for name in ("events", "samples", "rows", "poses", "row"):
        fn = getattr(msg, name, None)
        if fn is not None:
            fn()
    wire.to_builtins(msg)


def _rejects(msg_or_payload, match: str, limits: WireLimits = wire.DEFAULT_LIMITS) -> None:
    data = msg_or_payload if isinstance(msg_or_payload, bytes) else wire.encode(msg_or_payload)
    with pytest.raises(WireError, match=match):
        wire.decode(data, limits=limits)


# ----------------------------------------------------------------------------- parallel lists (item 8)

LENGTH_MISMATCHES = {
    "imu: 2 times, 1 accel": wire.ImuBatch(1, 1, [0.0, 0.005], [(0.0, 0.0, 9.81)], [Z3, Z3]),
    "imu: 1 time, 2 gyro": wire.ImuBatch(1, 1, [0.0], [(0.0, 0.0, 9.81)], [Z3, Z3]),
    "nvbm: 2 ids, 1 u": wire.NvbmBatch(1, 1, 0.5, 0.01, [1, 2], [200.0, 250.0], [1.0], [1.0, 2.0], [3, 4]),
    "nvbm: 1 n_transitions": wire.NvbmBatch(1, 1, 0.5, 0.01, [1, 2], [200.0, 250.0], [1.0, 2.0], [1.0, 2.0], [3]),
    "tracks: 3 ids, 2 v": wire.TrackSet(1, 1, 0.5, [1, 2, 3], [1.0, 2.0, 3.0], [1.0, 2.0], [0.1, 0.1, 0.1]),
    "tracks: no var": wire.TrackSet(1, 1, 0.5, [1], [1.0], [1.0], []),
    "truth: 2 times, 1 position": wire.TruthBatch(1, 1, [0.0, 0.005], [Z3], [Q, Q]),
    "truth: 1 time, 2 quaternions": wire.TruthBatch(1, 1, [0.0], [Z3], [Q, Q]),
}


@pytest.mark.parametrize("case", sorted(LENGTH_MISMATCHES))
def test_parallel_lists_of_different_lengths_are_rejected(case):
    _rejects(LENGTH_MISMATCHES[case], "disagree in length")


def test_event_packet_data_must_match_its_count():
    _rejects(wire.EventPacket(1, 1, 5, b"\x00" * 13), "data bytes")
    _rejects(msgspec.msgpack.encode(["nvbm.EventPacket", 1, [1, 1, -1, b"", 0]]), "malformed body")


# ----------------------------------------------------------------------------- limits (item 3)


def test_imu_batches_are_limited_to_one_second_at_the_rigs_rate(paper_rig):
    limits = WireLimits.for_rig(paper_rig)  # 200 Hz
    assert limits.imu_samples == 201
    g = np.tile([0.0, 0.0, 9.81], (1, 1))

    def batch(n: int) -> bytes:
        return wire.encode(wire.imu_batch(make_imu(np.arange(n) * 0.005, np.repeat(g, n, 0), np.zeros((n, 3))), 1, 1))

    assert len(wire.decode(batch(201), limits=limits).t) == 201
    _rejects(batch(202), "over the limit", limits)
    big = batch(140_000)  # the batch that once stalled the filter for ~45 minutes
    _rejects(big, "over the limit", limits)  # (refused on its size, before its lists are built)
    with pytest.raises(ValueError, match="WireLimits.imu_samples"):
        WireLimits(imu_samples=0)


def test_the_default_limits_refuse_the_140k_batch_too_and_accept_one_second_at_4_khz():
    n = WireLimits().imu_samples
    ok = make_imu(np.arange(n) / 4000.0, np.zeros((n, 3)), np.zeros((n, 3)))
    assert len(wire.decode(wire.encode(wire.imu_batch(ok, 1, 1))).t) == n
    big = make_imu(np.arange(140_000) * 0.005, np.zeros((140_000, 3)), np.zeros((140_000, 3)))
    _rejects(wire.imu_batch(big, 1, 1), "over the limit")


def test_event_packets_hold_200k_events_in_10_ms_but_not_more_than_the_limit():
    """Sized for 20 Mev/s: 10 ms of it (200,000 events) decodes; MAX_EVENTS + 1 does not."""
    assert MAX_EVENTS >= 200_000

    def packet(n: int) -> wire.EventPacket:
        return wire.event_packet(make_events(np.linspace(0.0, 0.01, n), np.zeros(n), np.zeros(n), np.zeros(n)), 1, 1)

    assert wire.decode(wire.encode(packet(200_000))).n == 200_000
    assert wire.decode(wire.encode(packet(MAX_EVENTS))).n == MAX_EVENTS
    _rejects(packet(MAX_EVENTS + 1), "over the limit")


def test_other_lists_are_limited_too():
    limits = WireLimits(rows=4)
    _rejects(wire.TrackSet(1, 1, 0.5, [1] * 5, [1.0] * 5, [1.0] * 5, [0.1] * 5), "over the limit of 4", limits)
    _rejects(wire.Status(1, 1, "backend", "x", "running", 0.0, {str(k): 0.0 for k in range(5)}), "5 counters", limits)


# ----------------------------------------------------------------------------- times and fields

BAD_FIELDS = {
    "imu time NaN": (wire.ImuBatch(1, 1, [0.0, NAN], [Z3, Z3], [Z3, Z3]), "finite"),
    "imu time inf": (wire.ImuBatch(1, 1, [INF], [Z3], [Z3]), "finite"),
    "tracks time NaN": (wire.TrackSet(1, 1, NAN, [], [], [], []), "t_s = nan"),
    "nvbm time -inf": (wire.NvbmBatch(1, 1, -INF, 0.01, [], [], [], [], []), "t_s = -inf"),
    "nvbm window NaN": (wire.NvbmBatch(1, 1, 0.5, NAN, [], [], [], [], []), "window_s"),
    "estimate time NaN": (wire.Estimate(1, 1, "tdkf", NAN, Z3, Q, Z3, [0.0] * 9, 2, 4, 0.1, 1), "t_s = nan"),
    "truth time NaN": (wire.TruthBatch(1, 1, [NAN], [Z3], [Q]), "finite"),
    "event time NaN": (wire.event_packet(make_events([0.1, NAN], [0, 0], [0, 0], [0, 0]), 1, 1), "NaN"),
    "event times backwards": (wire.event_packet(make_events([0.2, 0.1], [0, 0], [0, 0], [0, 0]), 1, 1), "backwards"),
    "cov_p_m2 of 8": (wire.Estimate(1, 1, "tdkf", 0.0, Z3, Q, Z3, [0.0] * 8, 2, 4, 0.1, 1), "expected 9"),
    "cov_pose of 35": (wire.Estimate(1, 1, "tdkf", 0.0, Z3, Q, Z3, [0.0] * 9, 2, 4, 0.1, 1, cov_pose=[0.0] * 35),
                       "expected 36"),
    "status 300": (wire.Estimate(1, 1, "tdkf", 0.0, Z3, Q, Z3, [0.0] * 9, 300, 4, 0.1, 1), "malformed body"),
    "unknown source": (wire.Estimate(1, 1, "bogus", 0.0, Z3, Q, Z3, [0.0] * 9, 2, 4, 0.1, 1), "source 'bogus'"),
    "landmark id 2^40": (wire.TrackSet(1, 1, 0.5, [2**40], [1.0], [1.0], [0.1]), "malformed body"),
    "stamp 2^64-1": (wire.TrackSet(1, 2**64 - 1, 0.5, [], [], [], []), "malformed body"),
}


@pytest.mark.parametrize("case", sorted(BAD_FIELDS))
def test_bad_times_and_fields_are_rejected(case):
    msg, match = BAD_FIELDS[case]
    _rejects(msg, match)


def test_a_time_far_from_the_stream_is_not_the_codecs_business():
    """1e300 is a finite time: the codec passes it, the node's StreamClock judges it."""
    m = wire.decode(wire.encode(wire.ImuBatch(1, 1, [1e300], [Z3], [Z3])))
    assert m.t == [1e300]


# ----------------------------------------------------------------------------- property test


def _decode_or_wire_error(data: bytes) -> None:
    try:
        msg = wire.decode(data)
    except WireError as exc:
        assert str(exc)  # one clear message
        return
    _use(msg)


@settings(deadline=None)
@given(st.binary(max_size=600))
def test_arbitrary_bytes_give_a_message_or_a_wire_error(data):
    _decode_or_wire_error(data)


_LEAVES = (st.none() | st.booleans() | st.integers(min_value=-(2**63), max_value=2**64 - 1)
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8) | st.binary(max_size=30))
_VALUES = st.recursive(_LEAVES, lambda ch: st.lists(ch, max_size=4) | st.dictionaries(st.text(max_size=4), ch,
                                                                                     max_size=3), max_leaves=8)


def _nodes(x, path=()):
    """Paths to every element of a decoded msgpack tree (lists and maps)."""
    yield path
    if isinstance(x, list):
        for i, v in enumerate(x):
            yield from _nodes(v, (*path, i))
    elif isinstance(x, dict):
        for k, v in x.items():
            yield from _nodes(v, (*path, k))


def _at(x, path):
    for p in path:
        x = x[p]
    return x


@settings(deadline=None)
@given(st.sampled_from(VALID), st.data())
def test_mutated_valid_payloads_give_a_message_or_a_wire_error(payload, data):
    """Structure-aware: a valid payload decoded to its msgpack tree, one to three edits (replace an
    element by any value, delete one, duplicate one), encoded again; or its bytes cut or flipped."""
    kind = data.draw(st.sampled_from(["tree", "tree", "tree", "cut", "flip"]))
    if kind == "cut":
        mutated = payload[: data.draw(st.integers(0, len(payload) - 1))]
    elif kind == "flip":
        i = data.draw(st.integers(0, len(payload) - 1))
        mutated = payload[:i] + bytes([payload[i] ^ data.draw(st.integers(1, 255))]) + payload[i + 1:]
    else:
        tree = msgspec.msgpack.decode(payload)
        for _ in range(data.draw(st.integers(1, 3))):
            paths = list(_nodes(tree))
            path = data.draw(st.sampled_from(paths))
            op = data.draw(st.sampled_from(["replace", "delete", "duplicate"]))
            if not path:
                tree = data.draw(_VALUES)
                continue
            parent, key = _at(tree, path[:-1]), path[-1]
            if op == "replace" or isinstance(parent, dict):
                parent[key] = data.draw(_VALUES)
            elif op == "delete":
                del parent[key]
            else:
                parent.insert(key, parent[key])
        mutated = msgspec.msgpack.encode(tree)
    _decode_or_wire_error(mutated)


def test_the_property_tests_reach_both_outcomes():
    """The mutations are not all rejected: e.g. a changed float in a body is still a valid message."""
    tree = msgspec.msgpack.decode(VALID[1])
    tree[2][2] = [0.25, 0.5, 0.75]
    m = wire.decode(msgspec.msgpack.encode(tree))
    assert isinstance(m, wire.ImuBatch) and m.t == [0.25, 0.5, 0.75] and not math.isnan(m.samples()["t"][0])
