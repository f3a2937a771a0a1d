"""Region-of-interest gating (frontend/roi.py, FrontEnd's gated windows): the per-event filter, identification
under clutter, re-acquisition of a lost landmark, shed levels, and gating off."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nvbm.frontend.pipeline import FrontEnd, FrontEndConfig
from nvbm.frontend.roi import RoiGate
from nvbm.messages.events import EVENT_DTYPE
from nvbm.messages.feedback import BackendFeedback
from nvbm.messages.recording import open_recording
from nvbm.sim.generate import run_sim

T0, T1 = 0.0, 2.2  # the scored span (s from the first event); landmarks 3-5 enter after it
# gated whatever the scene (the default leaves a scene ungated while its boxes hold most of its events)
GATE_ALL = FrontEndConfig(roi_gating=True, roi_max_share=1.0)


@pytest.fixture(scope="module")
def square(tmp_path_factory):
    d = run_sim("paper-square", tmp_path_factory.mktemp("roi") / "rec", seed=0, duration_s=T1 + 0.1, fmt="npz",
                progress=False)
    rec = open_recording(d)
    ev = np.concatenate(list(rec.events(batch_events=1_000_000)))
    with np.load(d / "truth_projections.npz") as z:
        truth = {k: z[k] for k in ("t", "landmark_ids", "u", "v", "visible")}
    return rec, ev, truth


def _run(rec, ev, config, *, feedback=None, shed_level=0, batch=100_000):
    """The front end fed as `nvbm run` feeds it; ``feedback(t_cam)`` -> BackendFeedback, if given."""
    fe = FrontEnd(rec.rig, config)
    fe.set_shed_level(shed_level)
    imu = rec.imu()
    t_imu = imu["t"] + rec.rig.camera_imu.time_offset_s
    out, k = [], 0
    for s in range(0, ev.shape[0], batch):
        b = ev[s:s + batch]
        fe.process_events(b, close_windows=False)
        k_end = int(np.searchsorted(t_imu, float(b["t"][-1]), side="right"))
        for j in range(k, k_end):
            out.append(fe.process_imu(imu[j:j + 1]).nvbms)
            if feedback is not None:
                fe.set_estimate(feedback(float(t_imu[j])))
        k = k_end
    out.append(fe.flush().nvbms)
    return fe, np.concatenate([o for o in out if o.shape[0]])


def _score(truth, nv, t_lo, t_hi, skip=()):
    """(identified fraction of (window, visible landmark) pairs, wrong NVBMs (> 5 px), mean centroid error px)."""
    ids = [int(i) for i in truth["landmark_ids"]]
    col = {i: k for k, i in enumerate(ids)}
    ends = np.arange(np.ceil(t_lo / 0.01), np.floor(t_hi / 0.01) + 1) * 0.01
    kt = np.clip(np.searchsorted(truth["t"], ends - 1e-9), 0, truth["t"].size - 1)
    vis = truth["visible"][kt].copy()
    u, v = truth["u"].astype(float), truth["v"].astype(float)
    vis &= (u[kt] > 3) & (u[kt] < 636) & (v[kt] > 3) & (v[kt] < 476)
    for i in skip:
        vis[:, col[i]] = False
    nv = nv[(nv["t"] >= t_lo - 1e-9) & (nv["t"] <= t_hi + 1e-9)]
    k = np.array([col[int(i)] for i in nv["landmark_id"]], dtype=int)
    tu = np.array([np.interp(nv["t"][n], truth["t"], u[:, k[n]]) for n in range(nv.shape[0])])
    tv = np.array([np.interp(nv["t"][n], truth["t"], v[:, k[n]]) for n in range(nv.shape[0])])
    err = np.hypot(nv["u_px"] - tu, nv["v_px"] - tv)
    ok = err <= 5.0
    got = np.zeros_like(vis)
    wi = np.rint(nv["t"] / 0.01).astype(int) - int(np.rint(ends[0] / 0.01))
    sel = ok & (wi >= 0) & (wi < ends.size)
    got[wi[sel], k[sel]] = True
    return float((got & vis).sum() / vis.sum()), int((~ok).sum()), float(err[ok].mean())


def _clutter(t0, t1, rate_mevs, seed):
    """Uniformly random events plus moving-edge clusters (the bench's stand-in for texture), time-ordered."""
    rng = np.random.default_rng(seed)
    n = int(rate_mevs * 1e6 * (t1 - t0))
    ev = np.empty(n, EVENT_DTYPE)
    ev["t"] = np.sort(rng.uniform(t0, t1, n))
    half = n // 2
    ev["x"][:half], ev["y"][:half] = rng.integers(0, 640, half), rng.integers(0, 480, half)
    ev["p"] = rng.integers(0, 2, n)
    k = rng.integers(0, 20, n - half)  # 20 edges of 120 px moving at 300 px/s
    ang, head = rng.uniform(0, np.pi, 20), rng.uniform(0, 2 * np.pi, 20)
    c = rng.uniform(0, 480, (20, 2))
    s = rng.uniform(-60, 60, n - half)
    tt = ev["t"][half:] - t0
    ev["x"][half:] = np.mod(c[k, 0] + 300 * np.cos(head[k]) * tt + s * np.cos(ang[k]), 640).astype(np.uint16)
    ev["y"][half:] = np.mod(c[k, 1] + 300 * np.sin(head[k]) * tt + s * np.sin(ang[k]), 480).astype(np.uint16)
    return ev[np.argsort(ev["t"], kind="stable")]


def _merge(a, b):
    ev = np.concatenate([a, b])
    return ev[np.argsort(ev["t"], kind="stable")]


def test_gate_keeps_exactly_the_events_inside_its_boxes():
    rng = np.random.default_rng(3)
    n = 50_000
    t = np.sort(rng.uniform(0, 1, n))
    x = rng.integers(0, 640, n).astype(np.uint16)
    y = rng.integers(0, 480, n).astype(np.uint16)
    p = rng.integers(0, 2, n).astype(np.uint8)
    x[:5] = 700  # off the sensor: kept, for the detector to refuse
    gate = RoiGate(640, 480)
    gate.set_boxes(np.array([[600.0, 400.0, 700.0, 500.0]]))  # an earlier box, replaced below
    gate.set_boxes(np.array([[10.2, 20.0, 30.0, 40.7], [100.0, 100.0, 119.0, 109.0], [-50.0, -50.0, -10.0, -10.0]]))
    kt, kx, ky, kp, ok = gate.filter(t, x, y, p)
    inside = (((x >= 10) & (x <= 30) & (y >= 20) & (y <= 41)) | ((x >= 100) & (x <= 119) & (y >= 100) & (y <= 109))
              | (x >= 640))
    assert ok and kt.shape[0] == int(inside.sum()) and np.array_equal(kt, t[inside]) and np.array_equal(kx, x[inside])
    assert gate.area_px() == 21 * 22 + 20 * 10  # the off-sensor box is dropped, the first one cleared
    assert not gate.filter(t[::-1].copy(), x, y, p)[4]  # out of order: said


def test_gated_front_end_under_clutter_identifies_as_ungated(square):
    rec, ev, truth = square
    t0 = float(ev["t"][0])
    ev = ev[ev["t"] < t0 + T1]
    noisy = _merge(ev, _clutter(float(ev["t"][0]), float(ev["t"][-1]), 3.0, seed=1))
    fe, nv = _run(rec, noisy, FrontEndConfig())  # the default: gated
    _fe0, nv0 = _run(rec, ev, FrontEndConfig(roi_gating=False))
    ident, wrong, cent = _score(truth, nv, t0 + 0.3, t0 + T1 - 0.02)
    ident0, wrong0, cent0 = _score(truth, nv0, t0 + 0.3, t0 + T1 - 0.02)
    assert wrong == 0 and wrong0 == 0
    assert ident >= 0.95 and ident >= ident0 - 0.02
    assert cent <= 0.5 and abs(cent - cent0) <= 0.05  # px
    roi = fe.status["roi"]
    assert 0.95 * noisy.shape[0] <= roi["events_in"] <= noisy.shape[0]  # all but the last, unclosed window's
    assert roi["gated_windows"] > 2 * roi["full_frame_windows"]  # mostly gated once tracked
    assert roi["events_kept"] < 0.45 * roi["events_in"]  # the clutter outside the boxes is dropped


def _occluded(rec, ev, truth, lm, t_a, t_b, radius=25.0):
    """``ev`` without landmark ``lm``'s events (within ``radius`` px of its true pixel) over [t_a, t_b)."""
    col = [int(i) for i in truth["landmark_ids"]].index(lm)
    m = (ev["t"] >= t_a) & (ev["t"] < t_b)
    u = np.interp(ev["t"][m], truth["t"], truth["u"][:, col])
    v = np.interp(ev["t"][m], truth["t"], truth["v"][:, col])
    drop = np.zeros(ev.shape[0], bool)
    drop[np.flatnonzero(m)] = np.hypot(ev["x"][m] - u, ev["y"][m] - v) <= radius
    return ev[~drop]


def _truth_feedback(rec):
    from scipy.spatial.transform import Rotation, Slerp

    gt = rec.groundtruth()
    slerp = Slerp(gt["t"], Rotation.from_quat(np.column_stack([gt[c] for c in ("qx", "qy", "qz", "qw")])))
    P = np.column_stack([gt[c] for c in ("px", "py", "pz")])
    V = np.gradient(P, gt["t"], axis=0)

    def fb(t):
        t = float(np.clip(t, gt["t"][0], gt["t"][-1]))
        p = np.array([np.interp(t, gt["t"], P[:, i]) for i in range(3)])
        v = np.array([np.interp(t, gt["t"], V[:, i]) for i in range(3)])
        return BackendFeedback(t, slerp([t]).as_matrix()[0], p, v)

    return fb


@pytest.mark.parametrize("with_pose", [False, True])
def test_a_landmark_that_disappears_and_comes_back_is_found_again(square, with_pose):
    rec, ev, truth = square
    t0 = float(ev["t"][0])
    lm, t_a, t_b = 1, t0 + 1.0, t0 + 1.3  # gone for 300 ms: its track is pruned (max_unseen_s 0.1 s)
    cut = _occluded(rec, ev[ev["t"] < t0 + T1], truth, lm, t_a, t_b)
    cfg = GATE_ALL
    fe, nv = _run(rec, cut, cfg, feedback=_truth_feedback(rec) if with_pose else None)
    mine = nv[nv["landmark_id"] == lm]
    assert not ((mine["t"] > t_a + 0.011) & (mine["t"] < t_b)).any()
    back = mine["t"][mine["t"] >= t_b]
    windows = (back[0] - t_b) / cfg.window_s
    # with the pose its entry box is waiting: found as soon as it has transitions, then held for
    # roi_entry_windows; without, the next periodic full-frame pass finds it
    bound = cfg.roi_entry_windows + 3 if with_pose else cfg.full_frame_every + cfg.roi_entry_windows + 2
    assert windows <= bound
    if with_pose:  # the missing landmark, predicted in view, asked for a full-frame window
        assert fe.status["roi"]["reacquisitions"] >= 1
    else:  # three of the four in view left, no pose: nothing predicts the fourth, every window full-frame
        pruned = (t_b - t_a - cfg.ltkf.max_unseen_s) / cfg.window_s
        assert fe.status["roi"]["full_frame_windows"] >= pruned
    ident, wrong, _ = _score(truth, nv, t0 + 0.3, t0 + T1 - 0.02, skip=(lm,))
    assert wrong == 0 and ident >= 0.95


def test_a_missing_landmark_makes_the_next_window_full_frame(square):
    rec, ev, truth = square
    t0 = float(ev["t"][0])
    cut = _occluded(rec, ev[ev["t"] < t0 + 1.6], truth, 1, t0 + 1.0, t0 + 1.3)
    fe = FrontEnd(rec.rig, GATE_ALL)
    imu = rec.imu()
    t_imu = imu["t"] + rec.rig.camera_imu.time_offset_s
    fb = _truth_feedback(rec)  # (without a pose, three tracks left gate nothing: every window full-frame)
    fe.process_events(cut, close_windows=False)
    reacq, full = [], []  # the IMU times that closed a re-acquisition window / any full-frame window
    for j in range(int(np.searchsorted(t_imu, float(cut["t"][-1])))):
        before = dict(fe.status["roi"])
        fe.process_imu(imu[j:j + 1])
        fe.set_estimate(fb(float(t_imu[j])))
        after = fe.status["roi"]
        if after["reacquisitions"] > before["reacquisitions"]:
            reacq.append(float(t_imu[j]))
        if after["full_frame_windows"] > before["full_frame_windows"]:
            full.append(float(t_imu[j]))
    late = [t for t in reacq if t > t0 + 0.5]
    # the landmark goes at t0 + 1.0: the first gated window without it asks for the next one full-frame
    assert late and t0 + 1.0 < late[0] <= t0 + 1.06  # its last transitions can carry it a few windows
    assert set(reacq) <= set(full)
    # once looked for, it asks again only after it was found again (stray transitions of its halo
    # here), not in every window of the 30 it is gone
    assert len([t for t in late if t0 + 1.0 < t < t0 + 1.3]) <= 5


def test_shed_levels(square):
    rec, ev, truth = square
    t0 = float(ev["t"][0])
    ev = ev[ev["t"] < t0 + 1.5]
    fe0, nv0 = _run(rec, ev, GATE_ALL)
    fe1, nv1 = _run(rec, ev, GATE_ALL, shed_level=1)
    fe2, nv2 = _run(rec, ev, GATE_ALL, shed_level=2)
    r0, r1, r2 = fe0.status["roi"], fe1.status["roi"], fe2.status["roi"]
    # 1: no periodic full frames, only those to (re-)acquire
    assert r1["full_frame_windows"] < r0["full_frame_windows"]
    assert r1["full_frame_windows"] <= r0["full_frame_windows"] - (r0["gated_windows"] + r0["full_frame_windows"]) // 10 + 3
    assert r1["shed_windows"] == 0 and r1["events_kept"] < r0["events_kept"]
    # 2: every other window dropped whole, counted; NVBMs only from the others
    n = fe2.stats["windows"]
    assert r2["shed_windows"] == n // 2 or r2["shed_windows"] == (n + 1) // 2
    assert r2["full_frame_windows"] + r2["gated_windows"] + r2["shed_windows"] == n
    assert np.unique(np.rint(nv2["t"] / 0.01).astype(int) % 2).size == 1
    ident, wrong, cent = _score(truth, nv2, t0 + 0.5, t0 + 1.48)
    assert wrong == 0 and 0.45 <= ident <= 0.55 and cent <= 0.5  # half the windows, all identified
    with pytest.raises(ValueError, match="set_shed_level"):
        fe2.set_shed_level(3)


def test_gating_off_is_every_event_of_every_window(square):
    rec, ev, _truth = square
    t0 = float(ev["t"][0])
    ev = ev[ev["t"] < t0 + 1.0]
    fe_off, nv_off = _run(rec, ev, FrontEndConfig(roi_gating=False))
    fe_all, nv_all = _run(rec, ev, FrontEndConfig(roi_gating=True, full_frame_every=1))  # gated path, every window full-frame
    assert nv_off.shape == nv_all.shape and all(np.array_equal(nv_off[k], nv_all[k]) for k in nv_off.dtype.names)
    r = fe_off.status["roi"]
    assert r["events_in"] == r["events_kept"] == ev.shape[0] and r["gated_windows"] == 0
    assert r["full_frame_windows"] == fe_off.stats["windows"]
    fe_on, nv_on = _run(rec, ev, GATE_ALL)
    assert fe_on.status["roi"]["gated_windows"] > 0 and fe_on.status["roi"]["events_kept"] < ev.shape[0]


def test_a_sparse_scene_is_not_gated(square):
    """No clutter: the boxes hold most of the events, so the default front end is the ungated one (the
    gate would drop little, and its full-frame passes' pre-roll costs more); the share is measured once
    in full_frame_every windows, and clutter gates the scene again (the clutter test above)."""
    rec, ev, truth = square
    t0 = float(ev["t"][0])
    ev = ev[ev["t"] < t0 + T1]
    fe, nv = _run(rec, ev, FrontEndConfig())
    _fe0, nv0 = _run(rec, ev, FrontEndConfig(roi_gating=False))
    r = fe.status["roi"]
    assert fe._box_share > 0.5  # what kept it ungated
    assert r["gated_windows"] <= 0.1 * fe.stats["windows"] and r["events_kept"] >= 0.97 * r["events_in"]
    ident, wrong, cent = _score(truth, nv, t0 + 0.3, t0 + T1 - 0.02)
    ident0, _wrong0, cent0 = _score(truth, nv0, t0 + 0.3, t0 + T1 - 0.02)
    assert wrong == 0 and ident >= ident0 - 0.005 and abs(cent - cent0) <= 0.01


@pytest.mark.parametrize("field, value", [("roi_gating", 1), ("full_frame_every", 0), ("full_frame_every_pose", 1.5),
                                          ("roi_preroll_s", -1.0),
                                          ("roi_min_px", 0.0), ("roi_entry_windows", 0),
                                          ("roi_max_share", 1.5), ("roi_max_share", True)])
def test_config_rejects_bad_gating_values(field, value):
    with pytest.raises(ValueError, match=f"FrontEndConfig.{field}"):
        FrontEndConfig(**{field: value})


def test_nvbm_run_no_roi(square, tmp_path):
    from nvbm.cli import main

    rec, _ev, _truth = square
    assert main(["-q", "run", str(rec.path), "--out", str(tmp_path / "off"), "--no-plots", "--estimators", "none",
                 "--no-roi"]) == 0
    st = json.loads((tmp_path / "off" / "report.json").read_text())["frontend"]
    assert st["roi"]["gated_windows"] == 0 and st["roi"]["events_kept"] == st["roi"]["events_in"]


def test_nvbm_run_gates_by_default_and_with_roi(square, tmp_path):
    """The default is gated, and ``--roi`` (kept for older command lines) is the same run (it once
    handed the run the default configuration of the time, ungated)."""
    from nvbm.cli import main

    rec, _ev, _truth = square
    reports = {}
    for name, extra in (("default", []), ("roi", ["--roi"])):
        assert main(["-q", "run", str(rec.path), "--out", str(tmp_path / name), "--no-plots", "--estimators", "none",
                     *extra]) == 0
        reports[name] = json.loads((tmp_path / name / "report.json").read_text())["frontend"]
    assert reports["default"]["roi"] == reports["roi"]["roi"]
    assert reports["default"]["roi"]["gated_windows"] > 0  # (a sparse scene: only until its share is measured)
