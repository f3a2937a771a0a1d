"""``nvbm calibrate``: the refined rig, the report, the excitation warnings, the refusals.

End to end on the hover of ``paper-hover`` (``--start-s 4.5``: after the take-off; 2 s) with a
miscalibrated rig made by ``dataclasses.replace`` on the true one plus an ``[uncertainty]`` table; the pieces (residuals,
corrections, warnings) on synthetic keyframes whose answer is known.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nvbm.backend.smoother import SmootherEstimate
from nvbm.calibrate import CalibrateError, calibrate, excitation, parameters, reprojection_residuals
from nvbm.cli import main
from nvbm.messages.calibration import Calibration
from nvbm.messages.camera import project_camera_points
from nvbm.messages.formats import open_any
from nvbm.messages.outdir import OutputError, read_marker
from nvbm.messages.rig import CameraImu, Uncertainty, load_rig
from nvbm.sim.generate import run_sim

from rig_factory import make_rig

SIGMAS = dict(focal_rel=0.003, principal_px=0.5, R_CB_deg=0.15, t_CB_m=0.003, time_offset_s=0.001)
#: The miscalibration: about one prior sigma of each.
MOUNT_ERROR_DEG = (0.1, -0.1, 0.05)


def miscalibrated(rig, sigmas=SIGMAS):
    """``rig`` with focal +0.3 %, cx +0.5 px, the mount off by MOUNT_ERROR_DEG, the lever arm 3 mm
    and the clock 1 ms off, declaring ``sigmas`` as its [uncertainty]."""
    cam = dataclasses.replace(rig.camera, fx=rig.camera.fx * 1.003, fy=rig.camera.fy * 1.003, cx=rig.camera.cx + 0.5)
    dR = Rotation.from_rotvec(np.radians(MOUNT_ERROR_DEG)).as_matrix()
    ci = CameraImu(dR @ rig.camera_imu.R_CB, rig.camera_imu.t_CB + [0.003, 0.0, 0.0],
                   rig.camera_imu.time_offset_s + 0.001)
    return dataclasses.replace(rig, camera=cam, camera_imu=ci, uncertainty=Uncertainty(**sigmas))


HOVER_S = (4.5, 2.0)  # paper-hover: 1 s on the ground, 3 s take-off, then the hover


@pytest.fixture(scope="module")
def hover(tmp_path_factory):
    """6.5 s of paper-hover, a miscalibrated rig file beside it (not inside), one calibration over
    the hover."""
    root = tmp_path_factory.mktemp("cal")
    rec = run_sim("paper-hover", root / "rec", seed=2, duration_s=6.5, fmt="npz", progress=False)
    true = load_rig(rec / "rig.toml")
    (root / "mis.toml").write_text(miscalibrated(true).to_toml())
    out = root / "cal"
    code = main(["-q", "calibrate", str(rec), "--rig", str(root / "mis.toml"), "--out", str(out),
                 "--start-s", str(HOVER_S[0]), "--duration-s", str(HOVER_S[1])])
    return root, rec, out, code


@pytest.mark.slow  # simulates and calibrates (the module fixture)
def test_calibrate_writes_a_marked_folder_with_the_refined_rig_and_reports(hover):
    root, rec, out, code = hover
    assert code == 0
    assert read_marker(out)["kind"] == "calibration"
    assert {p.name for p in out.iterdir()} == {".nvbm", "rig.toml", "report.json", "report.md", "calibration.png"}
    assert (out / "calibration.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    refined = load_rig(out / "rig.toml")
    assert refined.uncertainty.declared  # the posterior sigmas
    rep = json.loads((out / "report.json").read_text())
    assert rep["status"] == "complete"
    names = [p["name"] for p in rep["parameters"]]
    assert names == ["fx", "fy", "cx", "cy", "R_CB about C.x", "R_CB about C.y", "R_CB about C.z",
                     "t_CB.x", "t_CB.y", "t_CB.z", "time_offset"]
    for p in rep["parameters"]:
        assert p["sigma_prior"] > 0 and p["sigma_posterior"] is not None
    by = {p["name"]: p for p in rep["parameters"]}
    assert by["fx"]["input"] == pytest.approx(load_rig(root / "mis.toml").camera.fx)
    assert by["fx"]["refined"] == pytest.approx(refined.camera.fx)
    assert by["time_offset"]["refined"] == pytest.approx(1e3 * refined.camera_imu.time_offset_s)
    for which in ("before", "after"):
        r = rep["residuals"][which]
        assert r["n"] > 100 and 0 < r["rms_px"] < 3.0
    assert len(rep["landmarks"]) == 7
    t0, t1 = rep["t_span_s"]
    assert t0 == pytest.approx(HOVER_S[0], abs=0.01) and t1 - t0 == pytest.approx(HOVER_S[1], abs=1e-3)
    assert rep["excitation"]["duration_s"] <= HOVER_S[1]
    assert set(rep["declared"]) == set(SIGMAS) | {"landmarks"}  # every rig's map has its position_sigma_m
    assert set(rep["unobserved"]) == set(rep["declared"]) - set(rep["observed"])
    Calibration.from_dict(rep["calibration"])  # the validated JSON form
    md = (out / "report.md").read_text()
    assert "## Reprojection residuals" in md and "calibration.png" in md


@pytest.mark.slow  # simulates and calibrates (the module fixture)
def test_the_refined_rig_runs(hover, tmp_path):
    _, rec, out, _ = hover
    assert main(["-q", "run", str(rec), "--rig", str(out / "rig.toml"), "--out", str(tmp_path / "run"),
                 "--estimators", "tdkf", "--no-plots"]) == 0
    rep = json.loads((tmp_path / "run" / "report.json").read_text())
    assert rep["status"] == "complete" and rep["tdkf_metrics"]["n"] > 0


@pytest.mark.slow  # simulates and calibrates (the module fixture)
def test_a_hover_flight_warns_about_focal_length_and_the_clock(hover):
    _, _, out, _ = hover
    rep = json.loads((out / "report.json").read_text())
    warned = {w["parameter"] for w in rep["warnings"]}
    # a hover 5 m away: the range does not change, the image hardly moves
    assert {"focal_rel", "time_offset_s"} <= warned
    focal = next(w for w in rep["warnings"] if w["parameter"] == "focal_rel")
    assert "range varied only" in focal["message"] and focal["signal"] < focal["needed"]
    md = (out / "report.md").read_text()
    assert "focal length vs map scale: range varied only" in md


@pytest.mark.slow  # simulates and calibrates (the module fixture)
def test_refusals_are_one_line(hover, tmp_path, capsys):
    root, rec, out, _ = hover

    def refused(*argv) -> str:
        assert main(["-q", "calibrate", *map(str, argv)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("nvbm: error:"), err
        return err[0]

    mis = root / "mis.toml"
    assert "nope" in refused(tmp_path / "nope", "--rig", mis, "--out", tmp_path / "o")
    # a rig without [uncertainty]: nothing to estimate, refused with what to add
    msg = refused(rec, "--rig", rec / "rig.toml", "--out", tmp_path / "o2")
    assert "[uncertainty]" in msg and "focal_rel" in msg
    assert not (tmp_path / "o2").exists()
    # an earlier calibration without --force; an output inside the recording
    assert "--force" in refused(rec, "--rig", mis, "--out", out)
    assert "input" in refused(rec, "--rig", mis, "--out", rec / "cal")
    assert "--duration-s" in refused(rec, "--rig", mis, "--out", tmp_path / "o3", "--duration-s", "0")
    assert "--start-s" in refused(rec, "--rig", mis, "--out", tmp_path / "o4", "--start-s", "-1")
    assert "--start-s 50" in refused(rec, "--rig", mis, "--out", tmp_path / "o5", "--start-s", "50")
    assert not any((tmp_path / n).exists() for n in ("o", "o3", "o4", "o5"))
    assert (out / "rig.toml").is_file()  # the earlier output untouched


@pytest.mark.slow  # simulates and calibrates (the module fixture)
def test_interrupted_calibration_leaves_no_rig(hover, tmp_path):
    root, rec, _, _ = hover

    def stop(done, total):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt, match="interrupted"):
        calibrate(open_any(rec, root / "mis.toml"), tmp_path / "c", progress=stop)
    names = {p.name for p in (tmp_path / "c").iterdir()}
    assert names == {".nvbm", "report.json"}
    rep = json.loads((tmp_path / "c" / "report.json").read_text())
    assert rep["status"] == "interrupted" and rep["stage"] == "frontend"
    # an earlier calibration folder: refused without --force, replaced with it
    with pytest.raises(OutputError, match="earlier nvbm calibration: pass --force"):
        calibrate(open_any(rec, root / "mis.toml"), tmp_path / "c", progress=stop)
    (tmp_path / "c" / "report.json").write_text("{}")
    with pytest.raises(KeyboardInterrupt):
        calibrate(open_any(rec, root / "mis.toml"), tmp_path / "c", progress=stop, overwrite=True)
    assert json.loads((tmp_path / "c" / "report.json").read_text())["status"] == "interrupted"


# ----------------------------------------------------------------------------- the pieces


def _hover_keyframes(rig, n=200, dt=0.01, yaw_rate=0.0, radius=0.0):
    """Keyframes of a UAV 5 m in front of the landmarks, the camera facing them (R_CB of make_rig:
    camera z = body x), turning about the vertical at ``yaw_rate`` and moving on a circle of
    ``radius`` towards and away from the landmarks."""
    out = []
    for k in range(n):
        t = k * dt
        R = Rotation.from_euler("z", 180.0 + math.degrees(0.2 * math.sin(yaw_rate * t))).as_matrix()
        p = np.array([5.0 + radius * math.sin(2 * math.pi * t / (n * dt)), 0.0, 1.5])
        out.append(SmootherEstimate(t, R, p, np.zeros(3), np.zeros(3), np.zeros(3), None, 0.0, True))
    return out


def _windows_at(rig, keyframes, noise_px=0.0, seed=0):
    rng = np.random.default_rng(seed)
    X = rig.landmark_positions
    out = []
    for e in keyframes:
        p_C = (X - e.p_LB) @ e.R_LB @ rig.camera_imu.R_CB.T + rig.camera_imu.t_CB
        uv = project_camera_points(rig.camera, p_C) + noise_px * rng.standard_normal((X.shape[0], 2))
        out.append((e.t_s, rig.landmark_ids, uv, uv))
    return out


def test_residuals_are_zero_for_the_rig_that_made_the_centroids_and_grow_with_its_error():
    rig = make_rig(distortion=(-0.05, 0.01, 0.0, 0.0, 0.0), t_CB=(0.0, -0.04, -0.08))
    kf = _hover_keyframes(rig, n=20)
    win = _windows_at(rig, kf)
    assert np.abs(reprojection_residuals(rig, kf, win)).max() < 1e-9
    bad = dataclasses.replace(rig, camera=dataclasses.replace(rig.camera, cx=rig.camera.cx + 2.0))
    r = reprojection_residuals(bad, kf, win)
    assert r.size == 20 * 7 and np.allclose(r, 2.0, atol=1e-9)


def test_parameters_are_the_corrections_in_the_units_shown():
    rig = miscalibrated(make_rig(), dict(SIGMAS, gravity_tilt_deg=0.5))
    cal = Calibration.from_rig(rig)
    dR = Rotation.from_rotvec(np.radians([0.0, 0.0, 0.1])).as_matrix()
    g = Rotation.from_rotvec(np.radians([0.2, 0.0, 0.0])).apply([0.0, 0.0, -1.0])
    cal = dataclasses.replace(cal, camera=dataclasses.replace(cal.camera, fx=cal.camera.fx * 0.997),
                              R_CB=dR @ cal.R_CB, time_offset_s=cal.time_offset_s - 0.001, gravity_direction_L=g,
                              sigma=Uncertainty(focal_rel=0.001, principal_px=0.1, R_CB_deg=0.02, t_CB_m=0.003,
                                                time_offset_s=0.0002, gravity_tilt_deg=0.01))
    by = {p["name"]: p for p in parameters(rig, cal)}
    assert by["fx"]["correction"] == pytest.approx(-0.003 * rig.camera.fx)
    assert by["fx"]["sigma_posterior"] == pytest.approx(0.001 * rig.camera.fx)
    assert by["fx"]["sigma_prior"] == pytest.approx(0.003 * rig.camera.fx)
    assert by["fy"]["correction"] == 0.0
    assert by["R_CB about C.z"]["correction"] == pytest.approx(0.1)
    assert by["R_CB about C.x"]["correction"] == pytest.approx(0.0, abs=1e-12)
    assert by["time_offset"]["correction"] == pytest.approx(-1.0)
    assert by["time_offset"]["sigma_posterior"] == pytest.approx(0.2)
    assert by["gravity tilt"]["correction"] == pytest.approx(0.2)
    assert by["t_CB.x"]["sigma_prior"] == pytest.approx(3.0)
    # the refined rig carries the values and the posterior sigmas
    refined = cal.apply(rig)
    assert refined.camera.fx == pytest.approx(0.997 * rig.camera.fx)
    assert refined.uncertainty.time_offset_s == pytest.approx(0.0002)


def _imu_rows(t, gyro):
    from nvbm.messages.events import IMU_DTYPE

    imu = np.zeros(t.size, IMU_DTYPE)
    imu["t"] = t
    imu["gx"], imu["gy"], imu["gz"] = gyro.T
    imu["az"] = 9.81
    return imu


def test_excitation_warns_on_a_hover_and_not_on_a_rich_flight():
    rig = miscalibrated(make_rig(), dict(SIGMAS, gravity_tilt_deg=0.5))
    kw = dict(sigma_px=0.7, imu_noise_scale=10.0, bias_rw_scale=30.0)
    t = np.arange(0.0, 2.0, 0.005)

    hover = _hover_keyframes(rig, n=200)
    _, w = excitation(rig, hover, _windows_at(rig, hover), _imu_rows(t, np.zeros((t.size, 3))), **kw)
    warned = {x["parameter"] for x in w}
    assert {"time_offset_s", "t_CB_m", "focal_rel", "gravity_tilt_deg", "principal_px", "R_CB_deg"} <= warned
    clock = next(x for x in w if x["parameter"] == "time_offset_s")
    assert clock["message"].startswith("clock offset: the landmarks moved only 0 px/s")

    # yaw swings of 0.2 rad at 40 rad/s (8 rad/s peak rate) and the range changing 4..6 m
    rich = _hover_keyframes(rig, n=200, yaw_rate=40.0, radius=1.0)
    gyro = np.zeros((t.size, 3))
    gyro[:, 2] = 0.2 * 40.0 * np.cos(40.0 * t)  # the yaw rate of the keyframes above
    stats, w = excitation(rig, rich, _windows_at(rig, rich), _imu_rows(t, gyro), **kw)
    warned = {x["parameter"] for x in w}
    assert "time_offset_s" not in warned and "focal_rel" not in warned and "t_CB_m" not in warned
    assert stats["rotation_rate_deg_s"]["max"] > 300
    assert stats["range_m"]["max"] - stats["range_m"]["min"] > 1.5


def test_a_rig_without_uncertainty_is_refused_before_any_output(tmp_path):
    rec = run_sim("tiny", tmp_path / "rec", seed=1, duration_s=0.3, fmt="npz", progress=False)
    with pytest.raises(CalibrateError, match=r"declares no \[uncertainty\]"):
        calibrate(open_any(rec), tmp_path / "out")
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- with the calibrating smoother


def _rotation_error_deg(R_a, R_b) -> float:
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(np.asarray(R_a) @ np.asarray(R_b).T).as_rotvec())))


@pytest.mark.slow  # 7 s of paper-square, simulated and calibrated
def test_a_miscalibrated_square_flight_is_refined(tmp_path):
    """7 s of paper-square (take-off and the first leg, 4.0-4.7 m) with focal +0.3 %, cx +0.5 px,
    the mount 0.15 deg, the lever arm 3 mm and the clock 1 ms off. What the batch smoother reaches
    there: the centroids fit the refined rig better (by a quarter, at the smoother's poses) and the mount error
    shrinks, while focal length and clock, which this flight hardly excites, get their warnings."""
    rec = run_sim("paper-square", tmp_path / "rec", seed=0, duration_s=7.0, fmt="npz", progress=False)
    true = load_rig(rec / "rig.toml")
    mis = miscalibrated(true)
    (tmp_path / "mis.toml").write_text(mis.to_toml())
    final, rep = calibrate(open_any(rec, tmp_path / "mis.toml"), tmp_path / "cal", plots=False)
    assert {"focal_rel", "time_offset_s"} <= set(rep["declared"])
    refined = load_rig(final / "rig.toml")
    by = {p["name"]: p for p in rep["parameters"]}
    assert refined.camera.fx == pytest.approx(by["fx"]["refined"])
    assert refined.camera.cx == pytest.approx(by["cx"]["refined"]) and refined.camera.cx != mis.camera.cx
    for p in rep["parameters"]:
        assert p["sigma_posterior"] <= p["sigma_prior"] * (1 + 1e-9)
    b, a = rep["residuals"]["before"]["rms_px"], rep["residuals"]["after"]["rms_px"]
    assert a < 0.85 * b  # two-stage batch: 0.48 -> 0.37 px RMS at its pose-stage poses
    assert _rotation_error_deg(refined.camera_imu.R_CB, true.camera_imu.R_CB) < \
        0.9 * _rotation_error_deg(mis.camera_imu.R_CB, true.camera_imu.R_CB)  # two-stage: 0.150 -> 0.126 deg
    warned = {w["parameter"] for w in rep["warnings"]}
    assert {"focal_rel", "time_offset_s"} <= warned  # 4.0-4.7 m, ~6 deg/s of rotation
    assert set(rep["doubtful"]) == warned & set(rep["observed"])
    md = (final / "report.md").read_text()
    assert md.count("reports it observed, but the flight did not excite it") == len(rep["doubtful"])
