"""Per-block execution time, measured by the runner around the pure algorithm objects."""

from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Iterator

import numpy as np


class BlockTimer:
    """Collects wall-clock durations per named block; ``timer.block(name)`` is a context manager."""

    def __init__(self) -> None:
        self.samples: dict[str, list[float]] = {}

    @contextmanager
    def block(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.samples.setdefault(name, []).append(time.perf_counter() - t0)

    def summary_ms(self) -> dict[str, dict[str, float]]:
        """Per block: calls, mean and p99 in milliseconds."""
        out = {}
        for name, s in self.samples.items():
            a = np.asarray(s) * 1e3
            out[name] = {"calls": int(a.size), "mean_ms": float(a.mean()), "p99_ms": float(np.percentile(a, 99))}
        return out
