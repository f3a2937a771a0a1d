"""Polarity transition events and their frequencies (paper §III-A, eq. 2).

The paper defines a *polarity transition event* at a pixel as an OFF event followed by an ON event
at the same pixel less than tau/2 later, ``Delta_k = e_k - e_l`` with ``p_k - p_l = 2`` and
``t_k - t_l < tau/2``, and its frequency ``f_k = 1 / (2 (t_k - t_l))`` (a square wave's half
period). With ``tau = 10 ms`` the detection resolution is ``f_d = 1/tau = 100 Hz``.

What is measured here, and why it departs from the letter of eq. 2
-----------------------------------------------------------------
1. Runs, not single events. A real DVS pixel fires a *burst* of 2-6 same-polarity events at each LED
   edge (20-50 us apart); "the previous OFF event" of eq. 2 is then the end of the OFF burst and the
   half period comes out short by the burst's length (measured with 6-event bursts: +8 % in f at 250
   Hz, +24 % at 600 Hz; it varies with pixel brightness). Events are grouped into *runs*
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
``periods_max`` ON run starts and the validity of the period ending at each) lives in flat
arrays over ``width * height`` pixels and carries across batches, so any split of a stream into
batches gives the same transitions as one batch. A batch is processed without Python loops over
events: one sort by (pixel, arrival), run starts from polarity changes, neighbours in the
run-start sequence, and the pixel's history laid before its batch entries.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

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
_IDX_BITS = 26
_MAX_BATCH = 1 << _IDX_BITS  # events per batch (67 M)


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
        self._hist_t = np.full((n, self.periods_max), np.nan)
        self._hist_ok = np.zeros((n, self.periods_max), dtype=bool)
        self._hist_ok0 = np.zeros((n, self.periods_max), dtype=bool)
        self._t_end = -np.inf

    @property
    def fd_hz(self) -> float:
        """Frequency detection resolution ``1 / tau`` (Hz)."""
        return 1.0 / self.tau_s

    def __call__(self, events: np.ndarray) -> np.ndarray:
        """Transitions closed by ``events`` (time-ordered ``EVENT_DTYPE``, any length), in time order."""
        n = events.shape[0]
        if n == 0:
            return np.empty(0, TRANSITION_DTYPE)
        t = np.ascontiguousarray(events["t"])  # a field of a structured array is strided: gather once
        x = events["x"]
        y = events["y"]
        self._check(t, x, y)
        # sort by (pixel, arrival) on one int64 key (pixel << 26 | index): sorting values with the
        # SIMD sort is ~2x faster than a stable argsort on the pixel, and the key yields both
        if n >= _MAX_BATCH:
            raise ValueError(f"TransitionDetector: a batch holds at most {_MAX_BATCH - 1} events, got {n}")
        key = (y.astype(np.int64) * self.width + x) << _IDX_BITS
        key |= np.arange(n, dtype=np.int64)
        key.sort(kind="quicksort")
        order = key & (_MAX_BATCH - 1)
        ps = key >> _IDX_BITS
        ts = t[order]
        pol = np.ascontiguousarray(events["p"]).view(np.int8)[order]
        first = np.empty(n, dtype=bool)
        first[0] = True
        np.not_equal(ps[1:], ps[:-1], out=first[1:])
        fi = np.flatnonzero(first)
        prev_p = np.empty(n, dtype=np.int8)
        prev_p[1:] = pol[:-1]
        prev_p[fi] = self._last_pol[ps[fi]]
        prev_t = np.empty(n)
        prev_t[1:] = ts[:-1]
        prev_t[fi] = self._last_t[ps[fi]]

        # ---- run starts: a polarity change, or a silence longer than a burst
        rs = np.flatnonzero((pol != prev_p) | (ts - prev_t > self.run_gap_s))
        out = np.empty(0, TRANSITION_DTYPE)
        if rs.size:
            r_pix, r_t, r_p = ps[rs], ts[rs], pol[rs]
            # a pixel's very first run is no edge (the stream may start inside a burst): code it
            # 2 (OFF) / 3 (ON) so that no period starts or ends there
            r_p = np.where(prev_p[rs] == _NO_POL, r_p + 2, r_p).astype(np.int8)
            m = rs.size
            r_first = np.empty(m, dtype=bool)
            r_first[0] = True
            np.not_equal(r_pix[1:], r_pix[:-1], out=r_first[1:])
            idx = np.arange(m)
            g = np.maximum.accumulate(np.where(r_first, idx, 0))  # the pixel's first run start here
            on = np.flatnonzero(r_p == 1)
            if on.size:
                out = self._transitions(on, g, r_pix, r_t, r_p, order[rs])
            # ---- carry each pixel's last two run starts
            r_last = np.empty(m, dtype=bool)
            r_last[-1] = True
            r_last[:-1] = r_first[1:]
            li = np.flatnonzero(r_last)
            lp = r_pix[li]
            in_grp = li - 1 >= g[li]
            j = np.maximum(li - 1, 0)
            self._r2_t[lp] = np.where(in_grp, r_t[j], self._r1_t[lp])
            self._r2_p[lp] = np.where(in_grp, r_p[j], self._r1_p[lp])
            self._r1_t[lp] = r_t[li]
            self._r1_p[lp] = r_p[li]
        li = np.empty(fi.size, dtype=np.intp)  # each pixel's last event in the batch
        li[:-1] = fi[1:] - 1
        li[-1] = n - 1
        lp = ps[li]
        self._last_pol[lp] = pol[li]
        self._last_t[lp] = ts[li]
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

    def _transitions(
        self, on: np.ndarray, g: np.ndarray, r_pix: np.ndarray, r_t: np.ndarray, r_p: np.ndarray,
        r_arrival: np.ndarray,
    ) -> np.ndarray:
        """Transitions at the ON run starts ``on`` (indices into the run-start arrays).

        The ON run start ``i`` closes a transition when the pixel's previous run start was OFF and
        the one before it ON (the period's start) and the two estimates agree. Before the pixel's
        first run start in this batch (``g``), the carried state (last two run starts) stands in.
        """
        gi = g[on]
        pix = r_pix[on]
        t_on = r_t[on]
        in1 = on - 1 >= gi
        in2 = on - 2 >= gi
        j1 = np.maximum(on - 1, 0)
        j2 = np.maximum(on - 2, 0)
        p1 = np.where(in1, r_p[j1], self._r1_p[pix])
        t1 = np.where(in1, r_t[j1], self._r1_t[pix])
        p2 = np.where(in2, r_p[j2], np.where(in1, self._r1_p[pix], self._r2_p[pix]))
        t2 = np.where(in2, r_t[j2], np.where(in1, self._r1_t[pix], self._r2_t[pix]))
        dt_half = t_on - t1  # eq. 2 on run starts: OFF edge -> ON edge
        dt_full = t_on - t2  # ON edge -> ON edge
        with np.errstate(invalid="ignore", divide="ignore"):
            ok = (p1 == 0) & (p2 == 1) & (dt_half < 0.5 * self.tau_s) & (dt_full < self.tau_s)
            ok &= np.abs(2.0 * dt_half / dt_full - 1.0) <= self.period_ratio_tol
        # a valid period ends at an ON start whose predecessor ON start is t2: so the chain of the
        # pixel's ON starts, with the validity of the period ending at each, gives k periods
        span, k, ok = self._periods(pix, t_on, ok)
        sel = np.flatnonzero(ok)
        # time order = arrival order of the closing ON events (unique ints: a fast, deterministic sort)
        sel = sel[np.argsort(r_arrival[on[sel]], kind="quicksort")]
        tr = np.empty(sel.size, TRANSITION_DTYPE)
        tr["t"] = t_on[sel]
        tr["x"] = pix[sel] % self.width
        tr["y"] = pix[sel] // self.width
        tr["f"] = k[sel] / span[sel]
        tr["f_half"] = 0.5 / dt_half[sel]
        tr["periods"] = k[sel]
        return tr

    def _periods(self, pix: np.ndarray, t_on: np.ndarray, ok: np.ndarray):
        """Span (s) and count k of the run of consecutive valid periods ending at each ON start
        (at most ``periods_max``), and the validity ``ok`` after the check against the pixel's
        previous period; updates the per-pixel history.

        ``pix, t_on, ok``: the batch's ON run starts grouped by pixel (ascending), time-ordered
        within a pixel, and whether the period ending at each is valid. The history (the last K ON
        starts of each pixel, oldest first) is laid before each pixel's batch entries.
        """
        K = self.periods_max
        m = pix.size
        first = np.empty(m, dtype=bool)
        first[0] = True
        np.not_equal(pix[1:], pix[:-1], out=first[1:])
        gs = np.flatnonzero(first)  # group starts in the batch arrays
        up = pix[gs]
        P = up.size
        cnt = np.diff(np.append(gs, m))
        # extended layout: group g occupies [es[g], es[g] + K + cnt[g]): K history entries first
        es = gs + K * np.arange(P)
        grp = np.cumsum(first) - 1  # group of each batch entry
        pos = np.arange(m) + K * (grp + 1)  # = es[grp] + K + (index within group)
        L = m + K * P
        E_t = np.empty(L)
        E_ok = np.empty(L, dtype=bool)
        hpos = (es[:, None] + np.arange(K)[None, :]).ravel()
        E_t[hpos] = self._hist_t[up].ravel()
        E_ok[hpos] = self._hist_ok[up].ravel()
        E_t[pos] = t_on
        E_ok[pos] = ok
        # validity before the consistency check below, kept apart so that the check depends on
        # nothing but the pixel's own sequence (and so not on how the stream is cut in batches)
        E_ok0 = E_ok.copy()
        E_ok0[hpos] = self._hist_ok0[up].ravel()
        # barrier: an invalid period, a missing history entry, or the group's first entry
        E_ok[es] = False
        E_ok &= ~np.isnan(E_t)
        # a period must agree with the pixel's previous one when that one passed the pair and
        # ratio tests: a pixel that skipped two edge pairs reports a consistent-looking 3T period
        # (f/3 would alias onto another landmark)
        prev_ok = E_ok0[pos - 1] & (pos - 2 >= es[grp]) & ~np.isnan(E_t[pos - 1])
        with np.errstate(invalid="ignore", divide="ignore"):
            r = (t_on - E_t[pos - 1]) / (E_t[pos - 1] - E_t[np.maximum(pos - 2, 0)])
        bad = ok & prev_ok & (np.abs(r - 1.0) > self.period_ratio_tol)
        ok = ok & ~bad
        E_ok[pos[bad]] = False
        idx = np.arange(L)
        lb = np.maximum.accumulate(np.where(E_ok, -1, idx))
        chain = pos - lb[pos]  # valid consecutive periods ending at each batch entry
        # k = min(chain, K): every period of the chain is valid (< tau); no further span limit,
        # as a limit on the span would select spans shortened by jitter near it (a bias)
        k = np.minimum(chain, K)
        span = t_on - E_t[np.maximum(pos - k, 0)]
        # new history: the last K entries of each group
        tail = (es + cnt)[:, None] + np.arange(K)[None, :]
        E_ok[es] = self._hist_ok[up, 0]  # a group start is a barrier for the chain, not for storage
        self._hist_t[up] = E_t[tail]
        self._hist_ok[up] = E_ok[tail]
        self._hist_ok0[up] = E_ok0[tail]
        return span, k, ok
