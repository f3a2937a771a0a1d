"""The fixed-lag smoother's cheaper per-keyframe paths give exactly what the general ones do.

Seeded random inputs; comparisons exact (bit for bit), not to a tolerance.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from nvbm.backend.smoother import _finite, _imu_segments, _imu_segments_few, _insert_state


def test_list_imu_segments_equal_the_numpy_ones_bit_for_bit():
    rng = np.random.default_rng(3)
    cases = 0
    for _ in range(5000):
        ts = np.unique(np.sort(rng.uniform(0.0, 0.03, rng.integers(1, 6))) + rng.uniform(0.0, 1.0))
        acc, gyro = rng.normal(size=(ts.size, 3)), rng.normal(size=(ts.size, 3))
        t0 = ts[rng.integers(ts.size)] if rng.random() < 0.2 else ts[0] + rng.uniform(-0.01, 0.02)
        t1 = max(t0, ts[rng.integers(ts.size)]) if rng.random() < 0.2 else t0 + rng.uniform(0.0, 0.02)
        dts, a, w = _imu_segments(ts, acc, gyro, t0, t1)
        few = _imu_segments_few(ts.tolist(), list(acc), list(gyro), t0, t1)
        assert [s[0] for s in few] == dts.tolist()
        for (_dt, fa, fw), na, nw in zip(few, a, w):
            assert np.array_equal(fa, na) and np.array_equal(fw, nw)
        cases += len(few)
    assert cases > 5000  # (segments inside, before and after the samples were all exercised)


def test_finite_refuses_any_nan_or_inf():
    rng = np.random.default_rng(5)
    ok = [rng.normal(size=(4, 4)), rng.normal(size=3)]
    assert _finite(*ok)
    for bad in (math.nan, math.inf, -math.inf):
        for k in range(2):
            arrs = [a.copy() for a in ok]
            arrs[k].flat[rng.integers(arrs[k].size)] = bad
            assert not _finite(*arrs)


def test_insert_state_stores_the_keyframe_values():
    rng = np.random.default_rng(7)
    pose = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3))
    v = rng.normal(size=3)
    bias = gtsam.imuBias.ConstantBias(rng.normal(size=3), rng.normal(size=3))
    values = gtsam.Values()
    _insert_state(values, 4, pose, v, bias)
    assert values.atPose3(X(4)).equals(pose, 0.0)
    assert np.array_equal(values.atVector(V(4)), v)
    assert values.atConstantBias(B(4)).equals(bias, 0.0)
