"""Region-of-interest gating: the front end's cost follows the landmarks, not the scene.

A moving camera over texture (terrain, the rover's body, shadows) fires tens of Mev/s that are not
LED events; the transition detector's per-event pass over them is what made the front end's cost
grow with the scene. Once landmarks are tracked, their positions in the coming window are known to
a few pixels: :class:`RoiGate` keeps a pixel mask of small boxes around them and drops every event
outside it in one compiled (numba) pass before the transition detector (:func:`_gate`, O(1) per
event: one mask lookup). The policy (which boxes, which windows are full-frame) lives in
:class:`~nvbm.frontend.pipeline.FrontEnd`; see its ``_roi_plan``.

The boxes of a window ``[t0, t1)``:

- every LTKF track: the box spanning its last corrected state (``x_anchor``, at or before ``t0``),
  its current prediction (the gyro-integrated mean at the filter's time, inside the window) and that
  motion extrapolated to ``t1``, grown by ``r = roi_sigmas * sigma + blob + roi_margin_px``
  (``sigma``: the track's predicted std, ``blob``: the landmark's transition blob half-extent, as
  last measured), ``r`` bounded to ``[roi_min_px, roi_max_px]``;
- every landmark identified in the last ``max_unseen_s`` without a track yet (entering, not yet
  confirmed): a box of ``roi_entry_px`` around its last centroid;
- with the back end's pose (fresh :class:`~nvbm.messages.feedback.BackendFeedback`, extrapolated
  with its velocity to ``t1``), every landmark of the rig's map that is neither tracked nor seen and
  projects inside the image or within ``roi_entry_px`` of its border: a box of ``roi_entry_px``
  around its projection, clipped to the sensor. This is where a landmark entering the view (or
  coming back from an occlusion) is found: its events are kept from its first pixel on, and it is
  identified as fast as without gating.

Full-frame windows (every event kept): every window while nothing is tracked, and while there is
no fresh pose and fewer landmarks are tracked than a pose needs (the back end's PnP: four, or every
landmark of a smaller map) -- then nothing predicts where the others are, and gating would keep the
pose from ever coming (the 4-LED ``tiny`` scene with three tracked: its fourth was found only in
the periodic passes and the back end never got four in one window); one window in
``full_frame_every`` (the periodic pass, bounded rate; one in ``full_frame_every_pose`` with a
fresh pose: its boxes already wait wherever a landmark of the map is or enters, and one not found
there asks for a pass itself, below); and the window after a gated window in which
a landmark predicted in view (a track well inside the image, a pose projection, or a landmark
identified lately, not yet tracked, last seen inside the image) was not found (a re-acquisition
pass, once per loss: a landmark still missing after one full-frame pass waits for the periodic
passes and its box). A sparse scene is not gated: while the boxes hold more than ``roi_max_share`` of the last
full-frame window's events (counted in every full-frame window), every window is full-frame, as
the ungated front end -- the gate would drop little and its full-frame passes' pre-roll would cost
more than it saves; a denser scene is gated again from the next full-frame window on (at most
``full_frame_every`` windows later). A full-frame window does not hold an entering landmark (below), so one that
any full-frame pass identifies is emitted: no map size or layout keeps a landmark unconfirmed
longer than the ungated front end would (tests/frontend/test_roi_small_maps.py). A pixel outside the mask has no history in the detector, and the
detector needs about five periods of a pixel's events (its chain of valid periods) before it emits
transitions measured over >= 3 periods: a full-frame window therefore first replays the dropped
events of the preceding ``roi_preroll_s`` (:func:`~nvbm.frontend.transitions.catch_up`, default
30 ms: the detector's chain of ``periods_max`` periods and the one before it at 200 Hz), so that it
finds what an ungated front end finds in that window. Its cost is the full frame's plus the
pre-roll's events through the detector, once in ``full_frame_every`` windows: that, not the boxes,
sets the gated front end's cost per scene event.

A landmark without a track identified in a gated window (in its entry box) has its NVBMs held until
it has been identified in ``roi_entry_windows`` processed windows in a row (with the confirmation,
``confirm_freq_std_hz``; off with it): the box removes the clutter that keeps an ungated fit from
seeing an entering landmark in its first windows, when its frequency is still biased (the
pipeline's "Confirmation").

How long finding a landmark takes, then: with the pose, an entering landmark is in a box from its
first event, identified when the ungated front end would identify it (or earlier) and emitted after
``roi_entry_windows`` windows; without it (no back end, gyro-only) and for a landmark lost away from
its prediction, at most ``full_frame_every`` windows until the next full-frame pass, which
identifies it (with its pre-roll) as the ungated front end would, then ``roi_entry_windows``: the
bound is ``full_frame_every + roi_entry_windows`` windows plus the ungated front end's own delay.
``bench/frontend.py`` measures it (entry latency), tests/frontend/test_roi.py bounds it.

Shedding (:meth:`~nvbm.frontend.pipeline.FrontEnd.set_shed_level`): level 1 drops the periodic
full-frame windows, level 2 also every other window (its box events still go through the detector,
so the pixels keep their history; with no boxes the next full-frame window replays them).
"""

