"""The fixed-lag smoother's cheaper per-keyframe paths give exactly what the general ones do.

Seeded random inputs; comparisons exact (bit for bit), not to a tolerance.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from nvbm.backend.smoother.factors import finite, imu_segments, insert_state


def _numpy_segments(ts: np.ndarray, acc: np.ndarray, gyro: np.ndarray, t0: float, t1: float):
    """The reference: ``[t0, t1]`` split at the samples inside it, each segment with ``np.interp``'s
    value at its midpoint (held beyond the samples)."""
    inner = ts[(ts > t0) & (ts < t1)]
    edges = np.concatenate(([t0], inner, [t1]))
    mids = 0.5 * (edges[:-1] + edges[1:])
    a = np.column_stack([np.interp(mids, ts, acc[:, i]) for i in range(3)])
    w = np.column_stack([np.interp(mids, ts, gyro[:, i]) for i in range(3)])
    return np.diff(edges), a, w


def test_imu_segments_equal_numpy_interp_bit_for_bit():
    rng = np.random.default_rng(3)
    cases = {"before": 0, "inside": 0, "after": 0}
    for _ in range(5000):
        ts = np.unique(np.sort(rng.uniform(0.0, 0.03, rng.integers(1, 6))) + rng.uniform(0.0, 1.0))
        acc, gyro = rng.normal(size=(ts.size, 3)), rng.normal(size=(ts.size, 3))
        t0 = ts[rng.integers(ts.size)] if rng.random() < 0.2 else ts[0] + rng.uniform(-0.01, 0.02)
        t1 = max(t0, ts[rng.integers(ts.size)]) if rng.random() < 0.2 else t0 + rng.uniform(0.0, 0.02)
        dts, a, w = _numpy_segments(ts, acc, gyro, t0, t1)
        # the fixed-lag buffer's form (lists of (3,) arrays) and the batch's (rows of (M, 3) arrays)
        for acc_s, gyro_s in (([x.copy() for x in acc], [x.copy() for x in gyro]), (list(acc), list(gyro))):
            segs = imu_segments(ts.tolist(), acc_s, gyro_s, t0, t1)
            assert [s[0] for s in segs] == dts.tolist()
            for (_dt, fa, fw), na, nw in zip(segs, a, w):
                assert np.array_equal(fa, na) and np.array_equal(fw, nw)
        for e0, e1 in zip([t0, *ts[(ts > t0) & (ts < t1)]], [*ts[(ts > t0) & (ts < t1)], t1]):
            m = 0.5 * (e0 + e1)
            cases["before" if m < ts[0] else "after" if m >= ts[-1] else "inside"] += 1
    assert min(cases.values()) > 1000, cases  # segments inside, before and after the samples


def test_finite_refuses_any_nan_or_inf():
    rng = np.random.default_rng(5)
    ok = [rng.normal(size=(4, 4)), rng.normal(size=3)]
    assert finite(*ok)
    for bad in (math.nan, math.inf, -math.inf):
        for k in range(2):
            arrs = [a.copy() for a in ok]
            arrs[k].flat[rng.integers(arrs[k].size)] = bad
            assert not finite(*arrs)


def test_insert_state_stores_the_keyframe_values():
    rng = np.random.default_rng(7)
    pose = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3))
    v = rng.normal(size=3)
    bias = gtsam.imuBias.ConstantBias(rng.normal(size=3), rng.normal(size=3))
    values = gtsam.Values()
    insert_state(values, 4, pose, v, bias)
    assert values.atPose3(X(4)).equals(pose, 0.0)
    assert np.array_equal(values.atVector(V(4)), v)
    assert values.atConstantBias(B(4)).equals(bias, 0.0)
