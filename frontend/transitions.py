"""Polarity transition events and their frequencies (paper §III-A, eq. 2).

The paper defines a *polarity transition event* at a pixel as an OFF event followed by an ON event
at the same pixel less than tau/2 later, ``Delta_k = e_k - e_l`` with ``p_k - p_l = 2`` and
``t_k - t_l < tau/2``, and its frequency ``f_k = 1 / (2 (t_k - t_l))`` (a square wave's half
period). With ``tau = 10 ms`` the detection resolution is ``f_d = 1/tau = 100 Hz``.

What is measured here, and why it departs from the letter of eq. 2
-----------------------------------------------------------------
1. Runs, not single events. A real DVS pixel fires a *burst* of 2-6 same-polarity events at each LED
   edge (20-50 us apart); "the previous OFF event" of eq. 2 is then the end of the OFF burst and the
   half period comes out short by the burst's length (tens of percent in f at a few hundred Hz,
   varying with pixel brightness). Events are grouped into *runs*
   (consecutive events of one polarity at one pixel; a polarity change, or a silence longer than
   ``run_gap_s``, starts a new run) and times are taken at a run's first event, i.e. at the edge. A
   pixel's very first run is not an edge (the stream may start inside a burst) and is never used.
2. Whole periods, not half periods. At an ON run start ``t_on`` whose previous run (OFF) started
   at ``t_off`` and the one before (ON) at ``t_on_prev``, eq. 2 on run starts gives
   ``f_half = 1 / (2 (t_on - t_off))`` and the whole period gives ``1 / (t_on - t_on_prev)``.
   The half period carries the ON/OFF latency difference and any duty-cycle error: with OFF
   events 50 us later than ON events ``f_half`` is ~6 % high at 600 Hz (tests), while the whole
   period, edge to edge of one polarity, is unbiased and has half the spread (its two edges share
   one latency). So the clustering gets whole periods; ``f_half`` stays in the output.
3. A transition is emitted when eq. 2's pair exists (``t_on - t_off < tau/2``), the period is
   shorter than ``tau`` (so ``f > f_d`` as in the paper), the two estimates agree,
   ``|f / f_half - 1| <= period_ratio_tol``, and the period agrees as well (same tolerance) with
   the pixel's previous period when that one passed the first tests. These reject periods corrupted by missed
   edges (a dim pixel skipping edges reports f/2 or f/3, which would alias onto another landmark,
   e.g. 600 -> 200 Hz) and most noise pairs; what is left of aliases is < 0.2 % of the transitions
   of a spot whose rim misses 30 % of its edges, all single-period ones.
4. Several periods. ``f`` is measured over the last ``k = min(chain, periods_max)`` consecutive
   valid periods of the pixel, ``f = k / (t_on - t_on[-k])`` (``periods`` holds k). The span has
   the jitter of its two end edges only, so the spread of f drops by k: at 800 Hz with 40 us edge
   jitter one period gives sigma_f ~ 36 Hz, so the 720 and 800 Hz clusters merge; four give
   ~9 Hz. No limit is put on the span beyond every period being < tau: a span limit would select
   spans shortened by jitter (a bias). ``periods_max = 1`` gives the single-period estimate.

Per-pixel state (last event's polarity and time, the last two run starts, the last
``max(periods_max, 2)`` ON run starts and the validity of the period ending at each) lives in flat
arrays over ``width * height`` pixels and carries across batches, so any split of a stream into
batches gives the same transitions as one batch. A batch is one compiled (numba) pass over its
events in arrival order, O(1) work per event on its pixel's state (``bench/clustering.py`` prints
the events per second).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

TRANSITION_DTYPE = np.dtype(
    [
        ("t", np.float64),  # s, time of the first ON event of the run that closes the transition
        ("x", np.uint16),  # pixel column
        ("y", np.uint16),  # pixel row
        ("f", np.float64),  # Hz, k whole periods: k / (t_on - t_on[-k]), the clustering input
        ("f_half", np.float64),  # Hz, half-period estimate 1 / (2 (t_on - t_off)), paper eq. 2
        ("periods", np.uint8),  # k, the number of consecutive valid periods behind f (<= periods_max)
    ]
)

_NO_POL = np.int8(-1)


@dataclass
class TransitionDetector:
    """Stateful polarity-transition detector (paper eq. 2, on run starts; see module docstring).

    ``width, height``: sensor size (px); ``tau_s``: maximum period considered (s), the detection
    resolution is ``1 / tau_s``; ``run_gap_s``: a same-polarity event more than this after the
    previous event of its pixel starts a new run (a burst is 20-300 us long; must stay below the
    shortest LED period minus a burst, 0.4 ms is right up to ~1.4 kHz); ``period_ratio_tol``:
    accepted relative disagreement ``|f / f_half - 1|`` of the whole- and half-period estimates
    (0.35 passes duty cycles 33-67 % and ON/OFF latency differences up to ~20 % of a half period);
    ``periods_max``: at most this many consecutive valid periods (each < ``tau_s``) enter ``f``
    (1 = the single-period estimate; memory ``width * height * periods_max * 10`` bytes).

    Call with time-ordered ``EVENT_DTYPE`` batches of any size; returns the batch's transitions as
    a ``TRANSITION_DTYPE`` array in time order. The input is not modified.
    """

    width: int
    height: int
    tau_s: float = 0.01
    run_gap_s: float = 0.4e-3
    period_ratio_tol: float = 0.35
    periods_max: int = 4
    _last_pol: np.ndarray = field(init=False, repr=False)  # polarity of the pixel's last event
    _last_t: np.ndarray = field(init=False, repr=False)  # time of the pixel's last event
    _r1_t: np.ndarray = field(init=False, repr=False)  # the pixel's last run start: time, polarity
    _r1_p: np.ndarray = field(init=False, repr=False)
    _r2_t: np.ndarray = field(init=False, repr=False)  # the run start before it
    _r2_p: np.ndarray = field(init=False, repr=False)
    _hist_t: np.ndarray = field(init=False, repr=False)  # (npix, K) last K ON run starts, oldest first
    _hist_ok: np.ndarray = field(init=False, repr=False)  # (npix, K) the period ending there was valid
    _hist_ok0: np.ndarray = field(init=False, repr=False)  # (npix, K) ... before the consistency check
    _t_end: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not (isinstance(self.width, (int, np.integer)) and 0 < self.width <= 65536):
            raise ValueError(f"TransitionDetector.width must be an int in 1..65536 px, got {self.width!r}")
        if not (isinstance(self.height, (int, np.integer)) and 0 < self.height <= 65536):
            raise ValueError(f"TransitionDetector.height must be an int in 1..65536 px, got {self.height!r}")
        if not (np.isfinite(self.tau_s) and 0.0 < self.tau_s <= 1.0):
            raise ValueError(f"TransitionDetector.tau_s must be in (0, 1] s, got {self.tau_s!r}")
        if not (np.isfinite(self.run_gap_s) and 0.0 < self.run_gap_s < 0.5 * self.tau_s):
            raise ValueError(
                f"TransitionDetector.run_gap_s must be in (0, tau_s/2) s, got {self.run_gap_s!r}"
            )
        if not (0.0 < self.period_ratio_tol < 1.0):
            raise ValueError(
                f"TransitionDetector.period_ratio_tol must be in (0, 1), got {self.period_ratio_tol!r}"
            )
        if not (isinstance(self.periods_max, (int, np.integer)) and 1 <= self.periods_max <= 64):
            raise ValueError(
                f"TransitionDetector.periods_max must be an int in 1..64, got {self.periods_max!r}"
            )
        self.reset()

    def reset(self) -> None:
        """Forget every pixel's history (as after construction)."""
        n = int(self.width) * int(self.height)
        self._last_pol = np.full(n, _NO_POL, dtype=np.int8)
        self._last_t = np.full(n, -np.inf)
        self._r1_t = np.full(n, np.nan)
        self._r1_p = np.full(n, _NO_POL, dtype=np.int8)
        self._r2_t = np.full(n, np.nan)
        self._r2_p = np.full(n, _NO_POL, dtype=np.int8)
        h = max(int(self.periods_max), 2)
        self._hist_t = np.full((n, h), np.nan)
        self._hist_ok = np.zeros((n, h), dtype=bool)
        self._hist_ok0 = np.zeros((n, h), dtype=bool)
        self._t_end = -np.inf

    @property
    def fd_hz(self) -> float:
        """Frequency detection resolution ``1 / tau`` (Hz)."""
        return 1.0 / self.tau_s

    def __call__(self, events: np.ndarray) -> np.ndarray:
        """Transitions closed by ``events`` (time-ordered ``EVENT_DTYPE``, any length), in time order."""
        if events.shape[0] == 0:
            return np.empty(0, TRANSITION_DTYPE)
        # a field of a structured array is strided: gather the times once
        return self.detect(np.ascontiguousarray(events["t"]), events["x"], events["y"], events["p"])

    def detect(self, t: np.ndarray, x: np.ndarray, y: np.ndarray, p: np.ndarray) -> np.ndarray:
        """:meth:`__call__` on the events' fields: ``t`` contiguous float64 (s), ``x, y`` pixel
        columns and rows, ``p`` uint8 polarities 0/1, (n,) each."""
        n = t.shape[0]
        if n == 0:
            return np.empty(0, TRANSITION_DTYPE)
        pix = np.empty(n, dtype=np.int64)
        if not _pixels(t, x, y, int(self.width), int(self.height), float(self._t_end), pix):
            self._check(t, x, y)  # raises, saying what is wrong
        kept = np.empty(n, dtype=np.int64)
        f = np.empty(n)
        f_half = np.empty(n)
        periods = np.empty(n, dtype=np.uint8)
        m = _detect(
            t, pix, np.ascontiguousarray(p).view(np.int8), self.tau_s, self.run_gap_s,
            self.period_ratio_tol, self.periods_max, self._last_pol, self._last_t, self._r1_t, self._r1_p,
            self._r2_t, self._r2_p, self._hist_t, self._hist_ok, self._hist_ok0, kept, f, f_half, periods,
        )
        sel = kept[:m]
        out = np.empty(m, TRANSITION_DTYPE)
        out["t"] = t[sel]
        out["x"] = x[sel]
        out["y"] = y[sel]
        out["f"] = f[:m]
        out["f_half"] = f_half[:m]
        out["periods"] = periods[:m]
        self._t_end = float(t[-1])
        return out

    # ------------------------------------------------------------------ internals

    def _check(self, t: np.ndarray, x: np.ndarray, y: np.ndarray) -> None:
        if not (t[0] >= self._t_end and (t.shape[0] == 1 or bool(np.all(t[1:] >= t[:-1])))):
            raise ValueError(
                "TransitionDetector: events must be time-ordered within and across batches "
                f"(batch starts at {t[0]!r} s, previous batch ended at {self._t_end!r} s)"
            )
        if int(x.max()) >= self.width or int(y.max()) >= self.height:
            raise ValueError(
                f"TransitionDetector: event pixel outside the {self.width}x{self.height} sensor "
                f"(max x {int(x.max())}, max y {int(y.max())})"
            )