from __future__ import annotations

import numpy as np
from numba import njit


class RoiGate:
    """A pixel mask over a ``width`` x ``height`` sensor made of boxes, and the per-event filter.

    :meth:`set_boxes` replaces the boxes (``(K, 4)`` int ``x0, y0, x1, y1``, inclusive, clipped to
    the sensor); :meth:`filter` keeps the events inside them.
    """

    def __init__(self, width: int, height: int):
        self.width = int(width)
        self.height = int(height)
        self._mask = np.zeros(self.width * self.height, dtype=np.uint8)
        self._boxes = np.empty((0, 4), dtype=np.int64)

    @property
    def boxes(self) -> np.ndarray:
        """The current boxes, ``(K, 4)`` int64 ``x0, y0, x1, y1`` (inclusive pixels)."""
        return self._boxes

    def set_boxes(self, boxes: np.ndarray) -> None:
        """Replace the boxes: ``(K, 4)`` float ``x0, y0, x1, y1`` (px, inclusive; rounded outwards,
        clipped to the sensor; a box wholly off the sensor or not finite is dropped)."""
        b = np.ascontiguousarray(boxes, dtype=np.float64).reshape(-1, 4)
        _paint(self._mask, self.width, self._boxes, np.uint8(0))
        self._boxes = _clip_paint(self._mask, self.width, self.height, b)

    def area_px(self) -> int:
        """Pixels inside the mask."""
        return int(self._mask.sum())

    def count(self, x: np.ndarray, y: np.ndarray) -> int:
        """How many of the events at pixels ``x, y`` ((n,) uint16 each) are inside the mask (events off
        the sensor are not)."""
        return int(_count(x, y, self._mask, self.width, self.height))

    def filter(self, t: np.ndarray, x: np.ndarray, y: np.ndarray, p: np.ndarray, t_prev: float = -np.inf):
        """The events (``t`` contiguous float64, ``x, y`` uint16, ``p`` uint8, (n,) each, time-ordered)
        inside the mask, as ``(t, x, y, p, ok)`` contiguous arrays; ``ok``: the batch was time-ordered
        from ``t_prev`` on. Events off the sensor are kept, so that the detector behind says what is
        wrong with them."""
        n = t.shape[0]
        to, xo, yo, po = np.empty(n), np.empty(n, np.uint16), np.empty(n, np.uint16), np.empty(n, np.uint8)
        m, ok = _gate(t, x, y, p, self._mask, self.width, self.height, float(t_prev), to, xo, yo, po)
        return to[:m], xo[:m], yo[:m], po[:m], bool(ok)


