"""``StreamClock``: which samples of a live stream to use, judged by their data times alone.

A node's estimators assume times that move forward in small steps. One sample with ``t = 1e300``
(or ``1e6``, or NaN) would otherwise become "the newest" and every later sample would look old,
and a source that starts again from its beginning (the same recording replayed into a running
back end) would look old too. Each node therefore passes every sample's data time through one
:class:`StreamClock` at its boundary, with the sample as an opaque ``item``; :meth:`StreamClock.check`
says which items to use now:

- a non-finite time: dropped (``nonfinite``);
- within ``tolerance_s`` of the clock (the newest accepted time): accepted, the clock moves on;
- otherwise the item is held in a *run* of mutually consistent outliers (each within
  ``tolerance_s`` of the previous one, all on the same side of the clock). A run that reaches
  its length is taken as the stream's new truth and released in order:
  ``settle_n`` items when there is no clock yet (so a bad first sample cannot set it),
  ``jump_n`` ahead of the clock (a gap: a link outage), ``restart_n`` behind it (the source
  restarted: the caller re-initialises its estimators before using the released items). A run
  that breaks -- an item that fits the clock again, or one that fits neither -- is dropped
  (``ahead``, ``behind``, or ``unsettled`` before the clock exists).

So a lone bad sample costs itself only, the first ``settle_n - 1`` items of a stream wait for
their confirmation instead of being lost, and a restart costs no data. Behind is stricter than
ahead: a short burst of stale messages (delivered late after an outage) must not reset the
estimators. Pure: no clocks, no I/O, no locks (a caller that checks from several threads
serialises the calls).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

__all__ = ["ClockConfig", "Admission", "StreamClock", "SETTLED", "JUMP", "RESTART", "REASONS"]

#: :attr:`Admission.event` values
SETTLED, JUMP, RESTART = "settled", "jump", "restart"

#: What each drop reason means, for the nodes' log lines (``{tol}``: the tolerance in s)
REASONS = {
    "nonfinite": "not a finite time",
    "ahead": "more than {tol:g} s ahead of the stream's clock",
    "behind": "more than {tol:g} s behind the stream's clock (too few such samples for a restart)",
    "unsettled": "came before the stream's clock was set, and the samples after it disagree with it",
}


@dataclass(frozen=True)
class ClockConfig:
    """How far a sample may be from its stream's clock (s) and the run lengths (items) that move it."""

    tolerance_s: float = 1.0
    settle_n: int = 5
    jump_n: int = 5
    restart_n: int = 50

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tolerance_s) and self.tolerance_s > 0):
            raise ValueError(f"ClockConfig.tolerance_s: expected a finite number > 0, got {self.tolerance_s!r}")
        for name in ("settle_n", "jump_n", "restart_n"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"ClockConfig.{name}: expected an integer >= 1, got {v!r}")


class Admission(NamedTuple):
    """What :meth:`StreamClock.check` decided.

    ``accepted``: the items to use now, oldest first (a released run, or the item itself);
    ``dropped``: ``(item, reason)`` pairs, reason one of ``nonfinite``, ``ahead``, ``behind``,
    ``unsettled``; ``event``: ``None``, :data:`SETTLED`, :data:`JUMP` or :data:`RESTART` (the
    clock was set or moved by the released run); ``gap_s``: for a jump or restart, the new clock
    minus the old one (negative for a restart).
    """

    accepted: tuple
    dropped: tuple
    event: str | None = None
    gap_s: float = 0.0


_NOTHING = Admission((), ())


class StreamClock:
    """The clock of one stream (or of the streams of one source sharing a data clock); see the module docstring."""

    def __init__(self, config: ClockConfig = ClockConfig()):
        self.config = config
        self.t: float | None = None  # the newest accepted time; None until settled
        self._run: list[tuple[float, Any]] = []
        self._side = ""  # "ahead", "behind" or "unsettled": where the run is
        self.stats: dict[str, int] = {"accepted": 0, "nonfinite": 0, "ahead": 0, "behind": 0, "unsettled": 0,
                                      "jumps": 0, "restarts": 0}

    @property
    def pending(self) -> int:
        """Items held in the current run (not yet accepted or dropped)."""
        return len(self._run)

    @property
    def dropped(self) -> int:
        """Items dropped so far, for any reason."""
        s = self.stats
        return s["nonfinite"] + s["ahead"] + s["behind"] + s["unsettled"]

    def counters(self, prefix: str = "clock") -> dict[str, int]:
        """``{prefix.reason: dropped}`` for each reason, and ``prefix.jumps``, ``.restarts``, ``.pending``
        (a node's JSON summary and heartbeat; no prefix: the bare names)."""
        p = f"{prefix}." if prefix else ""
        s = self.stats
        out = {f"{p}{k}": s[k] for k in ("nonfinite", "ahead", "behind", "unsettled", "jumps", "restarts")}
        out[f"{p}pending"] = self.pending
        return out

    def why(self, reason: str) -> str:
        """The text of a drop reason (:data:`REASONS`) at this clock's tolerance."""
        return REASONS[reason].format(tol=self.config.tolerance_s)

    def near(self, t: float) -> bool:
        """Whether ``t`` is within the tolerance of the clock (False before it is settled); changes nothing.
        For a stream that answers this one (e.g. estimates of the samples a node sent) and must not move it."""
        return self.t is not None and abs(t - self.t) <= self.config.tolerance_s  # (False for NaN)

    def check(self, t: float, item: Any = None) -> Admission:
        """Judge one item by its data time ``t`` (s); see the module docstring."""
        tol = self.config.tolerance_s
        if not math.isfinite(t):
            self.stats["nonfinite"] += 1
            return Admission((), ((item, "nonfinite"),))
        clock = self.t
        if clock is not None and abs(t - clock) <= tol:
            dropped = self._drop_run()
            if t > clock:
                self.t = t
            self.stats["accepted"] += 1
            return Admission((item,), dropped)
        side = "unsettled" if clock is None else ("ahead" if t > clock else "behind")
        dropped = ()
        if self._run and not (side == self._side and abs(t - self._run[-1][0]) <= tol):
            dropped = self._drop_run()
        self._run.append((t, item))
        self._side = side
        need = {"unsettled": self.config.settle_n, "ahead": self.config.jump_n, "behind": self.config.restart_n}[side]
        if len(self._run) < need:
            return Admission((), dropped) if dropped else _NOTHING
        run, self._run = self._run, []
        new = max(x[0] for x in run)
        self.t = new
        self.stats["accepted"] += len(run)
        event = SETTLED if side == "unsettled" else JUMP if side == "ahead" else RESTART
        if event == JUMP:
            self.stats["jumps"] += 1
        elif event == RESTART:
            self.stats["restarts"] += 1
        return Admission(tuple(x[1] for x in run), dropped, event, 0.0 if clock is None else new - clock)

    def _drop_run(self) -> tuple:
        if not self._run:
            return ()
        run, self._run = self._run, []
        self.stats[self._side] += len(run)
        return tuple((x[1], self._side) for x in run)

    def reset(self) -> None:
        """Forget the clock and the held run (the statistics stay)."""
        self.t = None
        self._run = []
