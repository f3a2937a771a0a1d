"""evaluation.metrics: interpolated ground truth, true projections, front-end and pose errors;
and the front-end metrics on hostile inputs (#14 items 7, 10): a stray late time, a pixel truth
of another rig, a malformed truth file."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from evaluation_scene import straight_line
from nvbm.evaluation import PixelTruth, PoseInterpolator, frontend_metrics, metrics, pose_metrics, true_projections
from nvbm.messages.events import NVBM_DTYPE, TRACK_DTYPE, make_poses


def test_pose_interpolator_is_linear_in_position_and_slerps_orientation():
    q0 = [0.0, 0.0, 0.0, 1.0]
    q1 = Rotation.from_euler("z", 90, degrees=True).as_quat()
    gt = make_poses([0.0, 2.0], [[0.0, 0.0, 0.0], [2.0, -4.0, 6.0]], [q0, q1])
    interp = PoseInterpolator.from_poses(gt)
    R, p = interp(np.array([0.5, 1.0, 5.0]))
    np.testing.assert_allclose(p[:2], [[0.5, -1.0, 1.5], [1.0, -2.0, 3.0]])
    np.testing.assert_allclose(p[2], [2.0, -4.0, 6.0])  # clamped to the last pose
    np.testing.assert_allclose(Rotation.from_matrix(R[1]).as_euler("zyx", degrees=True), [45.0, 0.0, 0.0], atol=1e-9)
    assert interp.covers(np.array([-0.1, 0.0, 2.0, 2.1])).tolist() == [False, True, True, False]
    with pytest.raises(ValueError, match="at least two poses"):
        PoseInterpolator.from_poses(gt[:1])


def test_true_projection_on_the_optical_axis_is_the_principal_point(paper_rig):
    # level UAV at the landmark's height, 4 m before it along L's x = the body x = the camera's z
    lm = paper_rig.landmarks[0]
    p = lm.position - np.array([4.0, 0.0, 0.0])
    interp = PoseInterpolator.from_poses(make_poses([0.0, 1.0], [p, p], [[0, 0, 0, 1.0]] * 2))
    uv, vis = true_projections(paper_rig, interp, np.array([0.5]))
    np.testing.assert_allclose(uv[0, 0], [paper_rig.camera.cx, paper_rig.camera.cy], atol=1e-9)
    assert vis[0, 0]
    # turned around: every landmark behind the camera, none visible
    back = Rotation.from_euler("z", 180, degrees=True).as_quat()
    interp = PoseInterpolator.from_poses(make_poses([0.0, 1.0], [p, p], [back, back]))
    assert not true_projections(paper_rig, interp, np.array([0.5]))[1].any()


def test_frontend_outputs_at_the_truth_score_perfectly(scene):
    rig, gt, nv, tk = scene
    m = frontend_metrics(rig, gt, nv, tk, window_s=0.01, t_range=(0.01, 1.2))
    n_lm = len(rig.landmarks)
    assert m["n_nvbm"] == nv.shape[0]
    assert m["wrong_identifications"] == 0 and m["mislabelled"] == 0
    assert m["windows"] == 120 and m["visible_pairs"] == 120 * n_lm
    assert m["identified_pairs"] == m["visible_pairs"] and m["identification_rate"] == 1.0
    assert m["freq_error_max_hz"] == pytest.approx(1.0) and m["freq_error_mean_hz"] == pytest.approx(1.0)
    assert m["centroid_error_mean_px"] < 1e-9 and m["centroid_error_p95_px"] < 1e-9
    assert m["per_landmark"][1]["nvbm"] == 120
    assert m["track_reference"] == "ground truth poses, interpolated"
    assert m["track_error_mean_px"] < 1e-9 and m["track_outliers"] == 0


def test_a_misplaced_and_a_mislabelled_nvbm_are_counted_apart(scene):
    rig, gt, nv, tk = scene
    nv = nv.copy()
    nv["u_px"][0] += 10.0  # landmark 1 of the first window, 10 px off: wrong (but no other's)
    j = np.flatnonzero(nv["t"] == nv["t"][100])
    nv["u_px"][j[0]], nv["v_px"][j[0]] = nv["u_px"][j[1]], nv["v_px"][j[1]]  # at its neighbour's pixel
    m = frontend_metrics(rig, gt, nv, None, window_s=0.01, t_range=(0.01, 1.2))
    assert m["wrong_identifications"] == 2 and m["mislabelled"] == 1
    assert m["identified_pairs"] == m["visible_pairs"] - 2
    assert m["centroid_error_mean_px"] < 1e-9  # the wrong ones are not averaged in
    assert "track_error_mean_px" not in m


def test_tracks_are_scored_against_the_pixel_truth_when_given(scene):
    rig, gt, nv, tk = scene
    t = np.arange(0, 1201) * 0.001
    uv, _ = true_projections(rig, PoseInterpolator.from_poses(gt), t, distort=False)
    truth = PixelTruth(t, rig.landmark_ids, uv[..., 0] + 0.3, uv[..., 1] - 0.4)  # 0.5 px from the tracks
    m = frontend_metrics(rig, gt, nv, tk, window_s=0.01, pixel_truth=truth)
    assert m["track_reference"].startswith("pixel truth")
    assert m["track_error_mean_px"] == pytest.approx(0.5, abs=1e-6)
    tk = tk.copy()
    tk["u_px"][:3] += 80.0  # jumped to clutter: an outlier, not in the mean
    m = frontend_metrics(rig, gt, nv, tk, window_s=0.01, pixel_truth=truth)
    assert m["track_outliers"] == 3 and m["track_error_mean_px"] == pytest.approx(0.5, abs=1e-6)


def test_pose_errors_of_a_known_offset_after_convergence():
    gt = straight_line(np.arange(0, 301) * 0.01)  # 3 s at 100 Hz
    t = np.arange(0, 601) * 0.005  # estimates at 200 Hz, between the truth's samples too
    truth = straight_line(t)
    offset = np.array([0.01, -0.02, 0.003])
    q = (Rotation.from_quat(np.stack([truth[k] for k in ("qx", "qy", "qz", "qw")], -1))
         * Rotation.from_euler("z", 1.0, degrees=True)).as_quat()
    p = np.stack([truth["px"], truth["py"], truth["pz"]], -1) + offset
    m = pose_metrics(gt, make_poses(t, p, q), t_start_s=0.0, convergence_s=1.0)
    assert m["n"] == np.count_nonzero(t >= 1.0) and m["t_from_s"] == pytest.approx(1.0)
    np.testing.assert_allclose(m["position_mean_m"], np.abs(offset), atol=1e-12)
    np.testing.assert_allclose(m["position_rmse_m"], np.abs(offset), atol=1e-12)
    assert m["position_max_axis_m"] == pytest.approx(0.02)
    assert m["position_error_norm_mean_m"] == pytest.approx(np.linalg.norm(offset))
    rng = np.linalg.norm(np.stack([truth["px"], truth["py"], truth["pz"]], -1)[t >= 1.0], axis=1)
    assert m["range_m"] == pytest.approx([rng.min(), rng.max()])
    assert m["position_pct_of_range_mean"] == pytest.approx(100 * (np.linalg.norm(offset) / rng).mean())
    np.testing.assert_allclose(m["orientation_mean_deg"], [0.0, 0.0, 1.0], atol=1e-9)  # roll, pitch, yaw
    assert m["orientation_angle_max_deg"] == pytest.approx(1.0)
    assert m["all_finite"]


def test_no_pose_error_without_estimates_inside_the_truth():
    gt = straight_line(np.arange(0, 101) * 0.01)
    assert pose_metrics(gt, gt[:0]) == {"n": 0}
    assert pose_metrics(gt, gt[:50], t_start_s=0.0, convergence_s=1.0) == {"n": 0}  # all before convergence


# ----------------------------------------------------------------------------- hostile inputs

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
    with caplog.at_level(logging.WARNING, logger="nvbm.evaluation.metrics"):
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
