"""Blob centroids (paper §III-B): largest blob of a cluster's transition pixels, image moments."""

from __future__ import annotations

import numpy as np
import pytest

from nvbm.frontend.centroids import blob_centroid, largest_blob
from nvbm.frontend.transitions import TransitionDetector
from frontend_synth import Led, led_events


def _gaussian_spot(rng, u, v, sigma, n):
    """Transition pixels drawn with probability ~ a Gaussian spot's intensity (rounded to pixels)."""
    x = np.rint(rng.normal(u, sigma, n)).astype(np.int64)
    y = np.rint(rng.normal(v, sigma, n)).astype(np.int64)
    return x, y


def test_gaussian_spot_centre_within_0p2_px_with_outliers():
    rng = np.random.default_rng(0)
    for _ in range(30):
        u, v = rng.uniform(20, 620), rng.uniform(20, 460)
        sigma = rng.uniform(1.5, 4.0)
        x, y = _gaussian_spot(rng, u, v, sigma, 5000)  # the mean of 5000 samples: +-0.06 px
        # outlier pixels anywhere else on the sensor (hot pixels, noise), away from the spot
        ox, oy = rng.integers(0, 640, 25), rng.integers(0, 480, 25)
        far = np.hypot(ox - u, oy - v) > 6 * sigma
        x = np.concatenate([x, ox[far]])
        y = np.concatenate([y, oy[far]])
        c = blob_centroid(x, y, 640, 480)
        assert c is not None
        assert np.hypot(c[0] - u, c[1] - v) < 0.2


def test_weighted_moments_resist_stray_pixels_touching_the_blob():
    rng = np.random.default_rng(3)
    x, y = _gaussian_spot(rng, 200.0, 100.0, 2.0, 3000)
    # a stray noise pixel 1 px outside the spot's support, connected through the dilation
    sx, sy = int(x.max()) + 1, 100
    x1, y1 = np.append(x, sx), np.append(y, sy)
    cw0, cw1 = blob_centroid(x, y, 640, 480), blob_centroid(x1, y1, 640, 480)
    cb0, cb1 = blob_centroid(x, y, 640, 480, weighted=False), blob_centroid(x1, y1, 640, 480, weighted=False)
    assert abs(cw1[0] - cw0[0]) < 0.01
    assert abs(cb1[0] - cb0[0]) > 5 * abs(cw1[0] - cw0[0])  # binary moments weigh it like the core


@pytest.mark.parametrize("weighted", [True, False])
def test_led_spot_from_transitions(weighted):
    # the real chain: square-wave LED -> events (bursts, rim pixels missing edges) -> transitions
    rng = np.random.default_rng(1)
    errs = []
    for _ in range(20):
        u, v = rng.uniform(30, 610), rng.uniform(30, 450)
        f = float(rng.choice([200.0, 400.0, 600.0, 800.0]))
        led = Led(f, u, v, sigma_px=rng.uniform(1.5, 4.0), phase_s=rng.uniform(0, 0.005))
        ev = led_events(rng, led, 0.0, 0.03)
        tr = TransitionDetector(640, 480)(ev)
        w = tr[tr["t"] >= 0.02]  # one 10 ms window
        c = blob_centroid(w["x"], w["y"], 640, 480, weighted=weighted)
        errs.append(np.hypot(c[0] - u, c[1] - v))
    assert np.sqrt(np.mean(np.square(errs))) < 0.2 and max(errs) < 0.4


def test_sparse_spot_is_one_blob_and_largest_wins():
    # a spot whose lit pixels are a checkerboard (no two 8-adjacent... one-pixel gaps)
    xs, ys = np.meshgrid(np.arange(100, 111, 2), np.arange(200, 211, 2))
    x, y = xs.ravel(), ys.ravel()
    m = largest_blob(x, y, dilate_px=1)
    assert m.all()
    assert largest_blob(x, y, dilate_px=0).sum() == 1  # without the dilation: all isolated
    # a second, smaller blob elsewhere is not the landmark
    x2 = np.concatenate([x, [300, 301, 300, 301]])
    y2 = np.concatenate([y, [50, 50, 51, 51]])
    u, v, n = blob_centroid(x2, y2, 640, 480)
    assert (u, v) == pytest.approx((105.0, 205.0)) and n == x.size
    # "largest" counts transitions: a few hot pixels firing a lot beat a big faint area
    hx = np.repeat([400, 401], 200)
    hy = np.repeat([400, 400], 200)
    u, v, n = blob_centroid(np.concatenate([x, hx]), np.concatenate([y, hy]), 640, 480)
    assert (u, v, n) == pytest.approx((400.5, 400.0, 2))


def test_far_apart_points_use_the_coarse_pass():
    rng = np.random.default_rng(2)
    x, y = _gaussian_spot(rng, 50.3, 40.7, 2.0, 800)
    x = np.concatenate([x, [630, 5, 600]])
    y = np.concatenate([y, [470, 470, 10]])
    u, v, _ = blob_centroid(x, y, 640, 480)
    assert np.hypot(u - 50.3, v - 40.7) < 0.2


def test_empty_and_checks():
    assert blob_centroid(np.empty(0, np.uint16), np.empty(0, np.uint16), 640, 480) is None
    u, v, n = blob_centroid(np.array([7]), np.array([9]), 640, 480)
    assert (u, v, n) == (7.0, 9.0, 1)
    with pytest.raises(ValueError):
        blob_centroid(np.array([640]), np.array([0]), 640, 480)
    with pytest.raises(ValueError):
        blob_centroid(np.array([1, 2]), np.array([1]), 640, 480)


def test_largest_blob_matches_opencv_labelling_ties_included():
    """The compiled labelling picks the blob OpenCV's connectedComponents + argmax picked, ties too."""
    cv2 = pytest.importorskip("cv2")

    def reference(x, y, d):
        pad = 1 + d
        x0, y0 = int(x.min()) - pad, int(y.min()) - pad
        w, h = int(x.max()) - x0 + 1 + pad, int(y.max()) - y0 + 1 + pad
        flat = (y - y0) * w + (x - x0)
        cnt = np.bincount(flat, minlength=w * h)
        img = cv2.dilate((cnt > 0).astype(np.uint8).reshape(h, w), np.ones((2 * d + 1, 2 * d + 1), np.uint8))
        n_lab, lab = cv2.connectedComponents(img, connectivity=8, ltype=cv2.CV_32S)
        if n_lab <= 2:
            return np.ones(x.size, dtype=bool)
        support = np.bincount(lab.ravel(), weights=cnt, minlength=n_lab)
        support[0] = -1.0
        return lab.ravel()[flat] == int(np.argmax(support))

    rng = np.random.default_rng(5)
    ties = 0
    for _ in range(400):
        n = int(rng.integers(1, 60))
        x = rng.integers(0, 40, n).astype(np.int64) + 100
        y = rng.integers(0, 40, n).astype(np.int64) + 100
        d = int(rng.integers(0, 3))
        ref = reference(x, y, d)
        ties += int(ref.sum() < n)
        assert np.array_equal(largest_blob(x, y, dilate_px=d), ref)
    assert ties > 50  # the draw does exercise several blobs (and equal supports)
