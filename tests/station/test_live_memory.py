"""The station keeps each estimate's receive time and latencies in compact numpy rows: the report,
the live snapshot and the outages are those of the values computed per message (a reference here
keeps them in plain lists), and an estimate costs a bounded number of bytes. Seeded synthetic runs."""

from __future__ import annotations

import gc
import tracemalloc

import numpy as np
import pytest

from nvbm.messages.wire import Estimate, TruthBatch
from nvbm.station.live import LIVE_ROWS, StationState, _since

BASE_NS = 1_700_000_000_000_000_000
Q = (0.0, 0.0, 0.0, 1.0)
COV = [1e-4, 0, 0, 0, 2e-4, 0, 0, 0, 3e-4]


def feed(st, seed: int, n: int = 3000, ref: dict | None = None) -> int:
    """A run into ``st``: tdkf estimates at 200 Hz (one silence of 0.8 s, a few samples far off the
    clock, then its publisher restarting: seq and time from the start), smoother estimates at 10 Hz,
    the ground truth in batches of 4 poses. ``ref[source]`` collects (recv_ns, latency, to_publish,
    compute) of the estimates fed (those after the last restart for tdkf). Returns a "now" after the end."""
    rng = np.random.default_rng(seed)
    recv = BASE_NS
    seq = {"tdkf": 0, "smoother": 0}
    for k in range(n):
        t_s = 0.005 * (k if k < 2 * n // 3 else k - 2 * n // 3)  # tdkf's source starts again at 2/3
        if k == 2 * n // 3:
            seq["tdkf"] = 0
            if ref is not None:
                ref["tdkf"] = []  # the series starts afresh
        recv += 5_000_000 + int(rng.integers(-500_000, 500_000)) + (800_000_000 if k == n // 3 else 0)
        sources = ["tdkf"] + (["smoother"] if k % 20 == 0 and k < 2 * n // 3 else [])
        for src in sources:
            seq[src] += 1
            origin = recv - int(rng.integers(2_000_000, 60_000_000))
            stamp = origin + int(rng.integers(100_000, 1_000_000))
            t = t_s + (50.0 if src == "tdkf" and k in (100, 1700) else 0.0)  # far off the clock: dropped
            p = (float(rng.normal()), float(rng.normal()), 1.0 + 0.01 * k)
            m = Estimate(seq[src], stamp, src, t, p, Q, (0.1, 0.2, 0.3), COV, int(rng.integers(0, 4)),
                         int(rng.integers(0, 30)), float(rng.exponential(0.5)), origin)
            st.on_stream(src, 300, recv)
            st.on_estimate(m, recv)
            if ref is not None and t == t_s:
                ref.setdefault(src, []).append((recv, (recv - origin) * 1e-6, (stamp - origin) * 1e-6, m.compute_ms))
        if k % 4 == 0 and k < 2 * n // 3:
            ts = [0.005 * (k + j) for j in range(4)]
            st.on_truth(TruthBatch(k, recv, ts, [(0.0, 0.0, 1.0 + 0.01 * (k + j)) for j in range(4)], [Q] * 4))
    return recv + 100_000_000


@pytest.mark.parametrize("seed", [0, 1])
def test_report_snapshot_and_outages_are_those_of_the_values_per_message(seed):
    st, ref = StationState(), {}
    now = feed(st, seed, ref=ref)
    rep, snap = st.report(t_start_s=0.0), st.snapshot(now)
    assert rep["estimates"]["tdkf"]["restarts"] == 1 and rep["estimates"]["tdkf"]["time_dropped"] == 2
    for src, rows in ref.items():
        recv, lat, pub, comp = (np.array(c) for c in zip(*rows))
        assert rep["estimates"][src]["received"] == len(rows) == st.estimates(src).shape[0]
        L = rep["latency_ms"][src]
        assert L["n"] == len(rows)
        assert (L["p50"], L["p99"], L["max"]) == (np.percentile(lat, 50), np.percentile(lat, 99), lat.max())
        assert (L["to_publish_p50"], L["to_publish_p99"]) == (np.percentile(pub, 50), np.percentile(pub, 99))
        assert (L["compute_p50"], L["compute_p99"]) == (np.percentile(comp, 50), np.percentile(comp, 99))
        assert (L["transit_p50"], L["transit_max"]) == (np.percentile(lat - pub, 50), (lat - pub).max())
        s = snap["sources"][src]
        assert (s["latency_p50_ms"], s["latency_p99_ms"]) == (np.percentile(lat[-LIVE_ROWS:], 50),
                                                              np.percentile(lat[-LIVE_ROWS:], 99))
        assert s["silent_s"] == (now - int(recv[-1])) * 1e-9
        gaps = np.flatnonzero(np.diff(recv) * 1e-9 > 0.5)
        assert [g["from_wall_s"] for g in rep["outages"][src]] == [(recv[i] - st.t0_ns) * 1e-9 for i in gaps]
    # the 0.8 s silence was before tdkf's restart (its series started afresh) and between two smoother estimates
    assert rep["outages"]["tdkf"] == [] and len(rep["outages"]["smoother"]) == 1


@pytest.mark.parametrize("n", [0, 1, 255, 256, 257, 5000])
def test_since_is_the_rows_at_or_after_the_cut(n):
    rng = np.random.default_rng(n)
    rows = np.zeros(n, [("t", np.float64), ("x", np.int64)])
    rows["t"] = np.sort(rng.uniform(0, 100, n))
    rows["x"] = np.arange(n)
    for cut in (-1.0, 0.0, 37.5, 98.0, 99.99, 200.0):
        assert _since(rows, cut).tobytes() == rows[rows["t"] >= cut].tobytes()


def test_bytes_per_estimate_are_bounded():
    """16384 estimates of one source: under 200 bytes an estimate (the 114-byte ESTIMATE_DTYPE row and the
    32-byte receive row would be 146; the rows are in fixed rings and a file: test_station_bounded.py)."""
    st = StationState()
    msgs = [Estimate(k + 1, BASE_NS + k, "tdkf", 0.005 * k, (1.0, 2.0, 3.0), Q, (0.1, 0.2, 0.3), COV, 2, 7,
                     0.25 + 1e-6 * k, BASE_NS + k - 3_000_000) for k in range(16384)]
    for k, m in enumerate(msgs[:256]):  # the arrays and the clock exist: what follows is the series growing
        st.on_estimate(m, BASE_NS + 5_000_000 * k)
    msgs = msgs[256:]
    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for k, m in enumerate(msgs):
            st.on_estimate(m, BASE_NS + 5_000_000 * (256 + k))
        gc.collect()
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    assert st.sources["tdkf"].rows.n == 16384
    assert grown / len(msgs) < 200, f"{grown / len(msgs):.1f} bytes an estimate"
