"""End to end: simulate, run the offline pipeline, check against ground truth with stated tolerances."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from nvbm.messages.outputs import read_nvbm_csv, read_tracks_csv, read_tum
from nvbm.messages.recording import open_recording
from nvbm.messages.rig import Camera, load_rig
from nvbm.cli import main
from nvbm.runner import parse_estimators, run_offline, RunError
from nvbm.sim.generate import run_sim


@pytest.fixture(scope="module")
def square(tmp_path_factory):
    """4 s of paper-square (take-off and the first leg), all estimators."""
    root = tmp_path_factory.mktemp("square")
    rec = run_sim("paper-square", root / "rec", seed=5, duration_s=4.0, fmt="npz", progress=False)
    res = run_offline(open_recording(rec), root / "out", estimators=("tdkf", "smoother", "batch"))
    return rec, res


def test_frontend_targets_on_paper_square(square):
    _, res = square
    m = res.report["frontend_metrics"]
    assert m["wrong_identifications"] == 0
    assert m["identification_rate"] >= 0.95
    assert m["freq_error_max_hz"] <= 3.21  # the paper's figure
    assert m["centroid_error_mean_px"] <= 0.5
    # The LTKF tracks, scored against the simulator's 1 kHz pixel truth, under this scenario's fast
    # motor wobble: carried between corrections by the gyro rate and its predicted continuation
    # (frontend/pipeline.py, _SplineGyroIntegral), they are closer to the truth than the centroids
    # (0.11 vs 0.17 px here; 0.22 px without the prediction).
    assert m["track_reference"].startswith("pixel truth")
    assert m["track_error_mean_px"] < m["centroid_error_mean_px"]
    assert m["track_outliers"] == 0


def test_output_files_have_the_documented_columns(square):
    _, res = square
    nv = read_nvbm_csv(res.files["nvbm"])
    tk = read_tracks_csv(res.files["tracks"])
    assert nv.shape[0] == res.n_nvbm > 0 and tk.shape[0] == res.n_track_rows > 0
    # t_s is the window's end: multiples of 10 ms
    np.testing.assert_allclose(nv["t"] / 0.01, np.rint(nv["t"] / 0.01), atol=1e-6)
    assert np.all(nv["window_s"] == 0.01)
    # tracks at the IMU rate (200 Hz): consecutive distinct times 5 ms apart
    assert np.median(np.diff(np.unique(tk["t"]))) == pytest.approx(0.005, abs=1e-6)
    for name in ("tdkf", "smoother", "batch"):
        traj = read_tum(res.files[name])
        assert traj.shape[0] > 0 and np.all(np.isfinite(traj["px"]))
    assert np.median(np.diff(read_tum(res.files["tdkf"])["t"])) == pytest.approx(0.005, abs=1e-6)  # 200 Hz
    assert np.median(np.diff(read_tum(res.files["smoother"])["t"])) <= 0.0101
    from mcap.reader import make_reader

    with open(res.files["mcap"], "rb") as fh:
        summary = make_reader(fh).get_summary()
    counts = {c.topic: summary.statistics.channel_message_counts[i] for i, c in summary.channels.items()}
    assert counts["/nvbm"] == res.n_nvbm and counts["/tracks"] == res.n_track_rows
    assert counts["/estimate/tdkf"] == read_tum(res.files["tdkf"]).shape[0]
    report = json.loads(res.files["report"].read_text())
    assert report["tdkf_metrics"]["all_finite"]
    assert "Table I" in res.files["report_md"].read_text()


def test_estimators_meet_the_paper_table(square):
    _, res = square
    r = res.report
    for name in ("tdkf", "smoother", "batch"):
        m = r[f"{name}_metrics"]
        assert m["n"] > 100, name
        # Table I: mean <= 5.2 mm, max <= 13.7 mm per axis; orientation mean <= 0.567 deg, max <= 2.16 deg
        assert m["position_mean_axis_m"] <= 0.0052, (name, m["position_mean_axis_m"])
        assert m["position_max_axis_m"] <= 0.0137, (name, m["position_max_axis_m"])
        assert m["orientation_mean_axis_deg"] <= 0.567, name
        assert m["orientation_max_axis_deg"] <= 2.16, name
    assert r["tdkf_status"]["lost"] == 0


def test_ecd_real_clip_gives_no_landmark_and_no_error(tmp_path, shared_data, paper_rig):
    """DAVIS240C textured edges under rotation, seen with the paper's 7 LED frequencies: nothing identified."""
    src = shared_data / "ecd-shapes-rotation"
    rec_dir = tmp_path / "ecd"
    rec_dir.mkdir()
    shutil.copy(src / "events.txt", rec_dir / "events.txt")
    shutil.copy(src / "calib.txt", rec_dir / "calib.txt")
    rig_toml = paper_rig.to_toml()
    rig_toml = rig_toml[rig_toml.index("[camera_imu]"):]  # no [camera]: calib.txt beside it is used
    (rec_dir / "rig.toml").write_text(rig_toml)
    rig = load_rig(rec_dir / "rig.toml")
    assert isinstance(rig.camera, Camera) and rig.camera.width == 240
    res = run_offline(open_recording(rec_dir), tmp_path / "out", estimators=())
    assert res.n_events == 30000
    assert res.n_nvbm == 0
    assert res.report["frontend"]["windows"] >= 9  # ~0.1 s of events: the windows were processed


