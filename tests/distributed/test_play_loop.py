"""``nvbm play --loop``: passes with continuous time (no restart seen), the shift as a pure function,
and the replay of a small recording through the player with its publishers captured."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from nvbm.messages.events import make_events, make_imu, make_poses
from nvbm.messages.keys import Keys
from nvbm.messages.recording import open_recording, write_recording
from nvbm.messages.wire import decode, encode
from nvbm.play import PlayOptions, loop_period, play, sample_interval, shifted


def test_loop_period_is_the_span_plus_one_interval():
    assert loop_period(0.5, 2.5, 0.005) == pytest.approx(2.005)
    assert loop_period(3.0, 3.0, 0.01) == pytest.approx(0.01)  # one sample: the interval alone
    for bad in ((0.0, float("nan"), 0.005), (2.0, 1.0, 0.005), (0.0, 1.0, 0.0), (0.0, 1.0, float("inf"))):
        with pytest.raises(ValueError, match="loop_period"):
            loop_period(*bad)


def test_shifted_moves_only_the_times_and_leaves_the_source_alone():
    imu = make_imu([0.0, 0.005, 0.010], np.arange(9.0).reshape(3, 3), -np.arange(9.0).reshape(3, 3))
    assert shifted(imu, 0, 2.0) is imu  # pass 0: as recorded
    s2 = shifted(imu, 2, 1.5)
    np.testing.assert_allclose(s2["t"], imu["t"] + 3.0)
    for k in ("ax", "ay", "az", "gx", "gy", "gz"):
        np.testing.assert_array_equal(s2[k], imu[k])
    np.testing.assert_array_equal(imu["t"], [0.0, 0.005, 0.010])  # a copy was shifted
    ev = make_events([0.1, 0.2], [1, 2], [3, 4], [0, 1])
    np.testing.assert_allclose(shifted(ev, 1, 0.7)["t"], [0.8, 0.9])
    assert sample_interval(imu["t"], 1.0) == pytest.approx(0.005)
    assert sample_interval(imu["t"][:1], 0.25) == 0.25  # one sample: the fallback (the rig's rate)


class _Capture:
    """The parts of NodeIO the player uses; every published message decoded back from its bytes."""

    def __init__(self):
        self.sent: dict[str, list] = {}
        self.matching = {"events": lambda: True, "imu": lambda: True}
        self.beats: list[tuple[str, float, dict]] = []

    def publisher(self, stream, key, *, express=True, drop=False, priority=None):
        self.sent[stream] = []
        return lambda msg: self.sent[stream].append(decode(encode(msg)))

    def heartbeat(self, state, t, counters):
        self.beats.append((state, t, counters))


@pytest.fixture
def small_rec(tmp_path):
    """0.2 s: IMU at 200 Hz from t = 0 (IMU clock), events from 0.01 s (camera clock), truth at 100 Hz."""
    from nvbm.sim.scenarios import get_scenario

    rig = get_scenario("tiny").rig
    rng = np.random.default_rng(3)
    t_ev = np.sort(rng.uniform(0.01, 0.2, 400))
    ev = make_events(t_ev, rng.integers(0, 320, 400), rng.integers(0, 240, 400), rng.integers(0, 2, 400))
    t_imu = np.arange(41) * 0.005
    imu = make_imu(t_imu, rng.normal(size=(41, 3)), rng.normal(size=(41, 3)))
    t_gt = np.arange(21) * 0.01
    q = np.tile([0.0, 0.0, 0.0, 1.0], (21, 1))
    gt = make_poses(t_gt, rng.normal(size=(21, 3)), q)
    return open_recording(write_recording(tmp_path / "rec", rig, ev, imu, gt, fmt="npz"))


def _replay(rec, **opts):
    local, link = _Capture(), _Capture()
    res = play(rec, local, link, Keys(), PlayOptions(rate=1000.0, wait_for=(), **opts), threading.Event(), {})
    return res, local, link


def test_a_looped_replay_is_the_recording_again_with_continuous_time(small_rec):
    """Three passes: pass k is pass 0 with every time (events, IMU, truth) + k * period, the period the
    published span plus one IMU interval; the times and sequence numbers of every stream only go up
    -- at a pass boundary the IMU steps by one interval -- and nothing but the times changes."""
    rec = small_rec
    off = rec.rig.camera_imu.time_offset_s
    res1, loc1, lnk1 = _replay(rec)
    t_cam = rec.imu()["t"] + off
    n = len(loc1.sent["imu"])
    period = loop_period(min(rec.duration_s()[0], t_cam[0]), float(t_cam[n - 1]), 0.005)
    res, loc, lnk = _replay(rec, loop=True, loop_s=2.5 * period)  # loop_s: stops in the third pass
    assert (res1.passes, res.passes) == (1, 3) and not res.stopped
    imu = np.concatenate([m.samples() for m in loc.sent["imu"]])
    ev = np.concatenate([m.events() for m in loc.sent["events"]])
    gt = np.concatenate([m.poses() for m in lnk.sent["truth"]])
    imu1 = np.concatenate([m.samples() for m in loc1.sent["imu"]])
    ev1 = np.concatenate([m.events() for m in loc1.sent["events"]])
    gt1 = np.concatenate([m.poses() for m in lnk1.sent["truth"]])
    # continuous: strictly increasing IMU, non-decreasing events and truth, across the boundaries
    assert np.all(np.diff(imu["t"]) > 0) and np.all(np.diff(ev["t"]) >= 0) and np.all(np.diff(gt["t"]) > 0)
    np.testing.assert_allclose(imu["t"][n] - imu["t"][n - 1], 0.005, atol=1e-12)  # one interval, no restart
    # pass k = pass 0 shifted, all three streams by the same amount; the rest of each row unchanged
    for k in (1, 2):
        a = imu[k * n : (k + 1) * n]
        np.testing.assert_allclose(a["t"], imu1["t"][: a.shape[0]] + k * period, atol=1e-9)
        np.testing.assert_array_equal(a["gx"], imu1["gx"][: a.shape[0]])
    m = ev1.shape[0]
    np.testing.assert_allclose(ev["t"][m : 2 * m], ev1["t"] + period, atol=1e-9)
    np.testing.assert_array_equal(ev["x"][m : 2 * m], ev1["x"])
    g = gt1.shape[0]
    np.testing.assert_allclose(gt["t"][g : 2 * g], gt1["t"] + period, atol=1e-9)
    np.testing.assert_array_equal(gt["px"][g : 2 * g], gt1["px"])
    # loop_s: the replay ends at 2.5 periods of replayed time
    assert imu["t"][-1] - (t_cam[0] - off) <= 2.5 * period + 1e-9 < imu["t"][-1] - (t_cam[0] - off) + 0.005
    for stream in ("imu", "events"):
        seqs = [msg.seq for msg in loc.sent[stream]]
        assert seqs == list(range(1, len(seqs) + 1)), stream  # one count over all passes
    assert [s for s, _t, _c in loc.beats][-1] == "done" and loc.beats[-1][2]["passes"] == 3


def test_a_loop_needs_imu_and_positive_bounds(small_rec, tmp_path):
    rec = open_recording(write_recording(tmp_path / "noimu", small_rec.rig,
                                         np.concatenate(list(small_rec.events())), None, None, fmt="npz"))
    with pytest.raises(ValueError, match="needs IMU"):
        _replay(rec, loop=True)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="loop_s"):
            PlayOptions(loop=True, loop_s=bad)
