"""The nodes' input boundary without Zenoh (FakeIO): poisoned times, a replayed source, a backlog that must
not wait once per sample; the back end, the front end and the station's state."""

from __future__ import annotations

import time

import numpy as np
import pytest

from nvbm.messages.events import ESTIMATE_DTYPE, make_imu
from nvbm.messages.keys import Keys
from nvbm.messages.wire import Estimate, ImuBatch, TruthBatch, estimate_from_row, imu_batch, track_set

from .test_node_paths import FakeIO, _received, steps  # noqa: F401 (steps: the fixture)

__all__ = ["steps"]


def _backend(rec, **kw):
    from nvbm.backend.node import BackendNode, BackendNodeOptions

    io = FakeIO()
    return BackendNode(rec.rig, Keys(), io, BackendNodeOptions(estimators=("tdkf",), **kw)), io


def _feed(io, st, seq0: int = 0) -> None:
    """Each (sample, tracks) as the front end sends them: the sample, then its tracks."""
    for j, (s, tr, t) in enumerate(st):
        now = time.time_ns()
        io.callbacks["imu"](_received("imu", imu_batch(s, seq0 + j + 1, now), now))
        io.callbacks["tracks"](_received("tracks", track_set(tr, t, seq0 + j + 1, now), now))


def _shifted(st, dt: float) -> list:
    """The steps ``dt`` later (sample and tracks times)."""
    out = []
    for s, tr, t in st:
        s2 = s.copy()
        s2["t"] += dt
        out.append((s2, tr, t + dt))
    return out


def _poison(io, t: float, seq: int) -> None:
    now = time.time_ns()
    io.callbacks["imu"](_received("imu", ImuBatch(seq, now, [t], [(0.0, 0.0, 9.81)], [(0.0, 0.0, 0.0)]), now))


def _clean_count(rec, st) -> int:
    node, io = _backend(rec)
    _feed(io, st)
    return len(io.sent["tdkf"])


@pytest.mark.parametrize("bad", [1e300, 1e6, -1e6, float("nan")])
def test_a_poisoned_imu_sample_first_or_midway_costs_the_filter_nothing(steps, bad):
    """(Before: after one sample at 1e300 or 1e6 every later sample was "older": 0 estimates; a NaN
    raised in the filter for every later sample.)"""
    rec, st = steps
    clean = _clean_count(rec, st)
    assert clean > 100
    node, io = _backend(rec)
    _poison(io, bad, 10_000)  # the first IMU sample the back end sees
    _feed(io, st[:60])
    _poison(io, bad, 10_001)  # and once the clock runs
    _feed(io, st[60:], seq0=60)
    assert len(io.sent["tdkf"]) == clean
    assert node.counters["time_dropped.imu"] == 2 and node.counters["errors"] == 0
    c = node.all_counters()
    assert c["clock.unsettled"] + c["clock.nonfinite"] + c["clock.ahead"] + c["clock.behind"] == 2


def test_a_replayed_source_restarts_the_filter_once_and_the_estimates_go_on(steps, caplog):
    rec, st = steps
    node, io = _backend(rec)
    _feed(io, _shifted(st, 2.0))  # a first pass that ends 2.8 s in
    n1 = len(io.sent["tdkf"])
    be1 = node.be
    with caplog.at_level("WARNING", logger="nvbm.backend.node"):
        _feed(io, st, seq0=len(st))  # the source again from its start
    assert node.be is not be1 and node.all_counters()["clock.restarts"] == 1
    assert [r.getMessage() for r in caplog.records if "started again" in r.getMessage()].__len__() == 1
    n2 = len(io.sent["tdkf"]) - n1
    assert n2 == n1  # nothing of the second pass lost: the restart's run is held, then used
    t2 = np.array([m.t_s for m in io.sent["tdkf"][n1:]])
    np.testing.assert_allclose(t2 + 2.0, [m.t_s for m in io.sent["tdkf"][:n1]])  # the second pass's times, in order
    assert node.counters["tracks_late"] == 0 and node.counters["time_dropped.imu"] == 0


def test_a_backlog_without_tracks_waits_once_not_once_per_sample(steps):
    """200 samples that arrive at once with no tracks: after one hold every prediction is out (before:
    one hold per sample -- 140k samples took ~45 min)."""
    rec, st = steps
    node, io = _backend(rec, hold_s=0.02)
    _feed(io, st[:100])  # initialised
    n0 = len(io.sent["tdkf"])
    s = st[100][0]
    t0 = float(s["t"][0])
    batch = make_imu(t0 + 0.005 * np.arange(200), np.tile([0.0, 0.0, 9.81], (200, 1)), np.zeros((200, 3)))
    now = time.time_ns()
    io.callbacks["imu"](_received("imu", imu_batch(batch, 500, now), now))
    node.step_filter(now + 30_000_000)  # one hold later (the node's loop calls this)
    assert len(io.sent["tdkf"]) == n0 + 200 and node.counters["tracks_missing"] == 200