def test_cli_run_errors_are_one_line(tmp_path, capsys):
    assert main(["run", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("nvbm: error:")
    with pytest.raises(RunError, match="unknown estimator 'kalman'"):
        parse_estimators("tdkf,kalman")
    assert parse_estimators("none") == ()
    assert parse_estimators(None) == ("tdkf", "smoother", "batch")


def test_cli_sim_list_and_run_frontend_only(tmp_path, capsys):
    assert main(["sim", "--list"]) == 0
    assert "paper-square" in capsys.readouterr().out
    assert main(["-q", "sim", "tiny", "--out", str(tmp_path / "t"), "--duration", "0.6"]) == 0
    assert main(["-q", "sim", "tiny", "--out", str(tmp_path / "t"), "--duration", "0.6"]) == 2  # not empty: no overwrite
    assert main(["-q", "run", str(tmp_path / "t"), "--out", str(tmp_path / "o"), "--estimators", "none", "--no-plots"]) == 0
    out = capsys.readouterr().out
    assert "NVBMs:" in out
    assert read_nvbm_csv(tmp_path / "o" / "nvbm.csv").shape[0] > 0
    assert not (tmp_path / "o" / "tdkf.tum").exists()


def test_smoother_not_worse_than_the_filter(square):
    r = square[1].report
    t, s, b = r["tdkf_metrics"], r["smoother_metrics"], r["batch_metrics"]
    assert s["position_mean_axis_m"] <= t["position_mean_axis_m"] * 1.05
    assert s["position_max_axis_m"] <= t["position_max_axis_m"] * 1.05
    assert b["position_error_norm_mean_m"] <= s["position_error_norm_mean_m"] * 1.05
    assert s["orientation_mean_axis_deg"] <= t["orientation_mean_axis_deg"]


def test_mars_far_range_distortion_lever_arm_occlusion(tmp_path):
    """10-11 m, distorted lens, lever arm, one landmark occluded for 1.5 s: <= 0.1 % of range, no divergence."""
    from dataclasses import replace

    from nvbm.sim.scenarios import get_scenario

    scenario = replace(get_scenario("mars-far"), occlusions=((2, 1.5, 3.0),))
    rec = run_sim(scenario, tmp_path / "rec", seed=7, duration_s=4.0, fmt="npz", progress=False)
    r = open_recording(rec)
    assert r.rig.camera.has_distortion and np.linalg.norm(r.rig.camera_imu.t_CB) > 0
    res = run_offline(r, tmp_path / "out", estimators=("tdkf", "smoother"))
    assert res.report["frontend_metrics"]["wrong_identifications"] == 0
    for name in ("tdkf", "smoother"):
        m = res.report[f"{name}_metrics"]
        assert m["range_m"][0] >= 10.0
        assert m["all_finite"] and m["position_pct_of_range_mean"] <= 0.1, (name, m["position_pct_of_range_mean"])
        assert m["position_pct_of_range_max"] <= 0.2, name
        assert m["position_max_axis_m"] <= 0.03, name  # no divergence
    assert res.report["tdkf_status"]["lost"] == 0
