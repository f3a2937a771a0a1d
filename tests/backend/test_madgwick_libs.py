"""bench/madgwick.py adapters for imufusion and ahrs: frames, units and quaternion order agree with ours.

A wrong convention (wxyz vs xyzw, NWU heading sign, deg vs rad, g vs m/s²) shows as tens of
degrees of error; the tolerances below are a few times what each filter reaches on this
trajectory with a 0.1° reference (bench figures), so they fail on any such mistake.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[2] / "bench" / "madgwick.py"


@pytest.fixture(scope="module")
def bm():
    spec = importlib.util.spec_from_file_location("bench_madgwick", BENCH)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_madgwick"] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def case(bm):
    return bm.make_case(seed=0, duration_s=6.0)


def _errors(bm, case, result):
    R_est, ns = result
    assert R_est.shape == case.R_true.shape and ns.shape == (case.dt.shape[0] - 1,)
    row = bm.evaluate("x", case, result, skip_s=1.0)
    return row.err_mean, row.err_max


def test_ours_tracks_truth(bm, case):
    for mode in ("yaw", "full"):
        mean, mx = _errors(bm, case, bm.run_ours(case, mode))
        assert np.all(mx < [4.0, 4.0, 0.5]), (mode, mx)


@pytest.mark.parametrize("mode", ["yaw", "full"])
def test_imufusion_adapter(bm, case, mode):
    if bm.imufusion is None:
        pytest.skip("imufusion not installed (optional 'bench' extra: pip install imufusion)")
    mean, mx = _errors(bm, case, bm.run_fusion(case, mode, 0.5))
    # heading tracks the reference to ~1 deg at the default gain; tilt within a few degrees
    assert np.all(mx < [4.0, 4.0, 2.0]), mx


@pytest.mark.parametrize("mode", ["yaw", "full"])
def test_ahrs_adapter(bm, case, mode):
    if bm.AhrsMadgwick is None:
        pytest.skip("ahrs not installed (optional 'bench' extra: pip install ahrs)")
    mean, mx = _errors(bm, case, bm.run_ahrs(case, mode, 0.041))
    assert np.all(mx < [5.0, 5.0, 1.0]), mx


def test_yaw_reference_sign_matters(bm, case):
    """The check can fail: a heading fed with the wrong sign gives a large yaw error."""
    if bm.imufusion is None:
        pytest.skip("imufusion not installed (optional 'bench' extra: pip install imufusion)")
    bad = bm.Case(**{**case.__dict__, "yaw_ref": -case.yaw_ref})
    _, mx = _errors(bm, bad, bm.run_fusion(bad, "yaw", 0.5))
    assert mx[2] > 10.0
