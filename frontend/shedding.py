"""The front end's overload policy: the shed level from the inbox's age, with hysteresis.

What each level sheds, and why in that order, is in :mod:`nvbm.frontend.node`'s docstring (the node
measures its inbox and applies the level); this module is the policy alone, pure -- time comes in --
so that it can be driven by a synthetic load in tests.
"""

from __future__ import annotations

from dataclasses import dataclass

from nvbm.messages.checks import require_positive

__all__ = ["SHED_LEVELS", "ShedConfig", "ShedController"]

SHED_LEVELS = ("none", "roi-only", "half-windows", "packets")  # what each shed level adds (nvbm.frontend.node's docstring)


@dataclass(frozen=True)
class ShedConfig:
    """The thresholds of :class:`ShedController` (seconds of inbox age: now minus a message's publish time).

    ``behind_s``: the inbox is behind real time when its oldest message is older than this; at level 3
    an event packet this old is dropped, and at level 3 an IMU sample waits no longer for its
    events. ``clear_s``: caught up. ``up_s`` / ``down_s``: how long it must stay behind / caught up
    (since the last change) before the level goes one up / down. ``max_age_s``: a packet this old is
    dropped at any level. ``enabled=False``: nothing is ever shed (the inbox is still measured).
    """

    behind_s: float = 0.25
    clear_s: float = 0.05
    up_s: float = 1.0
    down_s: float = 2.0
    max_age_s: float = 1.0
    enabled: bool = True

    def __post_init__(self) -> None:
        require_positive("ShedConfig", **{k: getattr(self, k) for k in ("behind_s", "clear_s", "up_s", "down_s",
                                                                          "max_age_s")})
        if not self.clear_s < self.behind_s <= self.max_age_s:
            raise ValueError(f"ShedConfig: expected clear_s < behind_s <= max_age_s, got {self.clear_s}, "
                             f"{self.behind_s}, {self.max_age_s}")


class ShedController:
    """The shed level from the inbox's age over time, with hysteresis (module docstring).

    ``soft=False``: the front end cannot shed inside itself (no ``set_shed_level``), so the level
    goes from 0 straight to 3 and back. Pure: time comes in (``update(now_s, age_s)``), so that it
    can be driven by a synthetic load.
    """

    def __init__(self, config: ShedConfig = ShedConfig(), soft: bool = True):
        self.config = config
        self.soft = soft
        self.level = 0
        self.level_max = 0
        self.changes = 0
        self.time_at = [0.0, 0.0, 0.0, 0.0]  # seconds spent at each level
        self._changed_s: float | None = None
        self._behind_since: float | None = None
        self._clear_since: float | None = None
        self._last_s: float | None = None

    def _step(self, now_s: float, up: bool) -> None:
        if up:
            self.level = (self.level + 1) if self.soft else 3
        else:
            self.level = (self.level - 1) if self.soft else 0
        self.level_max = max(self.level_max, self.level)
        self.changes += 1
        self._changed_s = now_s

    def update(self, now_s: float, age_s: float) -> int:
        """Take the inbox age ``age_s`` at ``now_s`` (s, any monotonic origin); returns the level."""
        c = self.config
        if self._last_s is not None and now_s > self._last_s:
            self.time_at[self.level] += now_s - self._last_s
        self._last_s = now_s
        if self._changed_s is None:
            self._changed_s = now_s
        if not c.enabled:
            return self.level
        if age_s > c.behind_s:
            self._clear_since = None
            if self._behind_since is None:
                self._behind_since = now_s
            if self.level < 3 and now_s - max(self._behind_since, self._changed_s) >= c.up_s:
                self._step(now_s, up=True)
        elif age_s < c.clear_s:
            self._behind_since = None
            if self._clear_since is None:
                self._clear_since = now_s
            if self.level > 0 and now_s - max(self._clear_since, self._changed_s) >= c.down_s:
                self._step(now_s, up=False)
        else:  # in between: hold the level, restart both clocks
            self._behind_since = self._clear_since = None
        return self.level

    def drop(self, age_s: float) -> bool:
        """Whether an event packet of this age is dropped before it is processed."""
        c = self.config
        if not c.enabled:
            return False
        return age_s > c.max_age_s or (self.level >= 3 and age_s > c.behind_s)

    def to_drop(self, ages_s) -> int:
        """How many of the queued event packets (their ages, oldest first) to drop from the head: none
        unless the oldest is to be dropped (:meth:`drop`); then every one older than ``clear_s`` but the
        newest -- a jump to now, so that what is processed is a contiguous stretch of events (the
        transition detector measures a LED's period between consecutive events of a pixel: every other
        packet would leave it no period to measure), and the newest packet is processed even when the
        bus itself delivers it late."""
        n = len(ages_s)
        if n < 2 or not self.drop(ages_s[0]):
            return 0
        k = 0
        while k < n - 1 and ages_s[k] > self.config.clear_s:
            k += 1
        return k

    def imu_waits(self, age_s: float) -> bool:
        """Whether an IMU sample of this age may still wait for its event packets (not at level 3: there
        whole packets go, and those it waited for longer than ``behind_s`` with them; at levels 1 and 2 the
        front end sheds inside itself and every packet it is given is processed)."""
        return not (self.config.enabled and self.level >= 3 and age_s > self.config.behind_s)
