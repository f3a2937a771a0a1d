"""Landmark centre from a cluster's transition pixels: largest blob, image moments (paper §III-B).

The paper masks the largest blob of a cluster's transition events (binary image ``M_j``) and takes
its image moments for the centre ``c_j = [u, v]``. Here:

- the image is built over the points' bounding box only (a full 640x480 frame costs ~0.8 ms in
  ``cv2.connectedComponentsWithStats``, a 40x40 box ~13 us); when the box is large (outliers far
  apart) a coarse pass on 8x8-pixel cells first keeps the cell blob holding most transitions;
- the binary image is dilated by ``dilate_px`` (3x3 for 1) before the 8-connected components, so a
  sparse spot whose lit pixels are one pixel apart is still one blob; the blob's pixels are the
  original ones (the dilation only decides connectivity);
- "largest" is the blob holding the most transitions (a dense spot beats a spread of noise pixels);
- the centre is the transition-count-weighted first moment of the blob's pixels (``m10 / m00``
  of the count image; ``weighted=False`` gives the binary mask's moments, the paper's ``M_j``).
  Measured (tests/frontend/test_centroids.py): on the LED -> events -> transitions chain (spots
  of sigma 1.5-4 px, one 10 ms window) both are unbiased, ~0.1 px rms (binary 0.08-0.13, weighted
  0.12-0.15 px); on spots whose transition counts follow the intensity the weighted one converges
  to the true centre and the binary one only knows the support (~0.3 px off); a stray pixel
  touching the blob shifts the binary centre by its offset / n_pixels and the weighted one by
  ~10x less. So the weighted moments are the default.

Coordinates are raw sensor pixels, pixel centres at integer coordinates.
"""

from __future__ import annotations

import cv2
import numpy as np

_COARSE_CELL = 8  # px
_MAX_BOX = 128  # px: above this box side, a coarse pass first
_KERNELS: dict[int, np.ndarray] = {}  # dilation kernels by dilate_px


def largest_blob(x: np.ndarray, y: np.ndarray, *, dilate_px: int = 1) -> np.ndarray:
    """(N,) bool: which of the points ``(x, y)`` (pixel columns/rows, (N,) each, repeats allowed)
    belong to the blob holding the most of them (8-connectivity after a ``dilate_px`` dilation)."""
    xi = np.asarray(x, dtype=np.int64)
    yi = np.asarray(y, dtype=np.int64)
    keep = np.ones(xi.size, dtype=bool)
    if xi.size == 0:
        return keep
    if max(int(xi.max() - xi.min()), int(yi.max() - yi.min())) >= _MAX_BOX:
        keep = _blob_mask(xi // _COARSE_CELL, yi // _COARSE_CELL, 1)
        xi_k, yi_k = xi[keep], yi[keep]
        sub = _blob_mask(xi_k, yi_k, dilate_px)
        keep[np.flatnonzero(keep)[~sub]] = False
        return keep
    return _blob_mask(xi, yi, dilate_px)


def _blob_mask(xi: np.ndarray, yi: np.ndarray, dilate_px: int) -> np.ndarray:
    pad = 1 + dilate_px
    x0, y0 = int(xi.min()) - pad, int(yi.min()) - pad
    w = int(xi.max()) - x0 + 1 + pad
    h = int(yi.max()) - y0 + 1 + pad
    flat = (yi - y0) * w + (xi - x0)
    cnt = np.bincount(flat, minlength=w * h)
    img = (cnt > 0).astype(np.uint8).reshape(h, w)
    if dilate_px > 0:
        kern = _KERNELS.get(dilate_px)
        if kern is None:
            kern = _KERNELS[dilate_px] = np.ones((2 * dilate_px + 1, 2 * dilate_px + 1), np.uint8)
        img = cv2.dilate(img, kern)
    n_lab, lab = cv2.connectedComponents(img, connectivity=8, ltype=cv2.CV_32S)
    if n_lab <= 2:
        return np.ones(xi.size, dtype=bool)
    lab = lab.ravel()
    support = np.bincount(lab, weights=cnt, minlength=n_lab)
    support[0] = -1.0
    best = int(np.argmax(support))
    return lab[flat] == best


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
    :class:`~frontend.clustering.LandmarkIdentifier` with ``spatial_refine``, cut to their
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
    if int(xi.min()) < 0 or int(yi.min()) < 0 or int(xi.max()) >= width or int(yi.max()) >= height:
        raise ValueError(f"blob_centroid: pixels outside the {width}x{height} sensor")
    if find_blob:
        m = largest_blob(xi, yi, dilate_px=dilate_px)
        xi, yi = xi[m], yi[m]
    bx = xi.astype(np.int64)
    by = yi.astype(np.int64)
    key = np.unique(by * width + bx)
    if weighted:
        u, v = float(bx.mean()), float(by.mean())  # m10/m00, m01/m00 of the count image
    else:
        u, v = float((key % width).mean()), float((key // width).mean())  # of the binary mask
    return u, v, int(key.size)
