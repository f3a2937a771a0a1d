"""``RateLimitedLog``: a log line that may repeat thousands of times a second, written at most once per interval.

A node that drops bad input (malformed payloads, samples far from their stream's clock, a
handler that fails on every message) says so -- but a flood of bad input must not become a flood
of log lines or tracebacks. Each distinct ``key`` (e.g. ``"imu/ahead"``) is logged at most once
per ``interval_s``; the next line that gets through says how many were left out meanwhile.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Callable

__all__ = ["RateLimitedLog"]


class RateLimitedLog:
    """Log through ``logger``, at most once per ``interval_s`` per key (thread-safe).

    Args:
        logger: where the lines go.
        interval_s: the shortest time between two lines of one key.
        clock: a monotonic clock in seconds (tests pass their own).
    """

    def __init__(self, logger: logging.Logger, interval_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic):
        self.logger = logger
        self.interval_s = interval_s
        self._clock = clock
        self._last: dict[str, float] = {}
        self._left_out: dict[str, int] = {}
        self._lock = threading.Lock()

    def log(self, level: int, key: str, msg: str, *args, exc_info: bool = False) -> bool:
        """Log ``msg % args`` unless ``key`` was logged less than ``interval_s`` ago; True if it was written."""
        now = self._clock()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self.interval_s:
                self._left_out[key] = self._left_out.get(key, 0) + 1
                return False
            self._last[key] = now
            n = self._left_out.pop(key, 0)
        if n:
            msg += " [%d more like it not logged in the last %.0f s]"
            args = (*args, n, now - last)
        self.logger.log(level, msg, *args, exc_info=exc_info)
        return True

    def warning(self, key: str, msg: str, *args) -> bool:
        return self.log(logging.WARNING, key, msg, *args)

    def exception(self, key: str, msg: str, *args) -> bool:
        """An ERROR line with the current exception's traceback (call it in an ``except`` block)."""
        return self.log(logging.ERROR, key, msg, *args, exc_info=True)
