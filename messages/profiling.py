"""The profiler hook of the pure algorithm objects (FrontEnd, BackEnd): ``profiler(name)`` returns a
context manager around the named block (``nvbm.profiling.BlockTimer.block`` in the runner)."""

from __future__ import annotations

from contextlib import nullcontext
from typing import Callable, ContextManager

Profiler = Callable[[str], ContextManager]

_NULL_CONTEXT = nullcontext()  # reusable, and reentrant


def no_profile(_name: str) -> ContextManager:
    """The default profiler: measures nothing (no allocation per block)."""
    return _NULL_CONTEXT
