"""GMM + BIC (paper §III-B, Alg. 1): fast path vs scikit-learn; LandmarkIdentifier end to end."""

from __future__ import annotations

import numpy as np
import pytest

from nvbm.frontend.clustering import GmmFit, LandmarkIdentifier, fit_gmm_bic, fit_gmm_bic_sklearn
from nvbm.frontend.transitions import TRANSITION_DTYPE, TransitionDetector
from frontend_synth import Led, SensorModel, scene_events, transition_like_freqs

PAPER = (200.0, 250.0, 300.0, 350.0, 400.0, 500.0, 600.0)
OTHER = (220.0, 310.0, 450.0, 530.0, 640.0, 720.0, 800.0)


def _windows(seed: int, n: int, noisy: bool):
    """Seeded windows of 1-7 landmarks from the paper's table and another one.

    Clean: transitions over 3-4 periods (what the identifier clusters) with 15-40 us jitter, or
    single-period ones with 15-25 us. Noisy: the former plus 0-30 mains samples near 100 Hz and
    0-3 uniform outliers.
    """
    rng = np.random.default_rng(seed)
    for i in range(n):
        table = PAPER if i % 2 == 0 else OTHER
        k = int(rng.integers(1, 8))
        fr = np.sort(rng.choice(table, k, replace=False))
        counts = rng.integers(30, 200, k)
        if noisy:
            f = transition_like_freqs(
                rng, fr, counts, jitter_s=rng.uniform(15e-6, 40e-6), periods=(3, 4),
                noise=int(rng.integers(0, 4)), noise_band=(150.0, 1000.0), mains=int(rng.integers(0, 31)),
            )
        elif i % 4 < 2:
            f = transition_like_freqs(rng, fr, counts, jitter_s=rng.uniform(15e-6, 40e-6), periods=(3, 4))
        else:
            f = transition_like_freqs(rng, fr, counts, jitter_s=rng.uniform(15e-6, 25e-6))
        yield fr, f


def _log_lik(f, fit: GmmFit) -> float:
    d = f[:, None] - fit.means[None, :]
    lp = np.log(fit.weights) - 0.5 * np.log(2 * np.pi * fit.stds**2) - 0.5 * d * d / fit.stds**2
    m = lp.max(axis=1)
    return float(np.sum(m + np.log(np.exp(lp - m[:, None]).sum(axis=1))))


def test_bic_is_the_standard_one():
    rng = np.random.default_rng(1)
    f = transition_like_freqs(rng, (200.0, 300.0, 500.0), (120, 80, 150), jitter_s=25e-6, periods=(3, 4))
    for fit in (fit_gmm_bic(f), fit_gmm_bic_sklearn(f)):
        J, n = fit.n_components, f.size
        assert J == 3
        # BIC = -2 ln L + (3J - 1) ln N: J means, J variances, J - 1 free weights
        assert fit.bic[J - 1] == pytest.approx(-2.0 * _log_lik(f, fit) + (3 * J - 1) * np.log(n), abs=0.05)
        assert np.all(np.abs(fit.means - (200.0, 300.0, 500.0)) < 1.0)
        assert fit.labels.shape == (n,) and set(np.unique(fit.labels)) == {0, 1, 2}


def test_sklearn_reference_with_restarts():
    rng = np.random.default_rng(3)
    f = transition_like_freqs(rng, (200.0, 250.0, 600.0), (60, 40, 90), jitter_s=30e-6, periods=(3, 4))
    fast, ref = fit_gmm_bic(f), fit_gmm_bic_sklearn(f, 6, seed=2, n_init=3)
    assert ref.n_components == fast.n_components == 3
    np.testing.assert_allclose(ref.means, fast.means, atol=0.5)
    with pytest.raises(ValueError):
        fit_gmm_bic_sklearn(f, 6, n_init=0)  # scikit-learn's own check


