"""FrontEnd (frontend/pipeline.py) and its config: frequency confirmation of new landmarks, centroid carry over
the transitions' edges, the gyro and clustering settings."""

from __future__ import annotations

import numpy as np
import pytest

from nvbm.backend.pipeline import BackEnd
from nvbm.frontend.gyro import GyroIntegral
from nvbm.frontend.pipeline import FrontEnd, FrontEndConfig, _period_mean_theta
from nvbm.frontend.transitions import TRANSITION_DTYPE
from nvbm.messages.recording import open_recording
from nvbm.sim.generate import run_sim
from nvbm.sim.scenarios import get_scenario


def _run(closed_loop, rec, config):
    """The front end as `nvbm run` drives it: the TDKF's estimates fed back to its LTKF and carry."""
    fe = FrontEnd(rec.rig, config)
    out = [o.nvbms for _s, _t, o in closed_loop(rec, fe, BackEnd(rec.rig))]
    return fe, np.concatenate([o for o in out if o.shape[0]])


@pytest.fixture(scope="module")
def calm(tmp_path_factory):
    """paper-square without vibration, 3 s: landmarks 3-5 enter the view at 2.3-2.8 s."""
    sc = get_scenario("paper-square").with_physics(vibration_deg=0.0, vibration_accel_mps2=0.0)
    return open_recording(run_sim(sc, tmp_path_factory.mktemp("calm") / "rec", seed=0, duration_s=3.0, fmt="npz",
                                  progress=False))


def test_new_landmarks_report_a_confirmed_frequency(calm, closed_loop):
    rig = calm.rig
    F = dict(zip(rig.landmark_ids, rig.frequencies_hz))
    fe, nv = _run(closed_loop, calm, FrontEndConfig())
    err = np.abs(nv["freq_hz"] - np.array([F[int(i)] for i in nv["landmark_id"]]))
    assert err.max() <= 2.0  # Hz, every window including each landmark's first (paper: 3.21 Hz)
    assert fe.stats["unconfirmed"] > 0
    # without confirmation the first windows of an entering landmark carry its entry bias
    fe0, nv0 = _run(closed_loop, calm, FrontEndConfig(confirm_freq_std_hz=float("inf")))
    err0 = np.abs(nv0["freq_hz"] - np.array([F[int(i)] for i in nv0["landmark_id"]]))
    assert fe0.stats["unconfirmed"] == 0 and nv0.shape[0] > nv.shape[0]
    assert err0.max() > err.max()
    # confirmation costs at most a few windows per landmark
    assert nv.shape[0] >= nv0.shape[0] - 4 * len(F)


def test_period_mean_theta_averages_theta_over_the_last_period_s_two_on_edges():
    t_hist = np.arange(0.0, 0.1, 0.005)
    w_hist = np.stack([np.sin(2 * np.pi * 40 * t_hist), np.cos(2 * np.pi * 25 * t_hist), 0.3 + 0 * t_hist], -1)
    integral = GyroIntegral(t_hist, w_hist)
    tr = np.zeros(3, TRANSITION_DTYPE)
    tr["t"], tr["f"], tr["periods"] = [0.06, 0.07, 0.08], [200.0, 500.0, 350.0], [1, 4, 3]
    got = _period_mean_theta(integral, tr, 0.085)
    for n in range(3):  # whatever k: the edges t and t - 1/f
        times = np.array([tr["t"][n], tr["t"][n] - 1.0 / tr["f"][n]])
        np.testing.assert_allclose(got[n], integral(times).mean(axis=0), rtol=0, atol=1e-15)
    np.testing.assert_allclose(got[3], integral(np.array([0.085]))[0], rtol=0, atol=1e-15)
    # a constant rate: Theta at the period's middle t - 1/(2f)
    flat = GyroIntegral(t_hist, np.tile([0.1, -0.2, 0.3], (t_hist.size, 1)))
    np.testing.assert_allclose(_period_mean_theta(flat, tr, 0.085)[:3], flat(tr["t"] - 0.5 / tr["f"]), rtol=0,
                               atol=1e-12)


def test_centroids_are_dated_at_the_middle_of_the_last_period(calm, closed_loop):
    """Against the simulator's 1 kHz pixel truth, the carried centroids neither lead nor lag."""
    fe, nv = _run(closed_loop, calm, FrontEndConfig())
    truth = np.load(calm.path / "truth_projections.npz")
    col = {int(l): j for j, l in enumerate(truth["landmark_ids"])}
    late = nv["t"] >= 0.5
    def err(shift):
        e = []
        for r in nv[late]:
            j = col[int(r["landmark_id"])]
            tu = np.interp(r["t"] + shift, truth["t"], truth["u"][:, j])
            tv = np.interp(r["t"] + shift, truth["t"], truth["v"][:, j])
            e.append(np.hypot(r["u_px"] - tu, r["v_px"] - tv))
        return float(np.mean(e))
    e0 = err(0.0)
    assert e0 < 0.2  # px
    assert e0 <= min(err(-2e-3), err(2e-3))  # a 2 ms lead or lag would fit the truth better


def test_ltkf_tracks_beat_the_centroids_on_a_calm_platform(calm, tmp_path):
    from nvbm.runner import run_offline

    m = run_offline(calm, tmp_path / "out", estimators=("tdkf",)).report["frontend_metrics"]
    assert m["track_reference"].startswith("pixel truth")
    assert m["centroid_error_mean_px"] < 0.2
    assert m["track_error_mean_px"] < m["centroid_error_mean_px"], m


def test_config_rejects_a_predictor_it_cannot_fit():
    for bad in (dict(gyro_lookahead=-1), dict(gyro_ar_order=0), dict(gyro_ar_fit=4, gyro_ar_order=4),
                dict(gyro_lookahead=True), dict(gyro_ar_fit=2.5)):
        with pytest.raises(ValueError, match="FrontEndConfig.gyro_"):
            FrontEndConfig(**bad)
    assert FrontEndConfig(gyro_lookahead=0).gyro_lookahead == 0  # off: the plain natural spline


def test_config_clustering_names_a_mixture_fit():
    assert FrontEndConfig().clustering == "fast"
    for bad in ("skl", "", None, "FAST"):
        with pytest.raises(ValueError, match=r"FrontEndConfig.clustering must be one of 'fast', 'sklearn', got"):
            FrontEndConfig(clustering=bad)


def test_front_end_runs_the_configured_mixture_fit(paper_rig):
    from nvbm.frontend.clustering import MIXTURE_FITS

    for name in ("fast", "sklearn"):
        ident = FrontEnd(paper_rig, FrontEndConfig(clustering=name)).identifier
        assert ident.clustering == name and ident._fit is MIXTURE_FITS[name]
