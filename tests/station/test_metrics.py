"""Front-end metrics on hostile inputs (#14 items 7, 10): a stray late time, a pixel truth of
another rig, a malformed truth file. NVBMs and tracks are made from the true projections, so
the expected figures are exact."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from nvbm.messages.events import NVBM_DTYPE, TRACK_DTYPE, make_poses
from nvbm.station import metrics
from nvbm.station.metrics import PixelTruth, PoseInterpolator, frontend_metrics, true_projections

WINDOW_S = 0.01


def _hover(t_end: float = 1.0) -> np.ndarray:
    """T_LB over 0..t_end s: 10 m up, B's x axis (the camera's optical axis) pointing down, drifting in y."""
    t = np.linspace(0.0, t_end, 21)
    p = np.stack([np.zeros_like(t), 0.2 * t, np.full_like(t, 10.0)], -1)
    q = np.tile([0.0, np.sqrt(0.5), 0.0, np.sqrt(0.5)], (t.size, 1))  # 90 deg about y: x_B -> -z_L
    return make_poses(t, p, q)


def _observations(rig, gt):
    """Exact NVBMs (each window end) and tracks (200 Hz) of every visible landmark."""
    interp = PoseInterpolator.from_poses(gt)
    t_w = np.arange(1, int(round(gt["t"][-1] / WINDOW_S)) + 1) * WINDOW_S
    uv, vis = true_projections(rig, interp, t_w, margin_px=3.0)
    assert vis.all(), "every landmark in view, so every pair counts"
    n, m = vis.shape
    nv = np.zeros(n * m, NVBM_DTYPE)
    nv["t"], nv["window_s"] = np.repeat(t_w, m), WINDOW_S
    nv["landmark_id"] = np.tile(rig.landmark_ids, n)
    nv["freq_hz"] = np.tile(rig.frequencies_hz, n)
    nv["u_px"], nv["v_px"] = uv[..., 0].ravel(), uv[..., 1].ravel()
    t_k = np.arange(0, int(round(gt["t"][-1] * 200))) / 200.0
    uvk, _ = true_projections(rig, interp, t_k, distort=False)
    tk = np.zeros(t_k.size * m, TRACK_DTYPE)
    tk["t"], tk["landmark_id"] = np.repeat(t_k, m), np.tile(rig.landmark_ids, t_k.size)
    tk["u_px"], tk["v_px"] = uvk[..., 0].ravel() + 0.25, uvk[..., 1].ravel()  # 0.25 px off the truth
    return nv, tk


def test_exact_observations_score_perfectly(paper_rig):
    gt = _hover()
    nv, tk = _observations(paper_rig, gt)
    m = frontend_metrics(paper_rig, gt, nv, tk, t_range=(WINDOW_S, 1.0))
    assert m["identification_rate"] == 1.0 and m["wrong_identifications"] == 0
    assert m["windows"] == 100 and m["identified_pairs"] == 100 * len(paper_rig.landmarks)
    assert m["centroid_error_mean_px"] == pytest.approx(0.0, abs=1e-9)
    assert m["track_error_mean_px"] == pytest.approx(0.25, abs=1e-9)


def test_a_last_time_far_past_the_ground_truth_does_not_blow_up_the_window_grid(paper_rig):
    """t_range up to 1e10 s was a 1e12-window grid (7 TiB) before it was clipped to the ground truth."""
    gt = _hover()
    nv, tk = _observations(paper_rig, gt)
    m = frontend_metrics(paper_rig, gt, nv, tk, t_range=(WINDOW_S, 1e10))
    assert m["windows"] == 100 and m["identification_rate"] == 1.0


def test_the_window_grid_in_chunks_gives_the_same_figures(paper_rig, monkeypatch):
    gt = _hover()
    nv, tk = _observations(paper_rig, gt)
    nv = nv[np.random.default_rng(4).random(nv.shape[0]) < 0.7]  # 30 % missed
    whole = frontend_metrics(paper_rig, gt, nv, tk, t_range=(WINDOW_S, 1.0))
    monkeypatch.setattr(metrics, "_WINDOW_CHUNK", 7)
    assert frontend_metrics(paper_rig, gt, nv, tk, t_range=(WINDOW_S, 1.0)) == whole
    assert 0.6 < whole["identification_rate"] < 0.8


def test_pixel_truth_of_another_rig_falls_back_to_the_ground_truth(paper_rig, caplog):
    """Rig landmarks absent from truth_projections.npz were a KeyError traceback after the whole run:
    a warning, and the tracks scored against the interpolated ground truth (the run's other results
    stand; the truth file is only the finer reference)."""
    gt = _hover()
    nv, tk = _observations(paper_rig, gt)
    t = np.linspace(0, 1, 11)
    other = PixelTruth(t, paper_rig.landmark_ids + 10, np.zeros((11, 7)), np.zeros((11, 7)))
    with caplog.at_level(logging.WARNING, logger="nvbm.station.metrics"):
        m = frontend_metrics(paper_rig, gt, nv, tk, t_range=(WINDOW_S, 1.0), pixel_truth=other)
    assert m["track_reference"] == "ground truth poses, interpolated"
    assert m["track_error_mean_px"] == pytest.approx(0.25, abs=1e-9)
    (rec,) = caplog.records
    assert "no landmark 1, 2, 3, 4, 5, 6, 7 of the rig" in rec.getMessage()


def test_pixel_truth_load_rejects_malformed_files_with_value_errors(tmp_path):
    good = dict(t=np.arange(3.0), landmark_ids=np.array([1, 2]), u_ideal=np.zeros((3, 2)), v_ideal=np.zeros((3, 2)))
    np.savez(tmp_path / "ok.npz", **good)
    assert PixelTruth.load(tmp_path / "ok.npz").u.shape == (3, 2)
    np.savez(tmp_path / "shape.npz", **{**good, "u_ideal": np.zeros((2, 2))})
    with pytest.raises(ValueError, match=r"shape\.npz: shapes .*expected \(T,\), \(M,\), \(T, M\), \(T, M\)"):
        PixelTruth.load(tmp_path / "shape.npz")
    (tmp_path / "cut.npz").write_bytes((tmp_path / "ok.npz").read_bytes()[:100])
    with pytest.raises(ValueError, match=r"cut\.npz: not a readable \.npz"):
        PixelTruth.load(tmp_path / "cut.npz")
