"""FrontEnd: frequency confirmation of new landmarks, centroid carry over the transitions' edges."""

from __future__ import annotations

import numpy as np
import pytest

from frontend.pipeline import FrontEnd, FrontEndConfig, _edge_mean_theta, _SplineGyroIntegral
from frontend.transitions import TRANSITION_DTYPE
from messages.recording import open_recording
from sim.generate import run_sim
from sim.scenarios import get_scenario


def _run(rec, config):
    fe = FrontEnd(rec.rig, config)
    imu = rec.imu()
    t_cam = imu["t"] + rec.rig.camera_imu.time_offset_s
    out, k = [], 0
    for batch in rec.events(batch_events=200_000):
        out.append(fe.process_events(batch, close_windows=False).nvbms)
        k_end = int(np.searchsorted(t_cam, batch["t"][-1], side="right"))
        for j in range(k, k_end):
            out.append(fe.process_imu(imu[j : j + 1]).nvbms)
        k = k_end
    return fe, np.concatenate([o for o in out if o.shape[0]])


@pytest.fixture(scope="module")
def calm(tmp_path_factory):
    """paper-square without vibration, 3 s: landmarks 3-5 enter the view at 2.3-2.8 s."""
    sc = get_scenario("paper-square").with_physics(vibration_deg=0.0, vibration_accel_mps2=0.0)
    return open_recording(run_sim(sc, tmp_path_factory.mktemp("calm") / "rec", seed=0, duration_s=3.0, fmt="npz",
                                  progress=False))


def test_new_landmarks_report_a_confirmed_frequency(calm):
    rig = calm.rig
    F = dict(zip(rig.landmark_ids, rig.frequencies_hz))
    fe, nv = _run(calm, FrontEndConfig())
    err = np.abs(nv["freq_hz"] - np.array([F[int(i)] for i in nv["landmark_id"]]))
    assert err.max() <= 2.0  # Hz, every window including each landmark's first (paper: 3.21 Hz)
    assert fe.stats["unconfirmed"] > 0
    # without confirmation the first windows of an entering landmark carry its entry bias
    fe0, nv0 = _run(calm, FrontEndConfig(confirm_freq_std_hz=float("inf")))
    err0 = np.abs(nv0["freq_hz"] - np.array([F[int(i)] for i in nv0["landmark_id"]]))
    assert fe0.stats["unconfirmed"] == 0 and nv0.shape[0] > nv.shape[0]
    assert err0.max() > err.max()
    # confirmation costs at most a few windows per landmark
    assert nv.shape[0] >= nv0.shape[0] - 4 * len(F)


def test_edge_mean_theta_averages_theta_over_the_k_plus_1_on_edges():
    t_hist = np.arange(0.0, 0.1, 0.005)
    w_hist = np.stack([np.sin(2 * np.pi * 40 * t_hist), np.cos(2 * np.pi * 25 * t_hist), 0.3 + 0 * t_hist], -1)
    integral = _SplineGyroIntegral(t_hist, w_hist)
    tr = np.zeros(3, TRANSITION_DTYPE)
    tr["t"], tr["f"], tr["periods"] = [0.06, 0.07, 0.08], [200.0, 500.0, 350.0], [1, 4, 3]
    got = _edge_mean_theta(integral, tr, 0.085)
    for n in range(3):
        times = tr["t"][n] - np.arange(tr["periods"][n] + 1) / tr["f"][n]
        np.testing.assert_allclose(got[n], integral(times).mean(axis=0), rtol=0, atol=1e-15)
    np.testing.assert_allclose(got[3], integral(np.array([0.085]))[0], rtol=0, atol=1e-15)
    # a constant rate: the mean over the edges is Theta at their mean time t - k/(2f)
    flat = _SplineGyroIntegral(t_hist, np.tile([0.1, -0.2, 0.3], (t_hist.size, 1)))
    t_mid = tr["t"] - tr["periods"] / (2 * tr["f"])
    np.testing.assert_allclose(_edge_mean_theta(flat, tr, 0.085)[:3], flat(t_mid), rtol=0, atol=1e-12)
