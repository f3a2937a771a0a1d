"""The clock offset (and drift) between the rover's computer and the UAV's, from stamped exchanges.

The rover and the UAV are two computers: the rover IMU's samples carry the rover's clock, the
UAV's camera and IMU the UAV's. The rig's ``[rover_imu] time_offset_s`` is the nominal offset of
the two sensors' stamps (their drivers' latencies, calibrated with the clocks agreeing); the
computers' own offset ``theta(t) = clock_UAV - clock_rover`` comes on top of it, and drifts (tens
of ppm between two crystal oscillators: 0.1 s over a 40-minute flight at 40 ppm), so it is
estimated live, not assumed constant.

Method: NTP's four stamps, over Zenoh. The back end (the rover) puts a request at ``t1`` (its
clock); the front end (the UAV) stamps its arrival ``t2`` and its answer ``t3`` (UAV clock); the
back end stamps the answer's arrival ``t4``. Each exchange gives

    theta_k = ((t2 - t1) + (t3 - t4)) / 2,    delay_k = (t4 - t1) - (t3 - t2)

and ``|theta_k - theta| <= delay_k / 2`` whatever the split of the delay between the two ways (the
error is half the asymmetry). Why two-way and not the back end's arrival times against the UAV's
own stamps with a min-filter: a one-way min-filter cannot tell the smallest one-way delay (1-5 ms
over Wi-Fi, more under load) from the offset, and it rides on the data streams' congestion; the
exchange cancels the symmetric part of the delay, at two ~40-byte messages a few times a second.

Estimator (:class:`ClockSyncEstimator`): the exchanges of the last ``window_s``; of those, the ones
whose delay is within the lowest ``keep_fraction`` (queueing only ever adds delay, and the short
round trips are the nearly symmetric ones); a straight line ``theta(t) = offset + drift (t -
t_ref)`` fitted to them by least squares once they span ``min_drift_span_s`` (before: a constant,
their median). Pure: no clock, no I/O; every time in seconds.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from .errors import NvbmError

__all__ = ["ClockSyncConfig", "ClockSyncEstimator", "ClockSyncError", "exchange", "NodeClock"]


class ClockSyncError(NvbmError):
    """A bad clock-sync configuration or a node clock offset that is not a finite number."""


def exchange(t1: float, t2: float, t3: float, t4: float) -> tuple[float, float]:
    """``(theta, delay)`` of one exchange (module docstring): ``theta`` = the answering clock minus the
    asking one, ``delay`` the round trip less the time the answer took."""
    return 0.5 * ((t2 - t1) + (t3 - t4)), (t4 - t1) - (t3 - t2)


@dataclass(frozen=True)
class ClockSyncConfig:
    window_s: float = 60.0  # exchanges older than this are forgotten
    keep_fraction: float = 0.3  # the fraction of lowest-delay exchanges the fit uses
    min_drift_span_s: float = 10.0  # the drift is fitted once the kept exchanges span this
    max_exchanges: int = 2000
    max_delay_s: float = 1.0  # a longer round trip says nothing useful (and may be a stale answer)

    def __post_init__(self) -> None:
        for name in ("window_s", "min_drift_span_s", "max_delay_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ClockSyncError(f"ClockSyncConfig.{name} = {v!r}: expected a finite number > 0")
        if not (0 < self.keep_fraction <= 1):
            raise ClockSyncError(f"ClockSyncConfig.keep_fraction = {self.keep_fraction!r}: expected 0 < f <= 1")
        if not (isinstance(self.max_exchanges, int) and self.max_exchanges >= 2):
            raise ClockSyncError(f"ClockSyncConfig.max_exchanges = {self.max_exchanges!r}: expected an integer >= 2")


class ClockSyncEstimator:
    """``theta(t) = clock_answerer - clock_asker`` from exchanges (module docstring); ``t`` on the
    asker's clock."""

    def __init__(self, config: ClockSyncConfig = ClockSyncConfig()):
        self.config = config
        self._ex: deque = deque()  # (t_mid asker clock, theta, delay)
        self.n = 0  # exchanges taken
        self.rejected = 0  # exchanges refused (non-finite, negative or too long a delay)
        self._fit: tuple[float, float, float] | None = None  # (t_ref, offset, drift)
        self._dirty = False

    def add(self, t1: float, t2: float, t3: float, t4: float) -> bool:
        """One exchange's stamps (s; ``t1``, ``t4`` the asker's clock, ``t2``, ``t3`` the answerer's).
        Returns whether it was taken (a non-finite stamp, an answer before its question or a round trip
        over ``max_delay_s`` is counted in :attr:`rejected`)."""
        if not all(math.isfinite(x) for x in (t1, t2, t3, t4)) or t4 < t1 or t3 < t2:
            self.rejected += 1
            return False
        theta, delay = exchange(t1, t2, t3, t4)
        if delay < 0 or delay > self.config.max_delay_s:
            self.rejected += 1
            return False
        t_mid = 0.5 * (t1 + t4)
        ex = self._ex
        ex.append((t_mid, theta, delay))
        while len(ex) > self.config.max_exchanges or (ex and ex[0][0] < t_mid - self.config.window_s):
            ex.popleft()
        self.n += 1
        self._dirty = True
        return True

    @property
    def ready(self) -> bool:
        return bool(self._ex)

    def _solve(self) -> tuple[float, float, float] | None:
        if not self._dirty:
            return self._fit
        self._dirty = False
        if not self._ex:
            self._fit = None
            return None
        a = np.array(self._ex, dtype=np.float64)
        t, theta, delay = a[:, 0], a[:, 1], a[:, 2]
        k = max(1, int(math.ceil(self.config.keep_fraction * t.shape[0])))
        best = np.argsort(delay, kind="stable")[:k]
        tb, thb = t[best], theta[best]
        t_ref = float(t[-1])
        if tb.shape[0] >= 3 and float(tb.max() - tb.min()) >= self.config.min_drift_span_s:
            x = tb - t_ref
            A = np.stack([np.ones_like(x), x], -1)
            (off, drift), *_ = np.linalg.lstsq(A, thb, rcond=None)
            self._fit = (t_ref, float(off), float(drift))
        else:
            self._fit = (t_ref, float(np.median(thb)), 0.0)
        return self._fit

    def offset_s(self, t: float | None = None) -> float | None:
        """``theta`` at asker time ``t`` (default: the newest exchange's time); ``None`` before any."""
        fit = self._solve()
        if fit is None:
            return None
        t_ref, off, drift = fit
        return off if t is None else off + drift * (float(t) - t_ref)

    @property
    def drift(self) -> float:
        """d theta / dt (s/s; 1e-6 = 1 ppm); 0 until the kept exchanges span ``min_drift_span_s``."""
        fit = self._solve()
        return 0.0 if fit is None else fit[2]

    @property
    def min_delay_s(self) -> float | None:
        """The shortest round trip in the window: half of it bounds the error of its exchange."""
        return min(d for _t, _th, d in self._ex) if self._ex else None

    def counters(self, prefix: str = "clock.") -> dict[str, float]:
        off = self.offset_s()
        md = self.min_delay_s
        return {f"{prefix}exchanges": self.n, f"{prefix}rejected": self.rejected,
                f"{prefix}offset_ms": float("nan") if off is None else off * 1e3,
                f"{prefix}drift_ppm": self.drift * 1e6,
                f"{prefix}rtt_min_ms": float("nan") if md is None else md * 1e3}


class NodeClock:
    """A node's clock for the exchange: the host's wall clock plus ``offset_s`` -- 0 in a deployment;
    a test or a demo gives the rover's nodes an offset (``--clock-offset-s``) to make one host's two
    "computers" disagree."""

    def __init__(self, offset_s: float = 0.0):
        if isinstance(offset_s, bool) or not isinstance(offset_s, (int, float)) or not math.isfinite(offset_s):
            raise ClockSyncError(f"--clock-offset-s {offset_s!r}: expected a finite number of seconds")
        self.offset_s = float(offset_s)
        self._offset_ns = int(round(self.offset_s * 1e9))

    def now_ns(self) -> int:
        return time.time_ns() + self._offset_ns
