"""Seeded calibration errors (``nvbm.sim.calibration_errors``, ``nvbm sim --miscalibrate``): the draws
follow the declared sigmas, the written rig minus the truth is what the errors say, scale 0 is the
exact rig, and the simulation itself runs on the truth."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from nvbm.cli import main
from nvbm.messages.rig import DOWN_L, Uncertainty, load_rig
from nvbm.sim import SimError, get_scenario, run_sim
from nvbm.sim.calibration_errors import REAL_CALIBRATION, declared_truth, miscalibrate

SCENARIOS = ("paper-square", "paper-slope", "mars-far", "tiny")
N_DRAWS = 200


def _draws(rig, n=N_DRAWS, **kw):
    return [miscalibrate(rig, seed, **kw)[1] for seed in range(n)]


def _sigma_ok(x: np.ndarray, sigma: float) -> None:
    """x: zero-mean normal draws of known sigma. sum(x^2)/sigma^2 ~ chi2(n): inside its 1e-6 two-sided
    quantiles (n = 200: the sample sigma within ~ -16 %/+18 %; n = 600: ~ -10 %/+10 %), and the mean
    within 5 standard errors."""
    x = np.ravel(x)
    n = len(x)
    q = float(np.sum(x * x) / sigma**2)
    assert chi2.ppf(1e-6, n) < q < chi2.ppf(1 - 1e-6, n), (np.sqrt(q / n), n)
    assert abs(x.mean()) < 5 * sigma / np.sqrt(n)


@pytest.mark.parametrize("name", ["paper-square", "mars-far", "tiny"])
def test_draws_follow_the_real_calibration_sigmas(name):
    """Rigs without an [uncertainty] table get REAL_CALIBRATION and 3 mm landmarks."""
    rig = get_scenario(name).true_rig
    errs = _draws(rig)
    u = REAL_CALIBRATION
    cam = [e["camera"] for e in errs]
    ci = [e["camera_imu"] for e in errs]
    _sigma_ok(np.array([c["focal_rel"] for c in cam]), u.focal_rel)
    # one common factor: fy's relative error is fx's
    assert all(abs(c["fy_px"] / rig.camera.fy - c["fx_px"] / rig.camera.fx) < 1e-15 for c in cam)
    _sigma_ok(np.array([[c["cx_px"], c["cy_px"]] for c in cam]), u.principal_px)
    rot = np.array([c["R_CB_rotvec_deg"] for c in ci])
    _sigma_ok(rot, 0.15)
    for axis in range(3):  # each axis of C, 200 draws each
        _sigma_ok(rot[:, axis], 0.15)
    _sigma_ok(np.array([c["t_CB_m"] for c in ci]), 0.003)
    _sigma_ok(np.array([c["time_offset_s"] for c in ci]), 0.001)
    dP = np.array([e["landmarks"]["position_m"] for e in errs])  # (draws, N, 3)
    _sigma_ok(dP, 0.003)
    dist = np.array([c["distortion"] for c in cam])
    if rig.camera.has_distortion:  # mars-far
        for k, s in enumerate(u.distortion[:4]):
            _sigma_ok(dist[:, k], s)
        assert np.all(dist[:, 4] == 0.0)  # k3 sigma 0: kept
        assert errs[0]["uncertainty"]["distortion"] == list(u.distortion)
    else:  # an undistorted lens stays undistorted
        assert np.all(dist == 0.0) and errs[0]["uncertainty"]["distortion"] is None
    # independent streams: no correlation between quantities (|r| < 5 / sqrt(n))
    f = np.array([c["focal_rel"] for c in cam])
    for other in (np.array([c["cx_px"] for c in cam]), rot[:, 0], np.array([c["time_offset_s"] for c in ci]), dP[:, 0, 0]):
        assert abs(np.corrcoef(f, other)[0, 1]) < 5 / np.sqrt(N_DRAWS)


def test_a_rig_with_its_own_table_draws_from_it():
    """paper-slope declares only gravity_tilt_deg: nothing else drawn but the landmarks (their own 1 mm);
    the written rig says level; an explicit table overrides."""
    truth = get_scenario("paper-slope").true_rig
    errs = _draws(truth)
    for e in errs:
        assert e["camera"]["fx_px"] == 0.0 and e["camera"]["cx_px"] == 0.0 and e["camera_imu"]["R_CB_angle_deg"] == 0.0
        assert e["camera_imu"]["t_CB_m"] == [0.0] * 3 and e["camera_imu"]["time_offset_s"] == 0.0
        assert e["gravity"]["written_direction_L"] == list(DOWN_L)
        assert e["gravity"]["angle_deg"] == pytest.approx(9.4254, abs=1e-3)
        assert e["uncertainty"]["gravity_tilt_deg"] == 10.0
    _sigma_ok(np.array([e["landmarks"]["position_m"] for e in errs]), 1e-3)
    explicit = Uncertainty(focal_rel=0.01, t_CB_m=(0.001, 0.002, 0.004))
    errs = _draws(truth, uncertainty=explicit)
    _sigma_ok(np.array([e["camera"]["focal_rel"] for e in errs]), 0.01)
    t = np.array([e["camera_imu"]["t_CB_m"] for e in errs])
    for axis, s in enumerate((0.001, 0.002, 0.004)):
        _sigma_ok(t[:, axis], s)
    # no gravity_tilt_deg declared: the gravity direction is written as given (the truth's)
    assert errs[0]["gravity"]["angle_deg"] == 0.0


def test_scale_multiplies_the_draws_and_declaring_one_sigma_leaves_the_others():
    rig = get_scenario("paper-square").rig
    _, e1 = miscalibrate(rig, 7)
    _, e3 = miscalibrate(rig, 7, scale=3.0)
    assert e3["camera"]["cx_px"] == pytest.approx(3 * e1["camera"]["cx_px"], rel=1e-12)
    assert np.allclose(e3["landmarks"]["position_m"], 3 * np.array(e1["landmarks"]["position_m"]), rtol=1e-9)
    assert e3["uncertainty"] == e1["uncertainty"]  # the table keeps the declared sigmas
    _, e_nf = miscalibrate(rig, 7, uncertainty=replace(REAL_CALIBRATION, focal_rel=None, distortion=None),
                           landmark_sigma_m=0.003)
    assert e_nf["camera"]["fx_px"] == 0.0
    for k in ("R_CB_rotvec_deg", "t_CB_m", "time_offset_s"):
        assert e_nf["camera_imu"][k] == e1["camera_imu"][k]
    assert e_nf["landmarks"] == e1["landmarks"] and e_nf["camera"]["cx_px"] == e1["camera"]["cx_px"]
    assert miscalibrate(rig, 8)[1]["camera"] != e1["camera"]  # another seed, other errors


def _diff(written, truth) -> dict:
    """Written minus true, recomputed from two loaded rigs."""
    cw, ct, ew, et = written.camera, truth.camera, written.camera_imu, truth.camera_imu
    return {
        "fx": cw.fx - ct.fx, "fy": cw.fy - ct.fy, "cx": cw.cx - ct.cx, "cy": cw.cy - ct.cy,
        "dist": np.subtract(cw.distortion, ct.distortion),
        "rot_deg": np.degrees(Rotation.from_matrix(ew.R_CB @ et.R_CB.T).as_rotvec()),
        "t": ew.t_CB - et.t_CB, "off": ew.time_offset_s - et.time_offset_s,
        "P": written.landmark_positions - truth.landmark_positions,
    }


def _matches(d: dict, e: dict) -> None:
    c, ci = e["camera"], e["camera_imu"]
    for key, ek in (("fx", "fx_px"), ("fy", "fy_px"), ("cx", "cx_px"), ("cy", "cy_px")):
        assert d[key] == pytest.approx(c[ek], abs=1e-12)
    assert np.allclose(d["dist"], c["distortion"], atol=1e-15)
    assert np.allclose(d["rot_deg"], ci["R_CB_rotvec_deg"], atol=1e-9)
    assert np.allclose(d["t"], ci["t_CB_m"], atol=1e-15) and d["off"] == pytest.approx(ci["time_offset_s"], abs=1e-16)
    assert np.allclose(d["P"], e["landmarks"]["position_m"], atol=1e-15)


@pytest.mark.parametrize("name", SCENARIOS)
@pytest.mark.parametrize("seed", [0, 11, 12345])
def test_written_minus_true_files_are_the_recorded_errors(tmp_path, name, seed):
    """Through the TOML text: rig.toml minus rig_true.toml (both loaded with load_rig) is the errors dict."""
    truth = get_scenario(name).true_rig
    written, errors = miscalibrate(truth, seed)
    (tmp_path / "rig.toml").write_text(written.to_toml())
    (tmp_path / "rig_true.toml").write_text(declared_truth(truth).to_toml())
    w, t = load_rig(tmp_path / "rig.toml"), load_rig(tmp_path / "rig_true.toml")
    _matches(_diff(w, t), errors)
    assert w.uncertainty == t.uncertainty and w.uncertainty.declared
    assert [lm.position_sigma_m for lm in w.landmarks] == [lm.position_sigma_m for lm in t.landmarks]
    assert np.array_equal(w.frequencies_hz, t.frequencies_hz) and w.imu.rate_hz == t.imu.rate_hz


@pytest.mark.parametrize("name", SCENARIOS)
def test_scale_zero_writes_the_exact_values_with_the_table(name):
    truth = get_scenario(name).true_rig
    written, errors = miscalibrate(truth, 5, scale=0.0)
    true = declared_truth(truth)
    w_text = written.to_toml()
    if truth.imu.level:
        assert w_text == true.to_toml()
    else:  # paper-slope: the tilt is declared unknown, so only the gravity direction differs
        assert written.imu.level and replace(written, imu=true.imu).to_toml() == true.to_toml()
    assert written.uncertainty.declared
    assert errors["camera"]["fx_px"] == 0.0 and errors["landmarks"]["norm_m"] == [0.0] * len(truth.landmarks)


@pytest.mark.parametrize("bad,match", [
    (dict(seed=-1), "seed: expected an integer >= 0"),
    (dict(seed=1.5), "seed: expected an integer >= 0"),
    (dict(scale=-1.0), "scale: expected a finite number >= 0"),
    (dict(scale=float("nan")), "scale: expected a finite number >= 0"),
    (dict(uncertainty={"focal_rel": 0.1}), "uncertainty: expected an Uncertainty or None, got dict"),
    (dict(landmark_sigma_m=0.0), "landmark_sigma_m: expected a finite number of metres > 0"),
    (dict(uncertainty=Uncertainty(focal_rel=-0.1)), r"uncertainty: <uncertainty>:2 \[uncertainty.focal_rel\]: expected a number >= 0"),
    (dict(uncertainty=Uncertainty(time_offset_s=0.5)), r"uncertainty: .*implausibly large"),
    (dict(scale=1e5), r"the drawn rig is not a valid rig \(focal length .*\); scale 100000 times the declared sigmas is too large"),
    (dict(uncertainty=Uncertainty(principal_px=10.0), scale=100.0), r"principal point .* outside the 320x240 sensor"),
    (dict(uncertainty=Uncertainty(time_offset_s=0.1), scale=100.0), r"time_offset_s = .* \(expected \|offset\| <= 1 s\)"),
])
def test_bad_arguments_are_one_error(bad, match):
    kw = {"seed": 0, **bad}
    seed = kw.pop("seed")
    with pytest.raises(SimError, match=match):
        miscalibrate(get_scenario("tiny").rig, seed, **kw)


def test_run_sim_runs_on_the_truth_and_records_the_errors(tmp_path):
    """The same simulation with and without --miscalibrate: identical streams, only the rig files differ."""
    a = run_sim("tiny", tmp_path / "a", seed=3, duration_s=0.3, fmt="npz", progress=False)
    b = run_sim("tiny", tmp_path / "b", seed=3, duration_s=0.3, fmt="npz", progress=False, miscalibrate=True,
                calibration_seed=9)
    for f in ("events.npz", "imu.txt", "groundtruth.txt", "truth_projections.npz"):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    assert (a / "rig.toml").read_text() != (b / "rig.toml").read_text() and not (a / "rig_true.toml").exists()
    truth = load_rig(b / "rig_true.toml")
    assert truth.camera == load_rig(a / "rig.toml").camera and truth.uncertainty.declared
    meta = json.loads((b / "scenario.json").read_text())
    e = meta["calibration_errors"]
    assert e["seed"] == 9 and e["scale"] == 1.0 and e["schema"] == "nvbm.sim.calibration_errors/1"
    _matches(_diff(load_rig(b / "rig.toml"), truth), e)
    assert json.loads((a / "scenario.json").read_text())["calibration_errors"] is None
    with pytest.raises(SimError, match="only with miscalibrate=True"):
        run_sim("tiny", tmp_path / "c", seed=3, duration_s=0.3, calibration_scale=2.0, progress=False)
    assert not (tmp_path / "c").exists()


def test_paper_slope_miscalibrated_keeps_the_written_rig_level(tmp_path):
    out = run_sim("paper-slope", tmp_path / "s", seed=2, duration_s=0.2, fmt="npz", progress=False,
                  miscalibrate=True, calibration_scale=0.0)
    w, t = load_rig(out / "rig.toml"), load_rig(out / "rig_true.toml")
    assert w.imu.level and t.imu.tilt_deg == pytest.approx(9.4254, abs=1e-3)
    e = json.loads((out / "scenario.json").read_text())["calibration_errors"]
    assert e["scale"] == 0.0 and e["gravity"]["angle_deg"] == pytest.approx(9.4254, abs=1e-3)
    assert np.array_equal(w.landmark_positions, t.landmark_positions) and w.camera == t.camera


def test_cli_miscalibrate(tmp_path, capsys):
    out = tmp_path / "rec"
    assert main(["-q", "sim", "tiny", "--out", str(out), "--duration", "0.5", "--seed", "4", "--miscalibrate",
                 "--calibration-scale", "2", "--format", "npz"]) == 0
    assert "rig_true.toml" in capsys.readouterr().out
    e = json.loads((out / "scenario.json").read_text())["calibration_errors"]
    assert e["seed"] == 4 and e["scale"] == 2.0  # --calibration-seed defaults to --seed
    _matches(_diff(load_rig(out / "rig.toml"), load_rig(out / "rig_true.toml")), e)
    _, want = miscalibrate(get_scenario("tiny").rig, 4, scale=2.0)
    assert e["camera"] == want["camera"] and e["camera_imu"] == want["camera_imu"]


@pytest.mark.parametrize("flags,message", [
    (["--calibration-seed", "3"], "nvbm: error: --calibration-seed 3: expected only with --miscalibrate"),
    (["--calibration-scale", "0.5"], "nvbm: error: --calibration-scale 0.5: expected only with --miscalibrate"),
    (["--miscalibrate", "--calibration-scale", "-1"], "nvbm: error: --calibration-scale -1: expected a finite factor >= 0"),
    (["--miscalibrate", "--calibration-scale", "inf"], "nvbm: error: --calibration-scale inf: expected a finite factor >= 0"),
    (["--miscalibrate", "--calibration-seed", "-2"], "nvbm: error: --calibration-seed -2: expected an integer >= 0"),
    (["--miscalibrate", "--calibration-scale", "1e6"], "nvbm: error: miscalibrate: the drawn rig is not a valid rig"),
])
def test_cli_bad_calibration_flags_are_one_line_before_the_run(tmp_path, capsys, flags, message):
    out = tmp_path / "rec"
    assert main(["-q", "sim", "tiny", "--out", str(out), "--duration", "0.5", *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(message) and "\n" not in err
    assert not out.exists() and not any(tmp_path.iterdir())  # nothing simulated or staged
