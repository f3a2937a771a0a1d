"""Where a long-running station's memory goes: a periodic dump of its resident size, the C
allocator's totals and the Python heap's largest growths by source line.

Off unless ``NVBM_STATION_MEMTRACE=PATH`` is set in the station's environment (``nvbm up`` passes
its environment to the nodes); ``NVBM_STATION_MEMTRACE_S`` sets the period (default 30 s). Each
period appends one JSON line to ``PATH``:

- ``rss_kb``: ``VmRSS`` of /proc/self/status (what ``bench/soak.py`` samples);
- ``malloc``: glibc's ``mallinfo2()`` in kB -- ``arena`` (heap from brk/sbrk), ``mmap`` (blocks
  mapped on their own: large numpy arrays), ``in_use`` (allocated), ``free`` (held but free:
  fragmentation when it grows). ``None`` off glibc;
- ``py_kb`` / ``py_peak_kb``: what tracemalloc traces (Python objects and numpy data allocated
  through Python's allocators), and ``top``: the 25 source lines whose traced memory grew most
  since the first dump (``[file:line, kB grown, kB now, blocks now]``).

RSS growing while ``py_kb`` and ``malloc.in_use`` stay flat is memory held by native code outside
malloc (Zenoh's own pools) or pages a free left resident; ``malloc.free`` growing is
fragmentation. tracemalloc slows every allocation and costs ~2x the traced bytes itself (its
bookkeeping is not traced, but it is in the RSS), so figures of a traced run are for finding the
source, not for the soak's verdict.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import os
import time
import tracemalloc
from pathlib import Path

ENV_PATH = "NVBM_STATION_MEMTRACE"
ENV_PERIOD = "NVBM_STATION_MEMTRACE_S"
TOP = 25


def rss_kb() -> int | None:
    """This process's ``VmRSS`` (kB), or None where /proc is not there."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


class _MallInfo2(ctypes.Structure):
    _fields_ = [(k, ctypes.c_size_t) for k in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                               "fsmblks", "uordblks", "fordblks", "keepcost")]


def _mallinfo2():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        f = libc.mallinfo2
    except (OSError, AttributeError):  # not glibc, or glibc < 2.33
        return None
    f.restype = _MallInfo2
    return f


_MALLINFO2 = _mallinfo2()


def malloc_kb() -> dict | None:
    """glibc's allocator totals (kB): ``arena``, ``mmap``, ``in_use``, ``free``; None off glibc."""
    if _MALLINFO2 is None:
        return None
    m = _MALLINFO2()
    return {"arena": m.arena // 1024, "mmap": m.hblkhd // 1024, "in_use": (m.uordblks + m.hblkhd) // 1024,
            "free": m.fordblks // 1024}


class MemTrace:
    """Appends a dump to ``path`` when :meth:`tick` finds ``period_s`` passed since the last one."""

    def __init__(self, path: str | Path, period_s: float = 30.0, frames: int = 1):
        self.path = Path(path)
        self.period_s = float(period_s)
        self.t0 = time.monotonic()
        self._next = self.t0
        if not tracemalloc.is_tracing():
            tracemalloc.start(frames)
        self._first: tracemalloc.Snapshot | None = None

    @classmethod
    def from_env(cls, environ=os.environ) -> "MemTrace | None":
        path = environ.get(ENV_PATH)
        if not path:
            return None
        return cls(path, float(environ.get(ENV_PERIOD, "30")))

    def tick(self) -> None:
        now = time.monotonic()
        if now >= self._next:
            self._next = now + self.period_s
            self.dump()

    def stop(self) -> None:
        """A last dump, then tracing off (it would slow the station's final report several times)."""
        self.dump()
        tracemalloc.stop()

    def dump(self) -> None:
        snap = tracemalloc.take_snapshot().filter_traces([tracemalloc.Filter(False, tracemalloc.__file__)])
        if self._first is None:
            self._first = snap
        cur, peak = tracemalloc.get_traced_memory()
        top = []
        for d in snap.compare_to(self._first, "lineno")[:TOP]:
            fr = d.traceback[0]
            top.append([f"{fr.filename}:{fr.lineno}", round(d.size_diff / 1024, 1), round(d.size / 1024, 1), d.count])
        rec = {"t_s": round(time.monotonic() - self.t0, 1), "rss_kb": rss_kb(), "malloc": malloc_kb(),
               "py_kb": cur // 1024, "py_peak_kb": peak // 1024, "top": top}
        with open(self.path, "a") as fh:
            fh.write(json.dumps(rec) + "\n")
