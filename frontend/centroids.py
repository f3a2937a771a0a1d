"""Landmark centre from a cluster's transition pixels: largest blob, image moments (paper §III-B).

The paper masks the largest blob of a cluster's transition events (binary image ``M_j``) and takes
its image moments for the centre ``c_j = [u, v]``. Here:

- the image is built over the points' bounding box only (labelling costs in proportion to the
  image, and a spot's box is a few hundred pixels against a frame's 300 k); when the box is large
  (outliers far apart) a coarse pass on 8x8-pixel cells first keeps the cell blob holding most
  transitions;
- dilation and labelling are one compiled (numba) pass, an 8-connected flood fill numbering the
  blobs in OpenCV's order, so the blob chosen, ties included, is the one OpenCV's
  ``dilate`` + ``connectedComponents`` gave (tested), without OpenCV's per-call overhead
  (``bench/clustering.py`` prints the time per landmark);
- the binary image is dilated by ``dilate_px`` (3x3 for 1) before the 8-connected components, so a
  sparse spot whose lit pixels are one pixel apart is still one blob; the blob's pixels are the
  original ones (the dilation only decides connectivity);
- "largest" is the blob holding the most transitions (a dense spot beats a spread of noise pixels);
- the centre is the transition-count-weighted first moment of the blob's pixels (``m10 / m00``
  of the count image; ``weighted=False`` gives the binary mask's moments, the paper's ``M_j``).
  On the LED -> events -> transitions chain both are unbiased, under 0.2 px rms; on
  spots whose transition counts follow the intensity the weighted one converges to the true
  centre while the binary one only knows the support, and a stray pixel touching the blob shifts
  the binary centre by its offset / n_pixels, the weighted one by far less
  (tests/frontend/test_centroids.py). So the weighted moments are the default.

Coordinates are raw sensor pixels, pixel centres at integer coordinates.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_COARSE_CELL = 8  # px
_MAX_BOX = 128  # px: above this box side, a coarse pass first


def largest_blob(x: np.ndarray, y: np.ndarray, *, dilate_px: int = 1) -> np.ndarray:
    """(N,) bool: which of the points ``(x, y)`` (pixel columns/rows, (N,) each, repeats allowed)
    belong to the blob holding the most of them (8-connectivity after a ``dilate_px`` dilation)."""
    xi = np.ascontiguousarray(x, dtype=np.int64)
    yi = np.ascontiguousarray(y, dtype=np.int64)
    if xi.size == 0:
        return np.ones(0, dtype=bool)
    return _largest_blob(xi, yi, int(dilate_px))


@njit(cache=True)
def _largest_blob(xi, yi, dilate_px):  # pragma: no cover (compiled)
    """:func:`largest_blob` on int64 ``xi, yi`` (N >= 1): the coarse pass on cells if the box is large."""
    if max(xi.max() - xi.min(), yi.max() - yi.min()) >= _MAX_BOX:
        keep = _blob_mask(xi // _COARSE_CELL, yi // _COARSE_CELL, 1)
        idx = np.flatnonzero(keep)
        sub = _blob_mask(xi[idx], yi[idx], dilate_px)
        for i in range(idx.size):
            if not sub[i]:
                keep[idx[i]] = False
        return keep
    return _blob_mask(xi, yi, dilate_px)


@njit(cache=True)
def _blob_mask(xi, yi, dilate_px):  # pragma: no cover (compiled)
    """Blob holding the most points, on the points' bounding box (plus a margin).

    The count image is dilated by a (2 d + 1)^2 square and labelled by an 8-connected flood fill
    started at each unlabelled pixel in OpenCV's order, so labels come in the order
    ``cv2.connectedComponents`` gives them, and a tie in support goes to the first (lowest)
    label as ``np.argmax`` gave it on OpenCV's labels (tests compare with OpenCV).
    """
    n = xi.size
    pad = 1 + dilate_px
    x0, y0 = xi.min() - pad, yi.min() - pad
    w = xi.max() - x0 + 1 + pad
    h = yi.max() - y0 + 1 + pad
    flat = (yi - y0) * w + (xi - x0)
    cnt = np.zeros(w * h, dtype=np.int64)
    for i in range(n):
        cnt[flat[i]] += 1
    img = np.zeros(w * h, dtype=np.uint8)
    for q in range(w * h):
        if cnt[q] > 0:
            qy, qx = q // w, q % w
            for dy in range(-dilate_px, dilate_px + 1):
                row = (qy + dy) * w + qx
                for dx in range(-dilate_px, dilate_px + 1):
                    img[row + dx] = 1
    lab = np.zeros(w * h, dtype=np.int64)
    stack = np.empty(w * h, dtype=np.int64)
    n_lab = 0
    best, best_support = 0, -1
    # OpenCV's (block-based) labelling numbers the components in the raster order of the first
    # 2x2 pixel block they touch (a block is one component in 8-connectivity): the flood fills
    # start from the blocks in that order
    for by in range(0, h, 2):
        for bx in range(0, w, 2):
            for q0 in (by * w + bx, by * w + bx + 1, (by + 1) * w + bx, (by + 1) * w + bx + 1):
                if q0 >= w * h or img[q0] == 0 or lab[q0] != 0:
                    continue  # (past the right edge: the empty margin column 0 of the next row)
                n_lab += 1
                lab[q0] = n_lab
                stack[0] = q0
                top = 1
                support = 0
                while top > 0:
                    top -= 1
                    q = stack[top]
                    support += cnt[q]
                    qy, qx = q // w, q % w
                    for dy in range(-1, 2):  # the margin keeps every neighbour inside the image
                        for dx in range(-1, 2):
                            r = (qy + dy) * w + qx + dx
                            if img[r] != 0 and lab[r] == 0:
                                lab[r] = n_lab
                                stack[top] = r
                                top += 1
                if support > best_support:
                    best, best_support = n_lab, support
    keep = np.ones(n, dtype=np.bool_)
    if n_lab <= 1:
        return keep
    for i in range(n):
        keep[i] = lab[flat[i]] == best
    return keep


def blob_centroid(
    x: np.ndarray,
    y: np.ndarray,
    width: int,
    height: int,
    *,
    weighted: bool = True,
    dilate_px: int = 1,
    find_blob: bool = True,
) -> tuple[float, float, int] | None:
    """Centre ``(u, v, n_pixels)`` of the largest blob of the transition pixels ``(x, y)``.

    ``x, y``: (N,) pixel columns and rows of one cluster's transitions (repeats count as weight);
    ``width, height``: sensor size (px), for validation; ``weighted``: transition-count-weighted
    moments (default) or binary-mask moments; ``dilate_px``: dilation deciding connectivity;
    ``find_blob=False``: the points already are one blob (e.g. the members of a
    :class:`~nvbm.frontend.identify.LandmarkIdentifier` with ``spatial_refine``, cut to their
    :func:`largest_blob` with the same ``dilate_px``, for which a second pass keeps every point),
    so only the moments are taken. Returns
    raw-pixel coordinates (pixel centres at integers) and the blob's number of distinct pixels, or
    ``None`` when there are no points. The inputs are not modified.
    """
    xi = np.asarray(x)
    yi = np.asarray(y)
    if xi.shape != yi.shape or xi.ndim != 1:
        raise ValueError(f"blob_centroid: x and y must be 1-D of one length, got {xi.shape} and {yi.shape}")
    if xi.size == 0:
        return None
    u, v, n_pix = _centroid(
        np.ascontiguousarray(xi, dtype=np.int64), np.ascontiguousarray(yi, dtype=np.int64), int(width),
        int(height), bool(weighted), int(dilate_px), bool(find_blob),
    )
    if n_pix < 0:
        raise ValueError(f"blob_centroid: pixels outside the {width}x{height} sensor")
    return u, v, n_pix


@njit(cache=True)
def _centroid(xi, yi, width, height, weighted, dilate_px, find_blob):  # pragma: no cover (compiled)
    """:func:`blob_centroid` on int64 ``xi, yi`` (N >= 1); ``n_pixels = -1`` for a pixel off the sensor."""
    if xi.min() < 0 or yi.min() < 0 or xi.max() >= width or yi.max() >= height:
        return np.nan, np.nan, -1
    if find_blob:
        m = _largest_blob(xi, yi, dilate_px)
        xi, yi = xi[m], yi[m]
    key = np.sort(yi * width + xi)
    n = key.size
    n_pix = 1
    for i in range(1, n):
        n_pix += key[i] != key[i - 1]
    # integer sums: exact, so the same whatever the summation order
    if weighted:  # m10/m00, m01/m00 of the count image
        return float(xi.sum()) / n, float(yi.sum()) / n, n_pix
    su, sv = key[0] % width, key[0] // width  # of the binary mask: each distinct pixel once
    for i in range(1, n):
        if key[i] != key[i - 1]:
            su += key[i] % width
            sv += key[i] // width
    return float(su) / n_pix, float(sv) / n_pix, n_pix
