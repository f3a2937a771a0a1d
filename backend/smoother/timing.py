"""The smoother's named blocks, run under the injected profiler (``nvbm.messages.profiling``).

Unlike FrontEnd and BackEnd, the smoother also reports the wall time of its calls itself
(``SmootherEstimate.update_ms``, ``stats["update_ms"]``, the return of ``maintain()``): the live
node publishes it with each estimate and ``bench/smoother.py`` reads it. :class:`Timed` is the one
place that reads the clock for that, inside the profiler's block of the same name. The estimate
never depends on it.

Blocks: ``smoother_predict`` (``FixedLagSmoother.add_imu``), ``smoother_keyframe``
(``add_nvbm``, without the deferred work it runs first), ``smoother_maintain`` (``maintain``, when
there is deferred work), ``smoother_batch`` (``BatchSmoother.solve``).
"""

from __future__ import annotations

import math
import time
from typing import ContextManager


class Timed:
    """``with Timed(profiler(name)) as tm: ...`` runs the block under the profiler's context and
    leaves its wall time in ``tm.ms`` (milliseconds; NaN until the block ends)."""

    __slots__ = ("_cm", "_t0", "ms")

    def __init__(self, cm: ContextManager):
        self._cm = cm
        self.ms = math.nan

    def __enter__(self) -> Timed:
        self._cm.__enter__()
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc) -> bool | None:
        self.ms = (time.perf_counter() - self._t0) * 1e3
        return self._cm.__exit__(*exc)
