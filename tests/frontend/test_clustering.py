"""The mixture fit (frontend/clustering.py; paper §III-B, Alg. 1): the fast GMM + BIC against scikit-learn's."""

from __future__ import annotations

import numpy as np
import pytest

from nvbm.frontend.clustering import MIXTURE_FITS, GmmFit, fit_gmm_bic, fit_gmm_bic_sklearn
from frontend_synth import transition_like_freqs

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


def test_the_fits_by_name_are_the_two_fits():
    """MIXTURE_FITS, what ``FrontEndConfig.clustering`` names: "fast" is fit_gmm_bic (warm start
    used), "sklearn" the reference (warm start ignored)."""
    rng = np.random.default_rng(5)
    f = transition_like_freqs(rng, (250.0, 400.0, 600.0), (90, 70, 120), jitter_s=25e-6, periods=(3, 4))
    assert sorted(MIXTURE_FITS) == ["fast", "sklearn"]
    init = np.array([251.0, 399.0, 601.0])
    fast, ref = MIXTURE_FITS["fast"](f, 10, init), MIXTURE_FITS["sklearn"](f, 10, init)
    want_fast, want_ref = fit_gmm_bic(f, init=init), fit_gmm_bic_sklearn(f)
    for got, want in ((fast, want_fast), (ref, want_ref)):
        assert got.n_components == want.n_components == 3
        np.testing.assert_array_equal(got.means, want.means)
        np.testing.assert_array_equal(got.labels, want.labels)
