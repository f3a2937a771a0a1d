"""The LTKF's tracks on a short driving-rover recording and on the static paper-square, against the
simulator's pixel truth (frontend/ltkf.py: the residual pixel velocity). Seeded, with stated tolerances."""

from __future__ import annotations

import pytest

from nvbm.evaluation.metrics import PixelTruth, frontend_metrics
from nvbm.messages.recording import open_recording
from nvbm.runner import compute_run
from nvbm.sim.generate import run_sim


def _run(tmp_path_factory, scenario: str, rover_model: str | None):
    root = tmp_path_factory.mktemp(scenario)
    rec = open_recording(run_sim(scenario, root / "rec", seed=0, duration_s=3.0, fmt="npz", progress=False))
    res = compute_run(rec, estimators=("tdkf",), rover_model=rover_model)
    return rec, res


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    return _run(tmp_path_factory, "rover-drive", "imu")


def test_tracks_beat_the_centroids_on_a_driving_rover(drive):
    rec, res = drive
    m = res.report["frontend_metrics"]
    assert m["track_reference"].startswith("pixel truth")
    assert m["wrong_identifications"] == 0 and m["track_outliers"] == 0
    assert m["centroid_error_mean_px"] <= 0.5
    # measured: tracks 0.149 px, centroids 0.179 (the 2-state filter: 0.249); the first 0.5 s are
    # gyro-only (no back-end estimate yet, the rover's rotation not yet removed from the gyro).
    # Stated tolerance: 0.9x the centroids over the whole run
    assert m["track_error_mean_px"] < 0.9 * m["centroid_error_mean_px"], m
    # once the back end's estimate is fresh (after 1 s): the residual takes the relative rate's
    # bias (measured 0.076 vs 0.124 px); stated tolerance 0.75x the centroids
    nv, tk = res.frontend_outputs()
    late = frontend_metrics(rec.rig, rec.groundtruth(), nv[nv["t"] > 1.0], tk[tk["t"] > 1.0],
                            pixel_truth=PixelTruth.load(rec.path / "truth_projections.npz"))
    assert late["track_error_mean_px"] < 0.75 * late["centroid_error_mean_px"], late


def test_static_scene_track_figure_holds(tmp_path_factory):
    _, res = _run(tmp_path_factory, "paper-square", None)
    m = res.report["frontend_metrics"]
    # measured 3 s, seed 0: tracks 0.125 px (the 2-state filter's 0.133), centroids 0.173: no
    # worse than the 2-state filter's figure
    assert m["track_error_mean_px"] <= 0.134, m
    assert m["track_error_mean_px"] < 0.8 * m["centroid_error_mean_px"], m