@njit(cache=True)
def _clip_paint(mask, width, height, b):  # pragma: no cover (compiled)
    """(K', 4) int64 boxes: the finite (K, 4) float boxes ``b`` rounded outwards and clipped to the
    sensor (those wholly off it dropped), painted into ``mask``."""
    out = np.empty((b.shape[0], 4), dtype=np.int64)
    m = 0
    for k in range(b.shape[0]):
        x0, y0, x1, y1 = b[k, 0], b[k, 1], b[k, 2], b[k, 3]
        if not (np.isfinite(x0) and np.isfinite(y0) and np.isfinite(x1) and np.isfinite(y1)):
            continue
        if x1 < -0.5 or y1 < -0.5 or x0 > width - 0.5 or y0 > height - 0.5 or x1 < x0 or y1 < y0:
            continue
        out[m, 0] = max(int(np.floor(x0)), 0)
        out[m, 1] = max(int(np.floor(y0)), 0)
        out[m, 2] = min(int(np.ceil(x1)), width - 1)
        out[m, 3] = min(int(np.ceil(y1)), height - 1)
        m += 1
    out = out[:m]
    _paint(mask, width, out, np.uint8(1))
    return out


@njit(cache=True)
def _paint(mask, width, boxes, value):  # pragma: no cover (compiled)
    """Set the mask's pixels inside each of the (K, 4) inclusive boxes to ``value``."""
    for k in range(boxes.shape[0]):
        x0, y0, x1, y1 = boxes[k, 0], boxes[k, 1], boxes[k, 2], boxes[k, 3]
        for yy in range(y0, y1 + 1):
            base = yy * width
            for xx in range(x0, x1 + 1):
                mask[base + xx] = value


@njit(cache=True)
def _count(x, y, mask, width, height):  # pragma: no cover (compiled)
    """The number of the (n,) pixels ``x, y`` on the sensor whose ``mask`` (flat) is set."""
    m = 0
    for i in range(x.size):
        xi = np.int64(x[i])
        yi = np.int64(y[i])
        if xi < width and yi < height and mask[yi * width + xi] != 0:
            m += 1
    return m


@njit(cache=True)
def _gate(t, x, y, p, mask, width, height, t_prev, to, xo, yo, po):  # pragma: no cover (compiled)
    """The (n,) events whose pixel is in ``mask`` (flat, ``y * width + x``) or off the sensor, copied
    to ``to, xo, yo, po``; their number, and whether ``t`` is non-decreasing from ``t_prev``."""
    m = 0
    ok = t.size == 0 or t[0] >= t_prev
    for i in range(t.size):
        if i > 0 and not t[i] >= t[i - 1]:
            ok = False
        xi = np.int64(x[i])
        yi = np.int64(y[i])
        if xi >= width or yi >= height or mask[yi * width + xi] != 0:
            to[m] = t[i]
            xo[m] = x[i]
            yo[m] = y[i]
            po[m] = p[i]
            m += 1
    return m, ok


@njit(cache=True)
def blob_moments(idx, x, y):  # pragma: no cover (compiled)
    """Mean ``(u, v)`` (px) of the (n >= 1,) points ``idx`` of int64 ``x, y`` (N,) (exact integer
    sums, as :func:`~nvbm.frontend.centroids.blob_centroid`'s moments) and their half-extent, the
    largest ``|x - u|`` or ``|y - v|`` (px): the blob size the gate's boxes are grown by."""
    sx = np.int64(0)
    sy = np.int64(0)
    xmin = x[idx[0]]
    xmax = xmin
    ymin = y[idx[0]]
    ymax = ymin
    for i in idx:
        xi = x[i]
        yi = y[i]
        sx += xi
        sy += yi
        if xi < xmin:
            xmin = xi
        if xi > xmax:
            xmax = xi
        if yi < ymin:
            ymin = yi
        if yi > ymax:
            ymax = yi
    n = idx.size
    u = float(sx) / n
    v = float(sy) / n
    h = max(max(u - xmin, xmax - u), max(v - ymin, ymax - v))
    return u, v, h