def test_fast_agrees_with_sklearn_on_clean_windows():
    agree, n = 0, 0
    for fr, f in _windows(100, 16, noisy=False):
        a, b = fit_gmm_bic(f), fit_gmm_bic_sklearn(f)
        n += 1
        if a.n_components == b.n_components and np.max(np.abs(a.means - b.means)) < 0.5:
            agree += 1
        # where they differ (overlapping 640/720/800 clusters, where scikit-learn stops early at
        # its tol), the fast fit is never the worse one by more than 2 BIC units
        assert a.bic.min() <= b.bic.min() + 2.0
        for F in fr:  # every landmark has its component
            assert np.min(np.abs(a.means - F)) < 0.02 * F
    assert agree >= 14, f"J_opt and means (0.5 Hz) agree on {agree}/{n} windows"


def test_fast_fits_noisy_windows_at_least_as_well_as_sklearn():
    # with mains and isolated outliers the BIC optimum has degenerate one-point components and
    # both fits are local optima; the fast one must not be the worse one and must keep every LED
    not_worse, n = 0, 0
    for fr, f in _windows(101, 10, noisy=True):
        a, b = fit_gmm_bic(f), fit_gmm_bic_sklearn(f)
        n += 1
        not_worse += a.bic.min() <= b.bic.min() + 2.0
        for F in fr:
            assert np.min(np.abs(a.means - F)) < 0.02 * F
    assert not_worse >= 9, f"fast fit not worse on {not_worse}/{n} noisy windows"


def test_warm_start_gives_the_same_fit():
    rng = np.random.default_rng(2)
    fr = (220.0, 450.0, 640.0, 800.0)
    f1 = transition_like_freqs(rng, fr, (150, 120, 180, 160), jitter_s=30e-6, periods=(3, 4))
    f2 = transition_like_freqs(rng, fr, (150, 120, 180, 160), jitter_s=30e-6, periods=(3, 4))
    prev = fit_gmm_bic(f1)
    cold, warm = fit_gmm_bic(f2), fit_gmm_bic(f2, init=prev.means)
    assert warm.n_components == cold.n_components == 4
    assert np.max(np.abs(warm.means - cold.means)) < 0.5
    # a stale warm start (a landmark gone, a wrong mean) does not hurt
    stale = fit_gmm_bic(f2, init=np.array([300.0, 450.0, 999.0]))
    assert stale.n_components == 4 and np.max(np.abs(stale.means - cold.means)) < 0.5


def test_small_and_bad_inputs():
    e = fit_gmm_bic(np.empty(0))
    assert e.n_components == 0 and e.labels.shape == (0,)
    one = fit_gmm_bic([400.0])
    assert one.n_components == 1 and one.means[0] == pytest.approx(400.0)
    assert fit_gmm_bic([400.0, 401.0, 402.0], j_max=10).bic[3:].tolist() == [np.inf] * 7
    for bad in ([np.nan, 400.0], [-1.0, 400.0]):
        with pytest.raises(ValueError):
            fit_gmm_bic(bad)
    with pytest.raises(ValueError):
        fit_gmm_bic([400.0], j_max=0)
    assert np.array_equal(one.predict([399.0, 1000.0]), [0, 0])


# --------------------------------------------------------------------------- identifier


def _scene(seed, freqs, jitter_s, duration=0.25, vel=(0.0, 0.0), offset_rel=0.0, extra=None):
    """Events of LEDs at ``freqs`` (true frequencies off nominal by up to ``offset_rel``), spread
    over the sensor, plus background noise, 3 hot pixels, a 100 Hz mains lamp, and ``extra``."""
    rng = np.random.default_rng(seed)
    true = np.asarray(freqs) * (1.0 + offset_rel * rng.uniform(-1.0, 1.0, len(freqs)))
    pos = [(60.0 + 75.0 * i, 80.0 + 45.0 * i) for i in range(len(freqs))]
    leds = [Led(f, u, v, phase_s=rng.uniform(0, 1 / f), vel_px_s=vel) for f, (u, v) in zip(true, pos)]
    leds += list(extra or [])
    ev = scene_events(rng, leds, 0.0, duration, SensorModel(jitter_s=jitter_s), background_hz=50_000.0)
    return TransitionDetector(640, 480)(ev), true, pos


