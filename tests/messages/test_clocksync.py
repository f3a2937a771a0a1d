"""messages/clocksync.py: NTP exchanges with a known offset, drift and asymmetric random delays give the
offset back to within the stated tolerance and the drift to within a few ppm; bad stamps are refused."""

from __future__ import annotations

import numpy as np
import pytest

from nvbm.messages.clocksync import ClockSyncConfig, ClockSyncError, ClockSyncEstimator, NodeClock, exchange


def _simulate(est, *, offset, drift, seconds, rate_hz=5.0, fwd=(0.001, 0.002), back=(0.001, 0.008), seed=0,
              t0=100.0, outliers=0.0):
    """The asker's clock is the true time; the answerer's runs offset + drift (t - t0) ahead. Delays: a floor
    plus an exponential (mean: the second number), different each way; ``outliers``: the fraction of exchanges
    with 50-300 ms of queueing on one way."""
    rng = np.random.default_rng(seed)
    t4 = t0
    for k in range(int(seconds * rate_hz)):
        t1 = t0 + k / rate_hz
        d_f = fwd[0] + rng.exponential(fwd[1])
        d_b = back[0] + rng.exponential(back[1])
        if rng.random() < outliers:
            d_f += rng.uniform(0.05, 0.3)
        T2 = t1 + d_f
        t2 = T2 + offset + drift * (T2 - t0)
        t3 = t2 + 2e-5
        t4 = T2 + 2e-5 + d_b
        est.add(t1, t2, t3, t4)
    return t4, offset + drift * (t4 - t0)


def test_one_exchange_bounds_the_offset_by_half_its_delay():
    theta, delay = exchange(10.0, 10.3, 10.3001, 10.0101)
    assert delay == pytest.approx(0.0100)
    assert theta == pytest.approx(0.5 * (0.3 + (10.3001 - 10.0101)))  # ((t2-t1)+(t3-t4))/2
    # whatever the split of the 10 ms: a true offset between 0.29 (all of it on the way out) and 0.30 s
    for out_s in (0.0, 0.003, 0.01):
        assert abs(theta - (0.3 - out_s)) <= delay / 2 + 1e-12


@pytest.mark.parametrize("seed", range(4))
def test_offset_and_drift_recovered_with_asymmetric_delays(seed):
    # 0.25 s offset, 40 ppm drift; forward delays 1 ms + exp(2 ms), back 1 ms + exp(8 ms): a naive
    # single exchange would be off by ~3 ms on average (half the mean asymmetry)
    est = ClockSyncEstimator(ClockSyncConfig(window_s=300.0))
    t, truth = _simulate(est, offset=0.25, drift=40e-6, seconds=300.0, seed=seed)
    assert abs(est.offset_s(t) - truth) < 0.5e-3  # tolerance: 0.5 ms
    assert est.drift * 1e6 == pytest.approx(40.0, abs=3.0)  # tolerance: 3 ppm
    assert est.min_delay_s < 0.004
    c = est.counters()
    assert c["clock.exchanges"] == 1500 and c["clock.rejected"] == 0


def test_default_window_tracks_a_drifting_clock():
    est = ClockSyncEstimator()  # 60 s window
    t, truth = _simulate(est, offset=-1.5, drift=-80e-6, seconds=600.0, seed=7)
    assert abs(est.offset_s(t) - truth) < 1e-3  # tolerance 1 ms after 10 minutes at -80 ppm (48 ms drifted)
    assert est.drift * 1e6 == pytest.approx(-80.0, abs=15.0)  # tolerance 15 ppm with the 60 s window
    # ... and extrapolates: 10 s on, the line is still within a millisecond
    assert abs(est.offset_s(t + 10.0) - (truth - 80e-6 * 10.0)) < 1.5e-3


def test_congested_exchanges_do_not_move_the_estimate():
    est = ClockSyncEstimator(ClockSyncConfig(window_s=120.0))
    t, truth = _simulate(est, offset=0.02, drift=0.0, seconds=120.0, seed=3, outliers=0.4)
    assert abs(est.offset_s(t) - truth) < 1e-3  # tolerance 1 ms with 40 % of the exchanges queued 50-300 ms
    naive = np.mean([th for _t, th, _d in est._ex])  # every exchange alike: tens of ms off
    assert abs(naive - truth) > 10e-3


def test_before_the_drift_span_the_offset_is_a_constant():
    est = ClockSyncEstimator()
    assert est.offset_s() is None and not est.ready and est.drift == 0.0
    t, truth = _simulate(est, offset=0.1, drift=0.0, seconds=2.0)
    assert est.ready and est.drift == 0.0
    assert abs(est.offset_s(t) - truth) < 2e-3  # 10 exchanges: within 2 ms


def test_bad_stamps_are_refused_and_counted():
    est = ClockSyncEstimator()
    assert not est.add(1.0, float("nan"), 2.0, 1.1)
    assert not est.add(1.0, 2.0, 1.9, 1.1)  # answered before asked
    assert not est.add(1.0, 2.0, 2.0, 0.9)  # back before it left
    assert not est.add(1.0, 5.0, 5.0, 3.0)  # a 2 s round trip (over max_delay_s)
    assert est.rejected == 4 and est.n == 0 and est.offset_s() is None
    assert est.add(1.0, 5.0, 5.0, 1.01)
    assert est.offset_s() == pytest.approx(3.995)


@pytest.mark.parametrize("kw, msg", [({"window_s": 0}, "window_s = 0"), ({"keep_fraction": 1.5}, "keep_fraction"),
                                     ({"max_exchanges": 1}, "max_exchanges"), ({"max_delay_s": float("inf")}, "max_delay_s")])
def test_bad_config(kw, msg):
    with pytest.raises(ClockSyncError, match=msg):
        ClockSyncConfig(**kw)


def test_node_clock_offset():
    import time

    c = NodeClock(2.5)
    assert abs(c.now_ns() - time.time_ns() - 2_500_000_000) < 50_000_000
    for bad in (float("nan"), float("inf"), "1", True):
        with pytest.raises(ClockSyncError, match="--clock-offset-s"):
            NodeClock(bad)
