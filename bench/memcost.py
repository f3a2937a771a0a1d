"""Bytes per stored record (tracemalloc): a node's ``HopLog`` stamp record and the station's estimate.

    python bench/memcost.py              # 131072 records each (a full growth step of the arrays)
    python bench/memcost.py --n 100000

``HopLog``: ``n`` records of 5 stamps (the back end's path) into one stream, ``max_n`` above ``n``.
Station: ``n`` estimates of one source through ``StationState.on_stream`` + ``on_estimate`` (no
recorder; the MCAP is written to disk), plus one ground-truth pose per estimate in the second
line. Prints the traced growth per record (what the series keep; the messages themselves are
freed). The station's series hold fixed rings (the "fixed" figure: a state whose rings are full)
and write every row to a file: the growth per estimate after that is its memory's growth with
the run, the files' bytes per estimate what a run costs on disk until its end.
"""

from __future__ import annotations

import argparse
import gc
import tracemalloc

import numpy as np

from nvbm.messages.transport import HopLog
from nvbm.messages.wire import Estimate, TruthBatch
from nvbm.messages.events import ESTIMATE_DTYPE, POSE_DTYPE
from nvbm.station.live import _RX_DTYPE, KEEP_ROWS, StationState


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


def station(n: int, truth: bool = False, st: StationState | None = None, k0: int = 0):
    st = st or StationState()
    rng = np.random.default_rng(0)
    q = (0.0, 0.0, 0.0, 1.0)
    cov = [1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-4]
    base = 1_700_000_000_000_000_000
    for k in range(k0, k0 + n):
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


def station_after_rings(n: int, truth: bool) -> tuple[float, float, float]:
    """(bytes of a state with one source and its rings full, bytes grown per estimate after that, bytes
    per estimate in its files)."""
    warm = KEEP_ROWS + 1024  # the rings full
    fixed = per_record(lambda _n: station(warm, truth), 1)
    st = station(warm, truth)
    grown = per_record(lambda m: station(m, truth, st, warm), n)
    disk = (ESTIMATE_DTYPE.itemsize + _RX_DTYPE.itemsize + (POSE_DTYPE.itemsize if truth else 0))
    return fixed, grown, disk


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=131072)
    args = ap.parse_args()
    print(f"HopLog record (5 stamps): {per_record(hoplog, args.n):7.1f} B")
    station(300, True)  # the one-time costs (imports, caches) out of the figures
    for label, truth in (("station estimate:        ", False), ("station estimate + truth:", True)):
        fixed, grown, disk = station_after_rings(args.n, truth)
        print(f"{label} {grown:7.1f} B in memory once the rings are full ({fixed / 1e6:.1f} MB fixed), "
              f"{disk} B on disk")


if __name__ == "__main__":
    main()
