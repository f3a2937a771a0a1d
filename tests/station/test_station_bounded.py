"""The station's memory does not grow with the run, and nothing is lost for it.

Its series keep the newest rows in fixed rings and every row in a file read back at the end
(``station.live._Kept``); the MCAP writer's chunk indexes go to a file too
(``station.recorder._SpilledChunkIndexes``). Fed 100,000 filter estimates (plus the smoother's,
the ground truth and the IMU) through the node's handler in-process, no Zenoh: the memory traced
after the first 20,000 stays put, and the outputs hold every estimate fed. Seeded synthetic data.
"""

from __future__ import annotations

import filecmp
import gc
import json
import tracemalloc

import numpy as np
import pytest
from mcap.reader import make_reader

from nvbm.evaluation.metrics import pose_metrics
from nvbm.messages.events import ESTIMATE_DTYPE, POSE_DTYPE, estimates_to_poses
from nvbm.messages.keys import Keys
from nvbm.messages.outputs import read_tum
from nvbm.messages.transport import Received
from nvbm.messages.wire import Estimate, ImuBatch, TruthBatch
from nvbm.station.live import _Kept
from nvbm.station.node import StationNode
from nvbm.station.recorder import McapRecorder

BASE_NS = 1_700_000_000_000_000_000
COV = [1e-4, 0, 0, 0, 2e-4, 0, 0, 0, 3e-4]


class FakeIO:
    stats: dict = {}

    def subscribe(self, stream, key, cls, callback=None):
        pass

    def watch_alive(self, cb):
        pass


N = 100_000  # filter estimates (200 Hz: 500 s); the smoother's every 4th step


class Run:
    """A seeded 200 Hz run, its values drawn up front (so that feeding it allocates nothing that
    stays, and the reference is built afterwards): a tdkf estimate each step, a smoother one every
    4th, 20 truth poses every 20th; one silence of 0.8 s at step 50,000."""

    def __init__(self, seed: int):
        rng = np.random.default_rng(seed)
        k = np.arange(N)
        self.recv = BASE_NS + 5_000_000 * k + np.where(k >= 50_000, 800_000_000, 0)
        self.lag = rng.integers(1_000_000, 9_000_000, (2, N))  # origin -> station, ns
        self.noise = 1e-3 * rng.normal(size=(2, N, 2))
        self.compute = rng.uniform(0.1, 1.0, (2, N))

    @staticmethod
    def pose(k):
        return (0.01 * k, 1.0, 2.0), (0.0, 0.0, float(np.sin(1e-4 * k)), float(np.cos(1e-4 * k)))

    def sources(self, k: int):
        return ("tdkf",) + (("smoother",) if k % 4 == 0 else ())

    def estimate(self, i: int, src: str, k: int) -> Estimate:
        p, q = self.pose(k)
        origin = int(self.recv[k] - self.lag[i, k])
        return Estimate(k + 1 if i == 0 else k // 4 + 1, origin + 500_000, src, 0.005 * k,
                        (p[0] + self.noise[i, k, 0], p[1] + self.noise[i, k, 1], p[2]), q, (0.1, 0.2, 0.3), COV, 2,
                        7, float(self.compute[i, k]), origin)

    def feed(self, node: StationNode, k0: int, k1: int) -> None:
        for k in range(k0, k1):
            recv = int(self.recv[k])
            for i, src in enumerate(self.sources(k)):
                node.handle(Received(src, self.estimate(i, src, k), recv, 268))
            if k % 20 == 0:
                ps, qs = zip(*(self.pose(k + j) for j in range(20)))
                node.handle(Received("truth", TruthBatch(k // 20 + 1, recv, [0.005 * (k + j) for j in range(20)],
                                                         list(ps), list(qs)), recv, 773))

    def reference(self, src: str):
        """The ESTIMATE_DTYPE rows and latencies (ms) fed of ``src``."""
        i = 0 if src == "tdkf" else 1
        ks = [k for k in range(N) if src in self.sources(k)]
        rows = np.concatenate([self.estimate(i, src, k).row() for k in ks])
        return rows, self.lag[i, ks] * 1e-6

    def truth(self) -> np.ndarray:
        gt = np.zeros(N, POSE_DTYPE)
        for k in range(N):
            p, q = self.pose(k)
            gt[k] = (0.005 * k, *p, *q)
        return gt


