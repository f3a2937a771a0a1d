"""Scenarios as the issue specifies them, argument checks, and the recording folder run_sim writes."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from nvbm.messages.errors import NvbmError
from nvbm.messages.rig import load_rig
from nvbm.sim.errors import SimError
from nvbm.sim.eventcam import camera_points, project
from nvbm.sim.generate import run_sim, simulate
from nvbm.sim.physics import Physics
from nvbm.sim.scenarios import SCENARIOS, get_scenario, list_scenarios


def test_list_and_lookup():
    names = [n for n, _ in list_scenarios()]
    assert {"paper-hover", "paper-square", "mars-far"} <= set(names)
    assert all(desc for _, desc in list_scenarios())
    assert get_scenario("paper-square").name == "paper-square"
    with pytest.raises(SimError, match="known: paper-hover, paper-square, mars-far") as exc:
        get_scenario("paper-sqare")
    assert isinstance(exc.value, NvbmError)


@pytest.mark.parametrize("name", ["paper-hover", "paper-square"])
def test_paper_rig_matches_the_experiment(name):
    rig = get_scenario(name).rig
    cam = rig.camera
    assert (cam.width, cam.height, cam.cx, cam.cy) == (640, 480, 320.0, 240.0)
    assert cam.fx == cam.fy == 772.5 and cam.hfov_deg == pytest.approx(45.0, abs=0.01)
    assert not cam.has_distortion
    assert np.array_equal(rig.camera_imu.R_CB, [[0, -1, 0], [0, 0, -1], [1, 0, 0]])
    assert 0 < np.linalg.norm(rig.camera_imu.t_CB) < 0.2
    assert rig.camera_imu.time_offset_s == 0.0032
    assert tuple(rig.frequencies_hz) == (200.0, 250.0, 300.0, 350.0, 400.0, 500.0, 600.0)
    assert rig.imu.rate_hz == 200.0 and rig.imu.gravity == 9.81
    assert rig.imu.gyro_noise_density == pytest.approx(1.2e-4) and rig.imu.accel_noise_density == pytest.approx(5.9e-4)
    assert all(lm.position_sigma_m == 1e-3 for lm in rig.landmarks)
    P = rig.landmark_positions
    d = np.linalg.norm(P[:, None] - P[None], axis=-1) + np.eye(len(P)) * 1e9
    assert np.all((0.8 <= d.min(1)) & (d.min(1) <= 1.35))  # ~1 m apart
    assert np.abs(P[:, :2]).max() <= 1.5 and 0.0 < P[:, 2].min() and P[:, 2].max() <= 3.0  # on the 3 m rover
    assert np.linalg.svd(P - P.mean(0), compute_uv=False)[-1] > 0.3  # far from coplanar
    assert np.ptp(P[:, 0]) >= 1.0  # >= 1 m of depth spread along the view direction (+x)


def test_mars_far_matches_the_conjecture():
    scn = get_scenario("mars-far")
    rig = scn.rig
    assert rig.imu.gravity == 3.71 and rig.camera.has_distortion
    P = rig.landmark_positions
    d = np.linalg.norm(P[:, None] - P[None], axis=-1) + np.eye(len(P)) * 1e9
    assert d.min() >= 1.9 and np.median(d.min(1)) >= 2.4 and np.ptp(P[:, 0]) == 3.0
    assert 0.3 <= P[:, 2].min() and P[:, 2].max() <= 2.8
    # inverse square: 1300 mcd at 7 m <=> ~10,600 mcd at 20 m
    assert scn.led_intensity_mcd / 20.0**2 == pytest.approx(1300.0 / 7.0**2, rel=0.01)
    res = simulate(scn, seed=0)  # events are lazy: this is trajectory, IMU and truth only
    gt = res.groundtruth
    r = np.linalg.norm(np.stack([gt["px"], gt["py"], gt["pz"] - 1.55], 1), axis=1)
    assert r.max() == pytest.approx(21.0, abs=0.6)
    all_in = res.truth.visible.all(axis=1)
    assert all_in.mean() > 0.9  # all landmarks in view most of the time


def test_projection_matches_opencv():
    rig = get_scenario("mars-far").rig
    res = simulate("mars-far", seed=1, duration_s=1.0)
    t = np.array([0.3, 0.7])
    p_C = camera_points(res.trajectory, rig, t, rig.landmark_positions)
    u, v, u0, v0, front = project(rig, p_C)
    assert front.all()
    for k in range(len(t)):
        uv_cv, _ = cv2.projectPoints(p_C[k], np.zeros(3), np.zeros(3), rig.camera.K, rig.camera.dist)
        assert np.allclose(uv_cv[:, 0, 0], u[k], atol=1e-6) and np.allclose(uv_cv[:, 0, 1], v[k], atol=1e-6)
        uv0, _ = cv2.projectPoints(p_C[k], np.zeros(3), np.zeros(3), rig.camera.K, None)
        assert np.allclose(uv0[:, 0, 0], u0[k], atol=1e-6)
    assert np.abs(u - u0).max() > 1.0  # the lens distortion is not negligible


def test_truth_agrees_with_groundtruth_poses():
    """Projections computed from the written T_LB (through R_CB, t_CB) equal the truth table."""
    res = simulate("paper-square", seed=3, duration_s=3.0)
    rig = res.rig
    gt = res.groundtruth[::20]
    from scipy.spatial.transform import Rotation

    R_LB = Rotation.from_quat(np.stack([gt["qx"], gt["qy"], gt["qz"], gt["qw"]], 1)).as_matrix()
    p_LB = np.stack([gt["px"], gt["py"], gt["pz"]], 1)
    P = rig.landmark_positions
    p_C = np.einsum("ij,tkj->tki", rig.camera_imu.R_CB, np.einsum("tji,tkj->tki", R_LB, P[None] - p_LB[:, None])) + rig.camera_imu.t_CB
    uv = p_C[..., :2] / p_C[..., 2:3] * rig.camera.fx + np.array([rig.camera.cx, rig.camera.cy])
    k = np.searchsorted(res.truth.t, gt["t"])
    assert np.allclose(res.truth.t[k], gt["t"])
    ok = res.truth.visible[k]
    assert ok.any()
    assert np.allclose(uv[..., 0][ok], res.truth.u[k][ok], atol=1e-3)  # float32 table
    assert np.allclose(uv[..., 1][ok], res.truth.v[k][ok], atol=1e-3)


def test_argument_checks():
    with pytest.raises(SimError, match="duration_s"):
        simulate("tiny", duration_s=0.0)
    with pytest.raises(SimError, match="duration_s"):
        simulate("tiny", duration_s=math.nan)
    with pytest.raises(SimError, match="seed"):
        simulate("tiny", seed=-1)
    with pytest.raises(SimError, match="Physics.background_rate_hz"):
        Physics(background_rate_hz=-1.0)
    with pytest.raises(SimError, match="led_duty"):
        Physics(led_duty=1.0)
    with pytest.raises(SimError, match="no_such_effect"):
        get_scenario("tiny").with_physics(no_such_effect=1.0)
    with pytest.raises(SimError, match="fmt"):
        run_sim("tiny", "/nonexistent/never-written", fmt="csv")


def test_every_scenario_builds_and_streams_a_little():
    for name in SCENARIOS:
        res = simulate(name, seed=0, duration_s=0.25)
        ev, src = res.all_events()
        assert len(ev) > 1000 and np.all(np.diff(ev["t"]) >= 0)
        assert len(res.groundtruth) == 51 and len(res.imu) == 50


def test_progress_is_reported_per_chunk():
    calls = []
    res = simulate("tiny", seed=0, duration_s=1.0, progress=calls.append)
    chunks = list(res.chunks())
    assert len(chunks) == 4 and calls == [0.25, 0.5, 0.75, 1.0]


def test_run_sim_writes_a_readable_recording(tmp_path):
    pytest.importorskip("nvbm.messages.recording")
    from nvbm.messages.recording import open_recording

    seen = []
    out = run_sim("tiny", tmp_path / "rec", seed=4, duration_s=0.75, fmt="npz", progress=seen.append)
    assert seen[-1] == 1.0
    rec = open_recording(out)
    res = simulate("tiny", seed=4, duration_s=0.75)
    ev = np.concatenate(list(rec.events()))
    assert np.array_equal(ev, res.all_events()[0])
    assert np.allclose(rec.imu()["gx"], res.imu["gx"]) and np.allclose(rec.groundtruth()["px"], res.groundtruth["px"])
    assert load_rig(out / "rig.toml").to_toml() == res.rig.to_toml()  # the rig round-trips exactly
    assert np.array_equal(rec.rig.landmark_positions, res.rig.landmark_positions)
    tr = np.load(out / "truth_projections.npz")
    assert set(tr.files) >= {"t", "landmark_ids", "u", "v", "visible"}
    assert tr["u"].shape == (len(tr["t"]), 4) and np.array_equal(tr["visible"], res.truth.visible)
    meta = json.loads((out / "scenario.json").read_text())
    assert meta["name"] == "tiny" and meta["seed"] == 4 and meta["duration_s"] == 0.75
    assert meta["physics"]["background_rate_hz"] == 0.2 and meta["physics"]["lamp"] is True
    assert meta["events"]["total"] == len(ev)
    # a second run into the same folder needs overwrite
    with pytest.raises(NvbmError):
        run_sim("tiny", out, seed=4, duration_s=0.25, progress=False)
    run_sim("tiny", out, seed=5, duration_s=0.25, fmt="txt", progress=False, overwrite=True)
    assert not (out / "events.npz").exists() and (out / "events.txt").exists()
    assert json.loads((out / "scenario.json").read_text())["seed"] == 5
