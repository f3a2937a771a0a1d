"""``nvbm run --rover-model`` end to end on a driving rover (issue 17 item 3: the filter and the smoothers).

One 5 s ``rover-drive`` recording (seed 0), four runs: the default (``imu``: the recording has
``rover_imu.txt`` and the rig ``[rover_imu]``), ``static`` (the paper's model), ``constant-velocity``
(the rover IMU unused), and the same recording
without ``rover_imu.txt`` (the default is then ``static``: bit for bit the ``static`` run, the code path
of a recording without a rover IMU). The ``imu``, ``static`` and no-rover-IMU runs have the TDKF and both
smoothers, the ``constant-velocity`` run the TDKF and the fixed-lag smoother. Bad ``--rover-model``
values are one error line before anything starts.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from cli_checks import one_error_line
from nvbm.cli import main
from nvbm.evaluation.report import report_md
from nvbm.messages.formats import open_any
from nvbm.runner import compute_run
from nvbm.sim.generate import run_sim


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Path:
    return Path(run_sim("rover-drive", tmp_path_factory.mktemp("rec") / "drive", seed=0, duration_s=5.0, fmt="npz",
                        progress=False))


@pytest.fixture(scope="module")
def without_rover_imu(drive, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rec") / "no_rover_imu"
    shutil.copytree(drive, out)
    (out / "rover_imu.txt").unlink()
    return out


@pytest.fixture(scope="module")
def runs(drive, without_rover_imu):
    every = ("tdkf", "smoother", "batch")
    return {
        "imu": compute_run(open_any(drive), estimators=every),
        "static": compute_run(open_any(drive), estimators=every, rover_model="static"),
        "cv": compute_run(open_any(drive), estimators=("tdkf", "smoother"), rover_model="constant-velocity"),
        "no_rover_imu": compute_run(open_any(without_rover_imu), estimators=every),
    }


def _mean_axis_mm(run) -> float:
    return 1e3 * run.report["tdkf_metrics"]["position_mean_axis_m"]  # the worst axis


def test_the_rover_imu_takes_the_tdkf_to_millimetres(runs):
    """After the 1 s of convergence the metrics skip, the worst axis's mean error: the static model
    is off by centimetres (the rover turns and accelerates under it), the rover IMU's relative
    kinematics bring it under 3 mm (issue 17's target: 2 mm at 4-8 m; 1.9 mm here, static 39 mm) and
    the largest error under 3 cm; the front end's centroids follow (the relative rate in its
    rotation model) and nothing is identified wrongly."""
    imu, static = runs["imu"].report, runs["static"].report
    assert imu["rover_model"]["model"] == "imu" and imu["rover_model"]["tdkf"] == "imu"
    assert imu["rover_model"]["frontend"] == "imu"
    assert static["rover_model"]["model"] == "static" and static["rover_model"]["frontend"] == "static"
    assert _mean_axis_mm(runs["imu"]) < 3.0
    assert _mean_axis_mm(runs["static"]) > 10 * _mean_axis_mm(runs["imu"])
    assert imu["tdkf_metrics"]["position_max_axis_m"] < 0.03
    assert imu["frontend_metrics"]["wrong_identifications"] == 0
    assert imu["frontend_metrics"]["centroid_error_mean_px"] < 0.5
    assert static["frontend_metrics"]["centroid_error_mean_px"] > 2 * imu["frontend_metrics"]["centroid_error_mean_px"]
    assert "Rover model: imu (tdkf imu, frontend imu, smoother imu, batch imu)." in report_md(imu)


def test_constant_velocity_is_between_static_and_the_rover_imu(runs):
    """Without the rover's IMU, its rate estimated from PnP and the UAV gyro: the largest error falls
    well below the static model's (measured 38 mm against 284 mm) and the mean below it (17 against
    39 mm), still far from what the rover IMU gives (the rover's linear acceleration is only the
    TDKF's bias state here)."""
    cv, static = runs["cv"].report, runs["static"].report
    assert cv["rover_model"] == {"model": "constant-velocity", "tdkf": "constant-velocity",
                                 "frontend": "constant-velocity", "smoother": "constant-velocity", "batch": None}
    assert cv["tdkf_metrics"]["position_max_axis_m"] < 0.3 * static["tdkf_metrics"]["position_max_axis_m"]
    assert _mean_axis_mm(runs["cv"]) < 0.75 * _mean_axis_mm(runs["static"])
    assert _mean_axis_mm(runs["cv"]) > 3 * _mean_axis_mm(runs["imu"])
    assert cv["frontend_metrics"]["wrong_identifications"] == 0


def _smoother_mm(run, name: str) -> tuple[float, float]:
    m = run.report[f"{name}_metrics"]
    return 1e3 * m["position_mean_axis_m"], 1e3 * m["position_max_axis_m"]  # the worst axis


def test_the_rover_imu_takes_the_smoothers_to_millimetres(runs):
    """Both smoothers with the rover's IMU (``backend/smoother/relative.py``): after the metrics'
    1 s the worst axis's mean error under 4 mm and the largest under 15 mm (a bound for this short
    run, 4 s after convergence with the rover still speeding up: fixed-lag 1.64 / 8.6 mm, batch
    1.24 / 2.9 mm measured, static 1.56 / 0.81 m; on 12 s the fixed-lag measured
    0.75-1.34 mm and the batch 0.74-0.92 mm, bench/rover.py), where the static model is off by
    more than twenty times that (tens of centimetres); the report says which model each ran."""
    imu, static = runs["imu"], runs["static"]
    assert imu.report["rover_model"] == {"model": "imu", "tdkf": "imu", "frontend": "imu", "smoother": "imu",
                                         "batch": "imu"}
    assert static.report["rover_model"]["smoother"] == "static" and static.report["rover_model"]["batch"] == "static"
    for name in ("smoother", "batch"):
        mean, mx = _smoother_mm(imu, name)
        assert mean < 4.0 and mx < 15.0, (name, mean, mx)
        assert _smoother_mm(static, name)[0] > 20 * mean, name


def test_no_rover_imu_is_the_static_code_path_bit_for_bit(runs):
    assert runs["no_rover_imu"].report["rover_model"]["model"] == "static"
    for name in ("tdkf", "smoother", "batch"):
        a, b = runs["no_rover_imu"].estimates[name], runs["static"].estimates[name]
        assert a.shape == b.shape and a.shape[0] > 300, name
        assert a.tobytes() == b.tobytes(), name
    ta, tb = runs["no_rover_imu"].frontend_outputs()[1], runs["static"].frontend_outputs()[1]
    assert ta.tobytes() == tb.tobytes()


def test_a_bad_rover_model_is_one_error_line_before_anything_starts(tmp_path, capsys, nothing_may_start):
    assert main(["run", "rec-never-read", "--out", str(tmp_path / "out"), "--rover-model", "moving"]) == 2
    one_error_line(capsys, "--rover-model 'moving': expected static, constant-velocity or imu")
    assert not (tmp_path / "out").exists()


def test_the_imu_model_without_a_rover_imu_is_refused_before_any_output(without_rover_imu, tmp_path, capsys):
    model, expect = "imu", "--rover-model imu: the recording has no rover IMU (rover_imu.txt); expected both"
    out = tmp_path / "out"
    assert main(["-q", "run", str(without_rover_imu), "--out", str(out), "--estimators", "tdkf", "--no-plots",
                 "--rover-model", model]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"nvbm: error: {expect}"), err
    assert list(tmp_path.iterdir()) == []  # no output folder, no staged one
