"""Bytes per stored record (tracemalloc): a node's ``HopLog`` stamp record and the station's estimate.

    python bench/memcost.py              # 131072 records each (a full growth step of the arrays)
    python bench/memcost.py --n 100000

``HopLog``: ``n`` records of 5 stamps (the back end's path) into one stream, ``max_n`` above ``n``.
Station: ``n`` estimates of one source through ``StationState.on_stream`` + ``on_estimate`` (no
recorder; the MCAP is written to disk), plus with ``--truth`` one ground-truth pose per estimate.
Prints the traced growth per record (what the series keep; the messages themselves are freed).
"""

from __future__ import annotations

import argparse
import gc
import tracemalloc

import numpy as np

from nvbm.messages.transport import HopLog
from nvbm.messages.wire import Estimate, TruthBatch
from nvbm.station.live import StationState


def per_record(fill, n: int) -> float:
    gc.collect()
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    keep = fill(n)
    gc.collect()
    after = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    del keep
    return (after - before) / n


def hoplog(n: int):
    h = HopLog(("origin", "recv", "picked", "start", "publish"),
               {"link": ("origin", "recv"), "all": ("origin", "publish")}, max_n=max(n, 200_000))
    base = 1_700_000_000_000_000_000
    for k in range(n):
        t = base + k * 5_000_000
        h.add("tdkf", t, t + 1_000_123, t + 1_100_456, t + 1_200_789, t + 2_000_000 + k % 977)
    return h


def station(n: int, truth: bool = False):
    st = StationState()
    rng = np.random.default_rng(0)
    q = (0.0, 0.0, 0.0, 1.0)
    cov = [1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-4]
    base = 1_700_000_000_000_000_000
    for k in range(n):
        t_s = k * 0.005
        origin = base + k * 5_000_000
        stamp = origin + 1_000_000 + int(rng.integers(0, 500_000))
        recv = stamp + 400_000 + int(rng.integers(0, 300_000))
        m = Estimate(k + 1, stamp, "tdkf", t_s, (float(k), 0.5, 1.0), q, (0.1, 0.2, 0.3), cov, 2, 7,
                     float(rng.uniform(0.1, 1.0)), origin)
        st.on_stream("tdkf", 300, recv)
        st.on_estimate(m, recv)
        if truth:
            st.on_truth(TruthBatch(k + 1, stamp, [t_s], [(float(k), 0.5, 1.0)], [q]))
    return st


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=131072)
    args = ap.parse_args()
    print(f"HopLog record (5 stamps): {per_record(hoplog, args.n):7.1f} B")
    print(f"station estimate:         {per_record(station, args.n):7.1f} B")
    print(f"station estimate + truth: {per_record(lambda n: station(n, True), args.n):7.1f} B")


if __name__ == "__main__":
    main()