@njit(cache=True)
def _pixels(t, x, y, width, height, t_prev, pix):  # pragma: no cover (compiled)
    """Flat pixel indices ``y * width + x`` of (n,) events into ``pix``, in one pass with the
    checks of :meth:`TransitionDetector._check`: False when ``t`` is not non-decreasing from
    ``t_prev`` (NaN included) or a pixel is off the ``width`` x ``height`` sensor."""
    ok = t[0] >= t_prev
    for i in range(t.size):
        if i > 0 and not t[i] >= t[i - 1]:
            ok = False
        xi = np.int64(x[i])
        yi = np.int64(y[i])
        if xi >= width or yi >= height:
            ok = False
        pix[i] = yi * width + xi
    return ok


@njit(cache=True, error_model="numpy")
def _detect(
    t, pix, pol, tau_s, run_gap_s, ratio_tol, K, last_pol, last_t, r1_t, r1_p, r2_t, r2_p,
    hist_t, hist_ok, hist_ok0, kept, f, f_half, periods,
):  # pragma: no cover (compiled)
    """The detector's pass over one batch, event by event in arrival order (module docstring).

    ``t, pix, pol``: (n,) event times (s), flat pixel indices, polarities 0/1; the per-pixel state
    arrays (see :class:`TransitionDetector`) are updated in place; ``hist_*`` hold the pixel's last
    ``H = max(K, 2)`` ON run starts, oldest first (two for the check against the previous period,
    ``K`` for the chain). Writes the transitions in time order to ``kept`` (index of the closing
    event), ``f, f_half, periods``; returns their number.
    """
    H = hist_t.shape[1]
    m = 0
    for e in range(t.size):
        q = pix[e]
        te = t[e]
        p = pol[e]
        prev_p = last_pol[q]
        run_start = p != prev_p or te - last_t[q] > run_gap_s
        last_pol[q] = p
        last_t[q] = te
        if not run_start:
            continue
        # a pixel's very first run is no edge (the stream may start inside a burst): code it
        # 2 (OFF) / 3 (ON) so that no period starts or ends there
        rp = p + 2 if prev_p == _NO_POL else p
        if rp == 1:
            # eq. 2 on run starts: the previous run start OFF, the one before ON
            t1, t2 = r1_t[q], r2_t[q]
            dt_half = te - t1  # OFF edge -> ON edge
            dt_full = te - t2  # ON edge -> ON edge
            ok = r1_p[q] == 0 and r2_p[q] == 1 and dt_half < 0.5 * tau_s and dt_full < tau_s
            ok = ok and abs(2.0 * dt_half / dt_full - 1.0) <= ratio_tol
            ok0 = ok
            # a period must agree with the pixel's previous one when that one passed the pair and
            # ratio tests: a pixel that skipped two edge pairs reports a consistent-looking 3T
            # period (f/3 would alias onto another landmark)
            ta, tb = hist_t[q, H - 1], hist_t[q, H - 2]
            if ok and hist_ok0[q, H - 1] and not np.isnan(ta) and not np.isnan(tb):
                if abs((te - ta) / (ta - tb) - 1.0) > ratio_tol:
                    ok = False
            if ok:
                # k = min(chain, K) consecutive valid periods end here (each < tau; no further
                # span limit, as a limit on the span would select spans shortened by jitter)
                k = 1
                while k < K and hist_ok[q, H - k]:
                    k += 1
                kept[m] = e
                f[m] = k / (te - hist_t[q, H - k])
                f_half[m] = 0.5 / dt_half
                periods[m] = k
                m += 1
            for i in range(H - 1):
                hist_t[q, i] = hist_t[q, i + 1]
                hist_ok[q, i] = hist_ok[q, i + 1]
                hist_ok0[q, i] = hist_ok0[q, i + 1]
            hist_t[q, H - 1] = te
            hist_ok[q, H - 1] = ok
            hist_ok0[q, H - 1] = ok0
        r2_t[q] = r1_t[q]
        r2_p[q] = r1_p[q]
        r1_t[q] = te
        r1_p[q] = rp
    return m