def test_station_memory_stays_put_over_100000_estimates_and_keeps_them_all(tmp_path):
    """The in-memory stores (the recorder apart: tested below) after 40,000 steps and after 100,000."""
    node = StationNode(Keys("nvbm", "uav", "rover"), FakeIO(), tmp_path / "live", record=False)
    run = Run(3)
    run.feed(node, 0, 20_000)  # past the first ring's worth: every ring and the clocks are full
    tracemalloc.start()
    try:
        run.feed(node, 20_000, 40_000)  # what the rate windows hold now was allocated while traced
        gc.collect()
        before = tracemalloc.get_traced_memory()[0]
        run.feed(node, 40_000, N)
        gc.collect()
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    # 60,000 + 15,000 estimates, 3,000 truth batches and an outage: the growing arrays of earlier
    # releases took ~150 B an estimate (11 MB here)
    assert grown < 4096, f"{grown} bytes grown"

    rep = node.finish()
    gt = run.truth()
    for src in ("tdkf", "smoother"):
        rows, lat = run.reference(src)
        e = rep["estimates"][src]
        assert (e["received"], e["expected"], e["ratio"]) == (rows.shape[0], rows.shape[0], 1.0)
        L = rep["latency_ms"][src]
        assert (L["n"], L["p50"], L["p99"], L["max"]) == (lat.size, np.percentile(lat, 50), np.percentile(lat, 99),
                                                          lat.max())
        (gap,) = rep["outages"][src]
        assert (gap["from_t_s"], gap["to_t_s"]) == ((0.005 * 49_999, 0.005 * 50_000) if src == "tdkf" else
                                                    (0.005 * 49_996, 0.005 * 50_000))
        tum = read_tum(tmp_path / "live" / f"{src}.tum")
        assert tum.shape[0] == rows.shape[0]
        np.testing.assert_allclose(tum["px"], rows["px"], atol=1e-9)
        expect = json.loads(json.dumps(pose_metrics(gt, estimates_to_poses(rows), t_start_s=0.0)))
        assert json.loads((tmp_path / "live" / "report.json").read_text())[f"{src}_metrics"] == expect
    assert not [p for p in (tmp_path / "live").iterdir() if p.name.startswith(".nvbm-")]  # the spills were unlinked


def test_recorder_memory_stays_put_over_its_chunks(tmp_path):
    """One chunk a checkpoint (the station's: one a second): the writer's chunk indexes are on disk."""
    rec = McapRecorder(tmp_path / "r.mcap")
    msgs = [Estimate(k + 1, k, "tdkf", k * 0.005, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0), COV, 2, 4,
                     0.1, k) for k in range(20)]

    def chunks(c0: int, c1: int) -> None:
        for c in range(c0, c1):
            for m in msgs:
                rec.write("nvbm/rover/estimate/tdkf", m, BASE_NS + c)
            rec.flush()

    chunks(0, 50)
    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        chunks(50, 1050)
        gc.collect()
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    rec.close()
    assert grown < 8 * 1024, f"{grown} bytes grown over 1000 chunks"  # in a list: ~1 kB a chunk
    with open(rec.path, "rb") as f:
        reader = make_reader(f)
        assert len(reader.get_summary().chunk_indexes) == 1050
        assert sum(1 for _ in reader.iter_messages()) == 1050 * 40


@pytest.mark.parametrize("keep, sizes", [(2, [1] * 7), (8, [1, 3, 8, 1, 20, 2]), (1000, [1] * 300 + [700, 1500, 3]),
                                         (16, [])])
def test_kept_rows_are_the_newest_in_memory_and_all_on_disk(tmp_path, keep, sizes):
    dt = np.dtype([("t", np.float64), ("k", np.int32)])
    kept, ref, t = _Kept(dt, keep=keep, spill_dir=tmp_path), [], 0.0
    for step, m in enumerate(sizes + [0]):
        rows = np.zeros(m, dt)
        rows["t"] = t + np.arange(m)
        rows["k"] = len(ref) + np.arange(m)
        t += m
        if m == 1 and step % 2:
            kept.append(tuple(rows[0]))
        else:
            kept.extend(rows)
        ref.extend(rows.tolist())
        a = np.array(ref, dt)
        assert kept.n == a.shape[0]
        assert kept.all().tobytes() == a.tobytes()
        assert kept.newest().tobytes() == a[-kept.keep:].tobytes()
        for k in (0, 1, 5, keep):
            assert kept.newest(k).tobytes() == (a[-kept.keep:][-k:] if k else a[:0]).tobytes()  # at most keep
        for cut in (-1.0, t - 3, t - 0.5 * keep, t + 1):
            want = a[-kept.keep:][a[-kept.keep:]["t"] >= cut]
            assert kept.since(cut).tobytes() == want.tobytes()
        if a.shape[0]:
            assert tuple(kept.first()) == tuple(a[0]) and tuple(kept.last()) == tuple(a[-1])
    kept.reset()
    assert kept.n == 0 and kept.all().shape == (0,) and kept.first() is None and kept.last() is None
    kept.extend(np.array([(5.0, 1)], dt))
    assert kept.all().tolist() == [(5.0, 1)]


def test_recorder_spilling_its_chunk_indexes_writes_the_same_file(tmp_path):
    paths = []
    for spill in (True, False):
        rec = McapRecorder(tmp_path / f"{spill}.mcap", spill_indexes=spill)
        r = np.random.default_rng(5)
        for k in range(3000):
            rec.write("nvbm/uav/imu", ImuBatch(k + 1, k, [k * 0.005], [tuple(r.normal(size=3).tolist())],
                                               [(0.0, 0.0, 0.0)]), BASE_NS + k)
            if k % 3 == 0:
                rec.write("nvbm/rover/estimate/tdkf", Estimate(k + 1, k, "tdkf", k * 0.005, (1.0, 2.0, 3.0),
                                                               (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0), COV, 2, 4,
                                                               0.1, k), BASE_NS + k)
            if k % 97 == 0:
                rec.flush()
        rec.close()
        paths.append(rec.path)
    assert filecmp.cmp(*paths, shallow=False)
    with open(paths[0], "rb") as f:
        reader = make_reader(f)
        assert len(reader.get_summary().chunk_indexes) == 32  # 31 flushes (k = 0, 97, ..., 2910), the last at the close
        assert sum(1 for _ in reader.iter_messages()) == 3000 + 1000 + 1000  # imu, tdkf and its pose view
