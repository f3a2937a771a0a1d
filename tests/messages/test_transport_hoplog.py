"""HopLog keeps the newest ``max_n`` records of each stream in a numpy ring: the summary is the one of
those records (checked against a reference that keeps them as tuples in a bounded deque), across the
ring's growth steps and after it wrapped, and a record costs a few bytes a stamp."""

from __future__ import annotations

import gc
import tracemalloc
from collections import deque

import numpy as np
import pytest

from nvbm.messages.transport import HopLog

STAMPS = ("origin", "recv", "picked", "publish")
HOPS = {"link": ("origin", "recv"), "wait": ("recv", "picked"), "all": ("origin", "publish")}


def _reference(rows: dict[str, deque]) -> dict:
    out = {}
    for stream, q in rows.items():
        a = np.asarray(list(q), dtype=np.int64)
        d: dict = {"n": int(a.shape[0])}
        for hop, (x, y) in HOPS.items():
            ms = (a[:, STAMPS.index(y)] - a[:, STAMPS.index(x)]) * 1e-6
            d[hop] = {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)), "max": float(ms.max())}
        out[stream] = d
    return out


@pytest.mark.parametrize("max_n, n", [(1, 5), (100, 99), (100, 100), (100, 101), (1500, 1500), (1500, 4321),
                                      (3000, 2049), (5000, 12_345)])
def test_summary_is_the_newest_max_n_records(max_n, n):
    rng = np.random.default_rng(max_n + n)
    h = HopLog(STAMPS, HOPS, max_n=max_n)
    ref: dict[str, deque] = {}
    base = 1_700_000_000_000_000_000
    for k in range(n):
        stream = "tdkf" if rng.random() < 0.8 else "smoother"
        d = rng.integers(0, 50_000_000, 3)  # each stamp after the one before: ns, up to 50 ms a hop
        rec = (base + k * 5_000_000, base + k * 5_000_000 + int(d[0]), base + k * 5_000_000 + int(d[:2].sum()),
               base + k * 5_000_000 + int(d.sum()))
        h.add(stream, *rec)
        ref.setdefault(stream, deque(maxlen=max_n)).append(rec)
    got = h.summary()
    assert got == _reference(ref)
    assert got["tdkf"]["n"] == min(max_n, len(ref["tdkf"])) <= max_n


def test_wrapped_ring_drops_the_oldest():
    """The first records are the slow ones; once the ring wrapped, none of them is left."""
    h = HopLog(("a", "b"), {"ab": ("a", "b")}, max_n=2000)
    for k in range(2000):
        h.add("x", 0, 1_000_000_000)  # 1000 ms
    for k in range(2000):
        h.add("x", 0, (k + 1) * 1_000_000)  # 1 .. 2000 ms, overwriting every slow one
    s = h.summary()["x"]
    assert s["n"] == 2000
    assert s["ab"]["max"] == pytest.approx(2000.0) and s["ab"]["p50"] == pytest.approx(1000.5)
    h.add("x", 0, 5_000_000_000)  # overwrites the 1 ms record
    s = h.summary()["x"]
    assert s["n"] == 2000 and s["ab"]["max"] == pytest.approx(5000.0)
    assert s["ab"]["p50"] == pytest.approx(np.percentile(np.r_[np.arange(2, 2001), 5000.0], 50))


def test_no_records_no_stream():
    h = HopLog(STAMPS, HOPS)
    assert h.summary() == {}
    with pytest.raises(ValueError, match="outside"):
        HopLog(("a",), {"ab": ("a", "b")})


def test_bytes_per_record_are_a_few_per_stamp():
    """100k records of 5 stamps (the back end's path), the bound above them: under 100 bytes a record
    (8 a stamp and the ring's growth headroom; Python tuples of the same ints take ~290)."""
    n = 100_000
    h = HopLog(("a", "b", "c", "d", "e"), {"ae": ("a", "e")}, max_n=200_000)
    base = 1_700_000_000_000_000_000
    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for k in range(n):
            t = base + 5_000_000 * k
            h.add("tdkf", t, t + 1, t + 2, t + 3, t + 4 + k)
        gc.collect()
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    assert grown / n < 100, f"{grown / n:.1f} bytes a record"
    assert h.summary()["tdkf"]["n"] == n