def catch_up(detector: TransitionDetector, events: np.ndarray) -> int:
    """Bring ``detector``'s pixels up to date with ``events`` it has not seen (the region-of-interest
    gate's dropped events, :mod:`nvbm.frontend.roi`), older than the detector's last batch.

    ``events``: time-ordered ``EVENT_DTYPE`` already filtered out of earlier batches. Per pixel, only
    the events later than the pixel's last processed event are run through the detector's pass
    (so each pixel still sees its events in time order, and an event the detector has already seen
    is not seen twice); their transitions are discarded (they belong to windows already closed) and
    the detector's end time is kept. Returns how many events were replayed.
    """
    n = events.shape[0]
    if n == 0:
        return 0
    t = np.ascontiguousarray(events["t"])
    sel = np.empty(n, dtype=np.int64)
    m = _newer(t, events["x"], events["y"], int(detector.width), int(detector.height), detector._last_t, sel)
    if m == 0:
        return 0
    idx = sel[:m]
    pix = events["y"][idx].astype(np.int64) * int(detector.width) + events["x"][idx]
    kept = np.empty(m, dtype=np.int64)
    f = np.empty(m)
    f_half = np.empty(m)
    periods = np.empty(m, dtype=np.uint8)
    d = detector
    _detect(
        t[idx], pix, np.ascontiguousarray(events["p"][idx]).view(np.int8), d.tau_s, d.run_gap_s, d.period_ratio_tol,
        d.periods_max, d._last_pol, d._last_t, d._r1_t, d._r1_p, d._r2_t, d._r2_p, d._hist_t, d._hist_ok,
        d._hist_ok0, kept, f, f_half, periods,
    )
    return m


@njit(cache=True)
def _newer(t, x, y, width, height, last_t, sel):  # pragma: no cover (compiled)
    """Indices into ``sel`` of the (n,) events on the sensor later than their pixel's ``last_t``; their number."""
    m = 0
    for i in range(t.size):
        xi = np.int64(x[i])
        yi = np.int64(y[i])
        if xi < width and yi < height and t[i] > last_t[yi * width + xi]:
            sel[m] = i
            m += 1
    return m
