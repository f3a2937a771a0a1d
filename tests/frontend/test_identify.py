"""Landmark identification and frequency tracks (frontend/identify.py, paper §III-B): synthetic
scenes through the transition detector and the identifier, checked window by window."""

from __future__ import annotations

import numpy as np
import pytest

from nvbm.frontend.identify import LandmarkIdentifier
from nvbm.frontend.transitions import TRANSITION_DTYPE, TransitionDetector
from frontend_synth import Led, SensorModel, scene_events

PAPER = (200.0, 250.0, 300.0, 350.0, 400.0, 500.0, 600.0)
OTHER = (220.0, 310.0, 450.0, 530.0, 640.0, 720.0, 800.0)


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


def _run(identifier, tr, duration, truth, skip=1, named=None):
    """Per 10 ms window: identifications checked against ``truth`` {landmark id: (f_true, (u, v), vel)},
    the first ``skip`` windows not counted (start-up: no pixel has a period yet for most of the
    first); ``named``: a list to append each counted window's (id, freq_hz) pairs to."""
    edges = np.searchsorted(tr["t"], np.arange(0.0, duration + 1e-9, 0.01))
    n_win, found, wrong, max_err = 0, 0, 0, 0.0
    for w_i, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
        w = tr[a:b]
        ids = identifier(w)
        if w_i < skip:
            continue
        n_win += 1
        if named is not None:
            named.append([(r.landmark_id, r.freq_hz) for r in ids])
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


@pytest.mark.parametrize("f_led, named", [(401.0, 1), (403.0, 2)])
def test_identifier_close_rig_frequencies_one_cluster_one_landmark(f_led, named):
    """Rig frequencies 400 and 404 Hz, 4 Hz apart: one LED 1 Hz from one of them names that one in
    every window, at its spot, and never the other."""
    tr, true, pos = _scene(6, (f_led,), 25e-6, 0.1)
    ident = LandmarkIdentifier(np.array([400.0, 404.0]), np.array([1, 2]))
    edges = np.searchsorted(tr["t"], np.arange(0.0, 0.1 + 1e-9, 0.01))
    n_win = 0
    for a, b in zip(edges[1:-1], edges[2:]):
        w = tr[a:b]
        ids = ident(w)
        assert [i.landmark_id for i in ids] == [named]
        m = w[ids[0].member]
        assert np.hypot(np.median(m["x"]) - pos[0][0], np.median(m["y"]) - pos[0][1]) < 8.0  # the LED's spot
        assert abs(ids[0].freq_hz - f_led) < 0.5
        n_win += 1
    assert n_win == 9


def test_identifier_led_between_two_rig_frequencies_names_at_most_one():
    """An LED at 402 Hz, midway between the rig's 400 and 404 Hz: the window estimate falls on
    either side, so it names one or the other (or, when the estimate and the cluster fall on
    different sides, neither), never both; what it names is its own spot."""
    tr, true, pos = _scene(6, (402.0,), 25e-6, 0.1)
    ident = LandmarkIdentifier(np.array([400.0, 404.0]), np.array([1, 2]))
    edges = np.searchsorted(tr["t"], np.arange(0.0, 0.1 + 1e-9, 0.01))
    named = []
    for a, b in zip(edges[1:-1], edges[2:]):
        w = tr[a:b]
        ids = ident(w)
        assert len(ids) <= 1
        for r in ids:
            m = w[r.member]
            assert np.hypot(np.median(m["x"]) - pos[0][0], np.median(m["y"]) - pos[0][1]) < 8.0
            assert abs(r.window_freq_hz - 402.0) < 2.0
            named.append(r.landmark_id)
    assert len(named) >= 5 and set(named) <= {1, 2}  # the check ran on most of the 9 windows


def test_identifier_with_the_sklearn_reference_fit():
    """``clustering="sklearn"`` (scikit-learn's GaussianMixture over J = 1..10, least BIC) identifies
    the landmarks: on two seeded 7-LED scenes (the paper's table, and 220-800 Hz), every landmark in
    every window after the start-up (20 ms: a 200 Hz LED needs three whole periods), none wrongly,
    each at its spot (8 px) and within 1.5 Hz of its true frequency; and the same landmarks as the
    fast fit, window by window."""
    duration = 0.1
    for freqs, seed in ((PAPER, 3), (OTHER, 8)):
        tr, true, pos = _scene(seed, freqs, 30e-6, duration)
        truth = {i + 1: (true[i], pos[i], (0.0, 0.0)) for i in range(len(freqs))}
        named = {}
        for clustering in ("sklearn", "fast"):
            ident = LandmarkIdentifier(np.asarray(freqs), np.arange(1, len(freqs) + 1), clustering=clustering)
            named[clustering] = []
            n_win, found, wrong, max_err = _run(ident, tr, duration, truth, skip=2, named=named[clustering])
            assert (n_win, wrong) == (8, 0), clustering
            assert found == n_win * len(freqs), (clustering, freqs, found)
            assert max_err <= 1.5, (clustering, freqs, max_err)
        for ref, fast in zip(named["sklearn"], named["fast"]):
            assert [i for i, _f in ref] == [i for i, _f in fast]
            np.testing.assert_allclose([f for _i, f in ref], [f for _i, f in fast], atol=0.2)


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
    with pytest.raises(ValueError, match="clustering must be one of 'fast', 'sklearn', got 'gmm'"):
        LandmarkIdentifier([200.0], [1], clustering="gmm")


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
