"""StreamClock (the nodes' input boundary) and RateLimitedLog: pure, no Zenoh, seeded."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from nvbm.messages.ratelimit import RateLimitedLog
from nvbm.messages.streamclock import JUMP, RESTART, SETTLED, ClockConfig, StreamClock

DT = 0.005  # 200 Hz


def _feed(clock: StreamClock, ts) -> tuple[list, list, list]:
    """(accepted items, (item, reason) dropped, events) of checking each t with itself as the item."""
    acc, drop, events = [], [], []
    for t in ts:
        a = clock.check(t, t)
        acc += a.accepted
        drop += a.dropped
        if a.event:
            events.append(a.event)
    return acc, drop, events


def _settled(t0: float = 10.0, n: int = 20) -> tuple[StreamClock, list[float]]:
    c = StreamClock()
    ts = [t0 + k * DT for k in range(n)]
    acc, drop, events = _feed(c, ts)
    assert acc == ts and drop == [] and events == [SETTLED]
    return c, ts


def test_a_stream_settles_after_agreeing_samples_and_loses_none_of_them():
    c = StreamClock(ClockConfig(settle_n=5))
    ts = [1.0 + k * DT for k in range(8)]
    for k in range(4):  # held until five agree
        a = c.check(ts[k], ts[k])
        assert a.accepted == () and a.dropped == () and c.pending == k + 1 and c.t is None
    a = c.check(ts[4], ts[4])
    assert a.accepted == tuple(ts[:5]) and a.event == SETTLED and c.t == ts[4]
    assert c.check(ts[5], ts[5]).accepted == (ts[5],)  # then one at a time
    assert c.stats["accepted"] == 6 and c.dropped == 0


@pytest.mark.parametrize("bad", [1e300, 1e6, -1e6])
def test_a_bad_first_sample_cannot_set_the_clock(bad):
    c = StreamClock()
    ts = [bad] + [2.0 + k * DT for k in range(10)]
    acc, drop, events = _feed(c, ts)
    assert acc == ts[1:] and drop == [(bad, "unsettled")] and events == [SETTLED]
    assert c.t == pytest.approx(ts[-1]) and c.stats["unsettled"] == 1


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_times_are_dropped_before_and_after_settling(bad):
    c = StreamClock()
    acc, drop, _ = _feed(c, [bad, 1.0, 1.005, bad, 1.01, 1.015, 1.02, bad, 1.025])
    assert acc == [1.0, 1.005, 1.01, 1.015, 1.02, 1.025]  # the settling run is not broken by them
    assert len(drop) == 3 and all(r == "nonfinite" for _i, r in drop) and c.stats["nonfinite"] == 3
    assert c.t == 1.025


@pytest.mark.parametrize("bad", [1e300, 1e6, 12.0, -1e6, 8.0])
def test_one_sample_far_from_the_clock_is_dropped_and_the_stream_goes_on(bad):
    c, ts = _settled()
    later = [ts[-1] + k * DT for k in range(1, 30)]
    acc, drop, events = _feed(c, [bad] + later)
    assert acc == later and events == []
    assert drop == [(bad, "ahead" if bad > ts[-1] else "behind")]
    assert c.t == pytest.approx(later[-1]) and c.pending == 0


def test_jitter_and_small_disorder_within_the_tolerance_are_accepted():
    rng = np.random.default_rng(3)
    c, ts = _settled()
    t = ts[-1] + DT * np.arange(1, 2001) + rng.uniform(-0.4, 0.4, 2000)  # +-0.4 s around 200 Hz: out of order too
    acc, drop, events = _feed(c, t.tolist())
    assert acc == t.tolist() and drop == [] and events == []
    assert c.t == pytest.approx(t.max())  # the clock is the newest accepted time


def test_a_run_of_consistent_samples_behind_is_a_restart_released_whole():
    """The same recording replayed into a running node: 49 samples are held, the 50th restarts the clock
    and all 50 are released (the caller re-initialises first); nothing is dropped."""
    c, ts = _settled(t0=0.0, n=600)  # 3 s
    replay = [k * DT for k in range(60)]
    got = [c.check(t, t) for t in replay]
    assert all(a.accepted == () and a.dropped == () for a in got[:49])
    assert got[49].event == RESTART and got[49].accepted == tuple(replay[:50])
    assert got[49].gap_s == pytest.approx(replay[49] - ts[-1])
    assert [a.accepted for a in got[50:]] == [(t,) for t in replay[50:]]
    assert c.stats["restarts"] == 1 and c.dropped == 0 and c.t == replay[-1]


def test_a_short_stale_burst_behind_is_dropped_not_a_restart():
    c, ts = _settled(t0=5.0, n=100)
    stale = [1.0 + k * DT for k in range(20)]  # 20 old samples delivered late, then the stream goes on
    after = [ts[-1] + k * DT for k in range(1, 10)]
    acc, drop, events = _feed(c, stale + after)
    assert acc == after and events == [] and c.stats["restarts"] == 0
    assert [i for i, _r in drop] == stale and {r for _i, r in drop} == {"behind"}


def test_a_gap_ahead_is_a_jump_after_a_few_consistent_samples():
    """A link outage: the stream resumes 5 s later; five samples are held, then accepted (not dropped)."""
    c, ts = _settled(t0=0.0, n=40)
    resumed = [ts[-1] + 5.0 + k * DT for k in range(10)]
    got = [c.check(t, t) for t in resumed]
    assert all(a.accepted == () for a in got[:4])
    assert got[4].event == JUMP and got[4].accepted == tuple(resumed[:5])
    assert got[4].gap_s == pytest.approx(5.0 + 4 * DT)
    assert c.stats["jumps"] == 1 and c.dropped == 0


def test_a_run_broken_by_one_that_fits_neither_is_dropped():
    c, ts = _settled(t0=100.0, n=10)
    acc, drop, events = _feed(c, [50.0 + k * DT for k in range(10)] + [10.0 + k * DT for k in range(10)])
    assert acc == [] and events == [] and len(drop) == 10 and c.pending == 10  # the first run dropped, the second held
    assert c.counters()["clock.behind"] == 10 and c.counters()["clock.pending"] == 10


def test_a_poisoned_burst_ahead_heals_by_a_restart():
    """Even five consistent bad samples (a jump to 1e6) cost one re-initialisation, not the stream."""
    c, ts = _settled(t0=0.0, n=20)
    acc, drop, events = _feed(c, [1e6 + k * DT for k in range(5)] + [ts[-1] + k * DT for k in range(1, 80)])
    assert events == [JUMP, RESTART] and drop == []
    assert c.t == pytest.approx(ts[-1] + 79 * DT)


def test_near_does_not_move_the_clock():
    c = StreamClock()
    assert not c.near(1.0)  # no clock yet
    _feed(c, [1.0 + k * DT for k in range(5)])
    assert c.near(1.5) and c.near(0.1) and not c.near(3.0) and not c.near(float("nan"))
    assert c.t == pytest.approx(1.02)


def test_config_is_checked():
    for bad in (dict(tolerance_s=0.0), dict(tolerance_s=float("nan")), dict(settle_n=0), dict(restart_n=2.5)):
        with pytest.raises(ValueError, match="ClockConfig"):
            ClockConfig(**bad)


def test_rate_limited_log_writes_once_per_interval_per_key_and_says_how_many_were_left_out(caplog):
    now = [0.0]
    rl = RateLimitedLog(logging.getLogger("test.ratelimit"), interval_s=1.0, clock=lambda: now[0])
    with caplog.at_level(logging.WARNING, logger="test.ratelimit"):
        written = []
        for k in range(2500):  # 2,500 bad samples in 2.5 s on one key, one on another
            now[0] = k * 0.001
            written.append(rl.warning("imu/ahead", "dropped sample %d", k))
        assert rl.warning("tracks/behind", "other key")
    lines = [r.getMessage() for r in caplog.records]
    assert sum(written) == 3 and lines[:3] == ["dropped sample 0", "dropped sample 1000 [999 more like it not logged "
                                               "in the last 1 s]", "dropped sample 2000 [999 more like it not logged "
                                               "in the last 1 s]"]
    assert lines[3] == "other key"


def test_rate_limited_exception_carries_the_traceback(caplog):
    now = [0.0]
    rl = RateLimitedLog(logging.getLogger("test.ratelimit"), clock=lambda: now[0])
    with caplog.at_level(logging.ERROR, logger="test.ratelimit"):
        for _ in range(100):
            try:
                raise ValueError("bad sample")
            except ValueError:
                rl.exception("err", "handler failed")
    assert len(caplog.records) == 1 and caplog.records[0].exc_info[0] is ValueError