def _run(identifier, tr, duration, truth):
    """Per 10 ms window: identifications checked against ``truth`` {landmark id: (f_true, (u, v), vel)}."""
    edges = np.searchsorted(tr["t"], np.arange(0.0, duration + 1e-9, 0.01))
    n_win, found, wrong, max_err = 0, 0, 0, 0.0
    for w_i, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
        w = tr[a:b]
        ids = identifier(w)
        if w_i == 0:
            continue  # start-up: no pixel has a period yet for most of the window
        n_win += 1
        seen = set()
        for r in ids:
            assert r.landmark_id not in seen  # one landmark, one identification
            seen.add(r.landmark_id)
            if r.landmark_id not in truth:
                wrong += 1
                continue
            f_true, (u, v), vel = truth[r.landmark_id]
            t_mid = (w_i + 0.5) * 0.01
            m = w[r.member]
            if np.hypot(np.median(m["x"]) - u - vel[0] * t_mid, np.median(m["y"]) - v - vel[1] * t_mid) > 8.0:
                wrong += 1  # right frequency, wrong spot
                continue
            found += 1
            max_err = max(max_err, abs(r.freq_hz - f_true))
    return n_win, found, wrong, max_err


@pytest.mark.parametrize(
    "freqs, jitter_s, vel, offset_rel",
    [
        (PAPER, 30e-6, (0.0, 0.0), 0.0),
        (OTHER, 40e-6, (0.0, 0.0), 0.0),
        ((600.0, 700.0, 800.0), 40e-6, (300.0, -150.0), 0.0),
        (OTHER, 30e-6, (120.0, 60.0), 0.003),  # LEDs 0.3 % off nominal: track the true frequency
    ],
)
def test_identifier_tracks_landmarks(freqs, jitter_s, vel, offset_rel):
    duration = 0.25
    tr, true, pos = _scene(3, freqs, jitter_s, duration, vel, offset_rel)
    ident = LandmarkIdentifier(np.asarray(freqs), np.arange(1, len(freqs) + 1))
    truth = {i + 1: (true[i], pos[i], vel) for i in range(len(freqs))}
    n_win, found, wrong, max_err = _run(ident, tr, duration, truth)
    assert wrong == 0
    assert found >= 0.95 * n_win * len(freqs)
    assert max_err <= 3.21  # the paper's figure, in every window


def test_identifier_drops_mains_hot_pixels_and_unknown_frequencies():
    # no rig LED in view: a mains lamp, hot pixels, noise, and an LED at 275 Hz between the rig's
    # 250 and 300 (and 120 Hz, in the mains band) -> nothing may be identified
    extra = [Led(275.0, 300.0, 300.0), Led(120.0, 500.0, 100.0, sigma_px=4.0)]
    tr, _, _ = _scene(4, (), 30e-6, 0.2, extra=extra)
    ident = LandmarkIdentifier(np.asarray(PAPER), np.arange(1, 8))
    n_win, found, wrong, _ = _run(ident, tr, 0.2, {})
    assert n_win == 19 and wrong == 0
    assert ident.last_fit is not None and ident.last_fit.n_components >= 1  # it did see clusters


def test_identifier_reports_only_landmarks_in_view():
    tr, true, pos = _scene(5, (250.0, 500.0, 800.0), 30e-6, 0.15)
    rig = np.array([200.0, 250.0, 300.0, 500.0, 650.0, 800.0])
    ident = LandmarkIdentifier(rig, np.array([10, 11, 12, 13, 14, 15]))
    truth = {11: (true[0], pos[0], (0, 0)), 13: (true[1], pos[1], (0, 0)), 15: (true[2], pos[2], (0, 0))}
    n_win, found, wrong, max_err = _run(ident, tr, 0.15, truth)
    assert wrong == 0 and found >= 0.95 * 3 * n_win and max_err <= 3.21
    assert ident.tracked_frequency(10) is None
    assert ident.tracked_frequency(11) == pytest.approx(250.0, abs=1.0)


