"""BackEnd (PnP -> Madgwick -> TDKF): coasting with fewer than 4 landmarks, status, recovery, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from nvbm.backend.pipeline import BackEnd, BackEndConfig
from nvbm.frontend.pipeline import FrontEnd
from nvbm.messages.events import STATUS_DEGRADED, STATUS_LOST, STATUS_OK
from nvbm.messages.recording import open_recording
from nvbm.sim.generate import run_sim
from nvbm.evaluation.metrics import PoseInterpolator


@pytest.fixture(scope="module")
def streams(tmp_path_factory, closed_loop):
    """The front end's tracks per IMU sample over 3 s of paper-hover (with truth)."""
    rec = open_recording(run_sim("paper-hover", tmp_path_factory.mktemp("h") / "rec", seed=2, duration_s=3.0,
                                 fmt="npz", progress=False))
    loop = closed_loop(rec, FrontEnd(rec.rig), BackEnd(rec.rig))
    return rec, [(sample, o.tracks) for sample, _t, o in loop if sample is not None]


def replay(rec, steps, drop=lambda t: False, keep=3):
    be = BackEnd(rec.rig)
    out = []
    for sample, tracks in steps:
        t = float(sample["t"][0]) + rec.rig.camera_imu.time_offset_s
        if drop(t):
            tracks = tracks[:keep]
        pred = be.process_imu(sample)
        corr = be.process_tracks(tracks)
        row = corr if corr.shape[0] else pred
        if row.shape[0]:
            out.append(row)
    return be, np.concatenate(out)


def errors(rec, est):
    interp = PoseInterpolator.from_poses(rec.groundtruth())
    _, p = interp(est["t"])
    return np.linalg.norm(np.stack([est["px"], est["py"], est["pz"]], -1) - p, axis=1)


def test_coasts_degraded_with_three_landmarks_and_recovers(streams):
    rec, steps = streams
    gap = lambda t: 1.5 <= t < 1.9  # noqa: E731  -- 0.4 s with 3 landmarks
    be, est = replay(rec, steps, drop=gap)
    in_gap = (est["t"] >= 1.55) & (est["t"] < 1.9)
    assert np.all(est["status"][in_gap] == STATUS_DEGRADED)
    after = est["t"] >= 2.0
    assert np.all(est["status"][after] == STATUS_OK)
    e = errors(rec, est)
    assert e[in_gap].max() < 0.03  # coasting on the IMU for 0.4 s stays within 3 cm
    assert e[after].max() < 0.015  # and re-converges
    # no jump on recovery: consecutive estimates move like the UAV, not by centimetres (after the
    # first 0.5 s: the very first fixes, from the first confirmed landmarks, still settle by ~2 cm)
    settled = est["t"][1:] >= est["t"][0] + 0.5
    step = np.linalg.norm(np.diff(np.stack([est["px"], est["py"], est["pz"]], -1), axis=0), axis=1)
    assert step[settled].max() < 0.01
    assert be.stats["reinits"] == 0


def test_lost_after_a_long_gap_then_reinitialises(streams):
    rec, steps = streams
    be, est = replay(rec, steps, drop=lambda t: 1.2 <= t < 2.4, keep=0)
    assert np.any(est["status"] == STATUS_LOST)
    assert be.stats["reinits"] == 1
    late = est["t"] >= 2.6
    assert np.all(est["status"][late] == STATUS_OK)
    assert errors(rec, est)[late].max() < 0.015


def test_bad_imu_samples_are_skipped_not_propagated(streams):
    rec, steps = streams
    be = BackEnd(rec.rig)
    for sample, tracks in steps[:300]:
        bad = sample.copy()
        if float(sample["t"][0]) > 0.8:
            bad["ax"] = np.nan
        be.process_imu(bad)
        be.process_tracks(tracks)
    assert np.all(np.isfinite(be.tdkf.position)) and np.all(np.isfinite(be.madgwick.q_xyzw))


def test_config_validation():
    with pytest.raises(ValueError, match="orientation"):
        BackEndConfig(orientation="roll")
    with pytest.raises(ValueError, match="min_landmarks"):
        BackEndConfig(min_landmarks=3)


def test_feedback_waits_for_a_converged_velocity(streams):
    rec, steps = streams
    be = BackEnd(rec.rig)
    gate = be.config.feedback_max_vel_std_mps
    first_ok, seen_none_initialised = None, False
    for sample, tracks in steps:
        be.process_imu(sample)
        be.process_tracks(tracks)
        fb = be.feedback()
        vel_std = np.sqrt(np.diag(be.tdkf.P)[3:6]).max()
        if be.initialised and fb is None and vel_std > gate:
            seen_none_initialised = True
        if fb is not None:
            assert vel_std <= gate
            first_ok = first_ok if first_ok is not None else be.t_s
    assert seen_none_initialised  # the first fixes do not yet steer the LTKF
    assert first_ok is not None and first_ok < float(rec.imu()["t"][0]) + 1.0  # converged within 1 s
