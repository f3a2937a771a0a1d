"""Region-of-interest gating on small maps: no map size or layout keeps a landmark from being found.

The 4-LED ``tiny`` scene is the case that once failed: with three of its four landmarks tracked and no
back-end pose (PnP needs four in one window), nothing predicted where the fourth was, the gate dropped
its events and `nvbm up tiny` never got a pose. Without a pose and with fewer tracks than a pose needs
(four, or the whole of a smaller map) every window is now full-frame: the gated front end is the
ungated one. Maps of two and three landmarks (the rest of tiny's LEDs then clutter out of band or
unknown) are gated once all their landmarks are tracked and must still find every one as ungated.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from nvbm.frontend.pipeline import FrontEnd, FrontEndConfig
from nvbm.messages.recording import open_recording
from nvbm.sim.generate import run_sim

from test_roi import _truth_feedback


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = run_sim("tiny", tmp_path_factory.mktemp("tiny") / "rec", seed=0, fmt="npz", progress=False)
    rec = open_recording(d)
    ev = np.concatenate(list(rec.events(batch_events=1_000_000)))
    with np.load(d / "truth_projections.npz") as z:
        truth = {k: z[k] for k in ("t", "landmark_ids", "u", "v", "visible")}
    return rec, ev, truth


def _run_live(rig, rec, ev, config, feedback=None):
    """The front end fed as the live node feeds it: each IMU sample's event packet, then the sample."""
    fe = FrontEnd(rig, config)
    imu = rec.imu()
    t_imu = imu["t"] + rig.camera_imu.time_offset_s
    cut = np.searchsorted(ev["t"], t_imu, side="right")
    out, k = [], 0
    for j in range(imu.shape[0]):
        out.append(fe.process_events(ev[k:cut[j]]).nvbms)
        out.append(fe.process_imu(imu[j:j + 1]).nvbms)
        if feedback is not None:
            fe.set_estimate(feedback(float(t_imu[j])))
        k = cut[j]
    return fe, np.concatenate([o for o in out if o.shape[0]])


def _wrong(truth, nv) -> int:
    """NVBMs more than 5 px from their landmark's true pixel."""
    ids = [int(i) for i in truth["landmark_ids"]]
    n = 0
    for r in nv:
        j = ids.index(int(r["landmark_id"]))
        u = np.interp(r["t"], truth["t"], truth["u"][:, j])
        v = np.interp(r["t"], truth["t"], truth["v"][:, j])
        n += not np.hypot(r["u_px"] - u, r["v_px"] - v) <= 5.0
    return n


def _counts(nv) -> dict[int, int]:
    ids, c = np.unique(nv["landmark_id"], return_counts=True)
    return dict(zip(ids.tolist(), c.tolist()))


def _windows_with_all(nv, n: int) -> int:
    _t, c = np.unique(nv["t"], return_counts=True)
    return int((c >= n).sum())


def test_tiny_without_a_pose_is_the_ungated_front_end(tiny):
    rec, ev, truth = tiny
    fe_g, nv_g = _run_live(rec.rig, rec, ev, FrontEndConfig(roi_gating=True, roi_max_share=1.0))
    _fe_u, nv_u = _run_live(rec.rig, rec, ev, FrontEndConfig(roi_gating=False))
    # never four tracks at once here: every window full-frame, every NVBM the ungated one's
    assert np.array_equal(nv_g, nv_u)
    assert fe_g.status["roi"]["gated_windows"] <= 0.05 * fe_g.stats["windows"]
    assert set(_counts(nv_g)) == {1, 2, 3, 4} and _wrong(truth, nv_g) == 0
    assert _windows_with_all(nv_g, 4) >= 1  # what the back end's first PnP needs


def test_tiny_with_a_pose_finds_what_the_ungated_front_end_finds(tiny):
    rec, ev, truth = tiny
    fb = _truth_feedback(rec)
    # (gated whatever the scene: by default this LED-only scene, whose boxes hold most events, is not)
    fe_g, nv_g = _run_live(rec.rig, rec, ev, FrontEndConfig(roi_gating=True, roi_max_share=1.0), fb)
    _fe_u, nv_u = _run_live(rec.rig, rec, ev, FrontEndConfig(roi_gating=False), fb)
    assert fe_g.status["roi"]["gated_windows"] >= 0.5 * fe_g.stats["windows"]  # the pose lets it gate
    got, ref = _counts(nv_g), _counts(nv_u)
    assert set(got) == {1, 2, 3, 4} and _wrong(truth, nv_g) == 0
    for i, n in ref.items():  # (an entering landmark's NVBMs wait roi_entry_windows: a few per entry)
        assert got[i] >= 0.85 * n, (i, got, ref)


@pytest.mark.parametrize("keep", [(1, 2, 3), (2, 3)])
def test_maps_smaller_than_a_pose_needs_are_gated_and_keep_every_landmark(tiny, keep):
    rec, ev, truth = tiny
    rig = replace(rec.rig, landmarks=tuple(lm for lm in rec.rig.landmarks if lm.id in keep))
    fe_g, nv_g = _run_live(rig, rec, ev, FrontEndConfig(roi_gating=True, roi_max_share=1.0))
    _fe_u, nv_u = _run_live(rig, rec, ev, FrontEndConfig(roi_gating=False))
    got, ref = _counts(nv_g), _counts(nv_u)
    assert set(got) == set(keep) == set(ref) and _wrong(truth, nv_g) == 0
    for i, n in ref.items():
        assert got[i] >= 0.95 * n, (i, got, ref)
    assert fe_g.status["roi"]["gated_windows"] >= 10  # every landmark of the map tracked: gated
