"""Priorities of the nodes: niceness, ``SCHED_RR`` and the plan ``nvbm up`` applies.

Every node takes ``--nice N`` (:func:`renice`, at once) and ``--realtime PRIO`` (``SCHED_RR``,
:func:`set_realtime`, applied by :func:`settle` once the node is built and warmed up). ``nvbm up``
runs the filter's path -- front end, back end (TDKF), station -- at ``SCHED_RR`` :data:`UP_REALTIME`
and the smoother :data:`UP_SMOOTHER_BELOW` lower where it may (root, CAP_SYS_NICE or
RLIMIT_RTPRIO, :func:`realtime_permitted`), else at the normal class with the smoother niced
(:data:`UP_NICE_NO_REALTIME`); its ``comparison.md`` says which.
"""

from __future__ import annotations

import argparse
import logging
import os
import threading

from .flags import UpError, check_realtime

log = logging.getLogger(__name__)


#: ``nvbm up`` runs the filter's path (front end -> back end -> station) ``SCHED_RR`` at this
#: priority where permitted (0: never), the smoother ``UP_SMOOTHER_BELOW`` lower (behind the
#: filter, ahead of every ordinary process): on a shared machine the filter's latency then does not
#: wait for other processes' time slices (bench/latency.py). The player (the sensor's stand-in)
#: keeps the normal class.
UP_REALTIME = 10
UP_REALTIME_NODES = ("frontend", "backend", "station")
UP_SMOOTHER_BELOW = 5

#: Niceness increments of ``nvbm up``'s processes when the filter's path is real-time (none) and
#: when it cannot be (the smoother below the filter's path, at the cost of its own latency).
UP_NICE: dict[str, int] = {}
UP_NICE_NO_REALTIME: dict[str, int] = {"smoother": 5}


def up_priorities(rt: int, smoother_rt: int | None = None) -> dict[str, int]:
    """``{node: SCHED_RR priority}`` of ``nvbm up``'s real-time nodes (``{}`` when ``rt`` is 0): the
    filter's path at ``rt``, the smoother at ``smoother_rt`` (``None``: :data:`UP_SMOOTHER_BELOW`
    below ``rt``, at least 1; 0: the normal class). Below, because a smoother above the filter's
    path delays the TDKF's estimates (compare ``nvbm up --smoother-realtime 15`` with the default)."""
    if smoother_rt is not None and not 0 <= smoother_rt <= 99:
        raise UpError(f"--smoother-realtime {smoother_rt}: expected a SCHED_RR priority 1..99 (0: off)")
    if not rt:
        return {}
    out = {n: rt for n in UP_REALTIME_NODES}
    sm = max(1, rt - UP_SMOOTHER_BELOW) if smoother_rt is None else smoother_rt
    if sm:
        out["smoother"] = sm
    return out


def _thread_ids() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]  # no /proc: the calling thread only


def renice(increment: int) -> int:
    """Add ``increment`` to the niceness of every thread of this process (Linux keeps one per thread;
    threads started later inherit it); returns the main thread's new niceness. Positive: lower CPU
    priority (no privilege needed); negative needs CAP_SYS_NICE (raises :class:`UpError`)."""
    if increment == 0:
        return os.getpriority(os.PRIO_PROCESS, 0)
    try:
        for tid in _thread_ids():
            try:
                os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + increment)
            except ProcessLookupError:
                pass  # a thread that just ended
    except PermissionError:
        raise UpError(f"--nice {increment}: not permitted (a negative increment needs root or CAP_SYS_NICE)") from None
    return os.getpriority(os.PRIO_PROCESS, 0)


def set_realtime(priority: int) -> bool:
    """Put every thread of this process (and those it starts later, which inherit it) in the
    round-robin real-time class (``SCHED_RR``) at ``priority`` (1-99): they then run as soon as they
    wake, ahead of every ordinary process. Needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO of at least
    ``priority``; returns False (threads unchanged) where it is not permitted or not supported."""
    if not 1 <= priority <= 99:
        raise UpError(f"--realtime {priority}: expected a SCHED_RR priority 1..99 (0: off)")
    if not hasattr(os, "sched_setscheduler"):
        return False
    param = os.sched_param(priority)
    done = []
    try:
        for tid in _thread_ids():
            try:
                os.sched_setscheduler(tid, os.SCHED_RR, param)
                done.append(tid)
            except ProcessLookupError:
                pass
    except (PermissionError, OSError):
        for tid in done:  # all or nothing
            try:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass
        return False
    return True


def realtime_permitted(priority: int) -> bool:
    """Whether this process may use ``SCHED_RR`` at ``priority`` (tried on a short-lived thread)."""
    if not hasattr(os, "sched_setscheduler"):
        return False
    ok: list[bool] = []

    def probe() -> None:  # pid 0 = the calling thread only: the probe thread, which then ends
        try:
            os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(priority))
            ok.append(True)
        except (PermissionError, OSError):
            ok.append(False)

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return bool(ok and ok[0])


_REALTIME_PENDING = [0]  # the --realtime priority :func:`settle` applies (0: none)


def prioritised(fn):
    """Wrap a subcommand's ``func(args)``: first :func:`renice` by ``args.nice``; ``args.realtime``
    is applied by :func:`settle` once the node is built (its start-up -- imports, warm-up -- at the
    normal priority: a second of real-time compute on one core would trip the kernel's real-time
    throttling, a 50 ms stall of every real-time thread there)."""

    def run(a: argparse.Namespace) -> int:
        check_realtime("--realtime", getattr(a, "realtime", 0) or 0)
        if getattr(a, "nice", 0):
            renice(a.nice)
        _REALTIME_PENDING[0] = getattr(a, "realtime", 0) or 0
        return fn(a)

    return run


def settle() -> None:
    """Call once the node is built, before announcing it: collect, then freeze what exists
    (modules, the node's set-up) out of the cyclic garbage collector -- its first full pass over a
    freshly imported process is one latency spike early in every run -- and apply ``--realtime``
    (a warning, not an error, where it is not permitted)."""
    import gc

    gc.collect()
    gc.freeze()
    prio, _REALTIME_PENDING[0] = _REALTIME_PENDING[0], 0
    if prio and not set_realtime(prio):
        log.warning("--realtime %d: not permitted here (needs root, CAP_SYS_NICE or RLIMIT_RTPRIO); "
                    "running at the normal priority", prio)