def test_identifier_close_rig_frequencies_one_cluster_one_landmark():
    # rig frequencies 4 Hz apart: one LED at 402 Hz can name at most one of them
    tr, true, pos = _scene(6, (402.0,), 25e-6, 0.1)
    ident = LandmarkIdentifier(np.array([400.0, 404.0]), np.array([1, 2]))
    edges = np.searchsorted(tr["t"], np.arange(0.0, 0.1 + 1e-9, 0.01))
    for a, b in zip(edges[1:-1], edges[2:]):
        assert len(ident(tr[a:b])) <= 1


def test_identifier_empty_window_and_checks():
    ident = LandmarkIdentifier(np.asarray(PAPER), np.arange(1, 8))
    assert ident(np.empty(0, TRANSITION_DTYPE)) == []
    assert ident.last_fit is None
    with pytest.raises(ValueError):
        LandmarkIdentifier([200.0, 250.0], [1])
    with pytest.raises(ValueError):
        LandmarkIdentifier([200.0, 200.0], [1, 2])
    with pytest.raises(ValueError):
        LandmarkIdentifier([90.0], [1], fd_hz=100.0)


def _spot_transitions(rng, f_hz, sigma_hz, center, n, radius=4):
    tr = np.zeros(n, TRANSITION_DTYPE)
    ang, r = rng.uniform(0, 2 * np.pi, n), radius * np.sqrt(rng.uniform(0, 1, n))
    tr["x"] = np.clip(np.rint(center[0] + r * np.cos(ang)), 0, 639)
    tr["y"] = np.clip(np.rint(center[1] + r * np.sin(ang)), 0, 479)
    tr["f"] = rng.normal(f_hz, sigma_hz, n)
    tr["f_half"] = tr["f"]
    tr["periods"] = 4
    tr["t"] = np.sort(rng.uniform(0.0, 0.01, n))
    return tr


def test_close_high_frequencies_merged_by_the_mixture_are_split_in_the_image():
    """760 and 800 Hz LEDs with 18 Hz transition spreads: the mixture sees one cluster (2.2 sigma
    apart, unimodal); the two spots are apart in the image, so the merged component is cut into
    its blobs and each matched on its own: both identified, neither mislabelled."""
    F = (450.0, 600.0, 760.0, 800.0)
    rng = np.random.default_rng(7)
    found = {True: 0, False: 0}
    for trial in range(6):
        tr = np.concatenate([
            _spot_transitions(rng, 450.0, 5.0, (100, 100), 150),
            _spot_transitions(rng, 600.0, 8.0, (300, 120), 150),
            _spot_transitions(rng, 760.0, 18.0, (200, 300), 200),
            _spot_transitions(rng, 800.0, 18.0, (450, 330), 200),
        ])
        tr = tr[np.argsort(tr["t"], kind="stable")]
        for split in (True, False):
            ident = LandmarkIdentifier(F, (1, 2, 3, 4), split_merged=split)
            out = {i.landmark_id: i for i in ident(tr)}
            assert set(out) <= {1, 2, 3, 4}
            for lid, (cx, cy) in ((3, (200, 300)), (4, (450, 330))):
                if lid in out:  # never the other spot's pixels
                    xs, ys = tr["x"][out[lid].index].astype(float), tr["y"][out[lid].index].astype(float)
                    assert abs(xs.mean() - cx) < 2 and abs(ys.mean() - cy) < 2
                    assert abs(out[lid].window_freq_hz - F[lid - 1]) < 5.0
            found[split] += (3 in out) + (4 in out)
    assert found[True] == 12, found  # both, in every window
    assert found[False] < found[True], found  # the mixture alone merges them