def test_a_sample_does_not_wait_once_later_tracks_are_in(steps):
    """Tracks keep their order on one key: when tracks of a later sample are in, this sample's are lost."""
    rec, st = steps
    node, io = _backend(rec, hold_s=10.0)  # a hold that would never expire here
    _feed(io, st[:100])
    n0 = len(io.sent["tdkf"])
    s1, (s2, tr2, t2) = st[100][0], st[101]
    now = time.time_ns()
    io.callbacks["imu"](_received("imu", imu_batch(s1, 501, now), now))
    assert len(io.sent["tdkf"]) == n0  # waits for its tracks
    io.callbacks["tracks"](_received("tracks", track_set(tr2, t2, 502, now), now))  # sample 101's, not 100's
    assert len(io.sent["tdkf"]) == n0 + 1 and node.counters["tracks_missing"] == 1
    io.callbacks["imu"](_received("imu", imu_batch(s2, 502, now), now))
    assert len(io.sent["tdkf"]) == n0 + 2 and io.sent["tdkf"][-1].t_s == pytest.approx(t2)


def test_the_front_end_drops_a_poisoned_sample_and_restarts_on_a_replay(square3, caplog):
    from nvbm.frontend.node import FrontendNode
    from nvbm.messages.recording import open_recording

    rig = open_recording(square3).rig
    local, link = FakeIO(), FakeIO()
    node = FrontendNode(rig, Keys(), local, link, sync_s=0.0)
    g = np.array([[0.0, 0.0, 9.81]])

    def sample(seq: int, t: float) -> None:
        msg = imu_batch(make_imu([t], g, np.zeros((1, 3))), seq, time.time_ns())
        node.handle(_received("imu", msg, time.time_ns()))

    sample(1, 1e300)  # first: cannot set the clock
    for k in range(100):
        sample(k + 2, 0.005 * k)
    sample(200, 1e6)  # midway: held (the start of a jump?) until the next sample says otherwise
    assert node.clock.pending == 1
    sample(201, 0.5)
    assert node.stats.imu == 101 and node.stats.time_dropped["imu"] == 2
    assert len(link.sent["imu"]) == 101 and len(link.sent["tracks"]) == 101  # the dropped ones not relayed
    # an estimate far from this node's clock is not taken for the LTKF
    est = np.zeros(1, ESTIMATE_DTYPE)
    est[0]["t"], est[0]["qw"] = 1e6, 1.0
    node._on_estimate(_received("tdkf", estimate_from_row(est, "tdkf", 1, 1, compute_ms=0.1, origin_stamp_ns=1,
                                                          feedback=True), time.time_ns()))
    assert node._feedback is None and node.stats.time_dropped["tdkf"] == 1 and node.stats.feedback_rx == 0
    fe1 = node.fe
    with caplog.at_level("WARNING", logger="nvbm.frontend.node"):
        for k in range(60):  # the source again, 2 s earlier
            sample(k + 1, -2.0 + 0.005 * k)
    assert node.fe is not fe1 and node.clock.stats["restarts"] == 1 and node.stats.imu == 161
    assert sum("started again" in r.getMessage() for r in caplog.records) == 1
    assert node._done == {"events": 0, "imu": 50}  # the player's order starts again: from the restart's run (1..50)


def _estimate(seq: int, t: float, source: str = "tdkf") -> Estimate:
    return Estimate(seq, 1, source, t, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0), [0.0] * 9, 2, 4, 0.1, 1)


def test_the_station_keeps_a_series_free_of_poison_and_starts_it_afresh_on_a_replay():
    from nvbm.station.live import StationState

    st = StationState()
    seq = 0
    for t in [1e300] + [0.005 * k for k in range(400)] + [1e6]:  # 2 s with a bad first and a bad last sample
        seq += 1
        st.on_estimate(_estimate(seq, t), 0)
    assert st.estimates("tdkf").shape[0] == 400 and st.time_dropped["tdkf"] == 1  # (1e6 still held: pending)
    for k in range(100):  # the same source again from its start (its publisher goes on counting)
        seq += 1
        st.on_estimate(_estimate(seq, 0.005 * k), 0)
    rows = st.estimates("tdkf")
    np.testing.assert_allclose(rows["t"], 0.005 * np.arange(100))  # only the second pass
    rep = st.report()
    e = rep["estimates"]["tdkf"]
    assert (e["received"], e["expected"], e["restarts"], e["time_dropped"]) == (100, 100, 1, 2)
    # truth: one series of its own, per sample
    st.on_truth(TruthBatch(1, 1, [0.0, 0.005, 1e9], [(0.0, 0.0, 0.0)] * 3, [(0.0, 0.0, 0.0, 1.0)] * 3))
    st.on_truth(TruthBatch(2, 1, [0.01 + 0.005 * k for k in range(10)], [(0.0, 0.0, 0.0)] * 10,
                           [(0.0, 0.0, 0.0, 1.0)] * 10))
    # 1e9 broke the settling run of the first two samples: all three dropped, the next ten settle the clock
    assert st.truth.n == 10 and st.truth.view["t"].max() < 1.0 and st.report()["time_dropped"]["truth"] == 3
