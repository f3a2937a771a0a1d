"""The fixed-lag smoother's Bayes tree kept in time order, so that marginalising a block is cheap.

Keys are stamped with the start of their ``marginalise_every_s`` block (:func:`block_stamp`), so
that iSAM2 marginalises a block of keyframes at a time. iSAM2 marginalises a block cheaply only
when the block's variables are leaves of the Bayes tree -- nothing that stays in the window is
eliminated before them, nor in a clique with them. A keyframe's own update orders the
re-eliminated top by CCOLAMD with only "the keys of the new factors last", which may put a
keyframe before an older block's, or (at a landmark-memory segment switch, the previous segment's
landmarks no longer being in new factors) those landmarks before the keyframes that saw them; and
a marginalisation re-orders what it re-eliminates with only "marginalised keys first". The
marginalisation of such a block a lag later then re-eliminates the whole window in an order that
leaves the next such block as bad. So after every keyframe :func:`order_recent` re-eliminates the
top of the tree in time order (:func:`time_level`), and :func:`order_all` the whole window when the
order was lost (after the warm-up hands its graph to iSAM2, or when a marginalisation
re-eliminated most of the window). The effect is measured by ``bench/smoother.py`` (the deferred
part's p99) and tested by iSAM2's re-eliminated counts
(``tests/backend/test_smoother.py::test_marginalisation_leaves_the_next_keyframe_cheap``).
"""

from __future__ import annotations

import bisect
import math

import gtsam
from gtsam.symbol_shorthand import B, V, X


def block_stamp(t: float, block_s: float) -> float:
    """The window stamp of a key made at ``t``: the start of its ``block_s`` block (``t`` for 0)."""
    return math.floor(t / block_s + 1e-6) * block_s if block_s > 0 else t  # (1e-6: 0.3 / 0.1 is 2.9999999999999996)


def time_level(key: int, stamp: float) -> tuple[float, float]:
    """Where ``key`` (stamped ``stamp``) goes in a time-ordered elimination: by stamp, then a
    keyframe's variables by keyframe index, landmarks after the keyframes of their stamp.
    (GTSAM symbol keys carry their letter in the top byte and their index below it.)"""
    return stamp, (math.inf if key >> 56 == ord("l") else float(key & 0xFFFFFFFFFFFFFF))


def order_recent(smoother: gtsam.IncrementalFixedLagSmoother, k: int, current_keys: list[int],
                 previous_keys: list[int] | None, marked: set, stamps: dict) -> None:
    """Re-eliminate the newest two keyframes (``k - 1``, ``k``), the current landmarks
    (``current_keys``) and ``marked`` (what a marginalisation re-ordered its own way), with the tree
    above them, in time order: by stamp (block), within a block the keyframes in order and then
    the landmarks last seen in it, the current landmarks last (iSAM2 ordering constraint groups).
    In a tree kept so, that is its top: ~26 variables. ``previous_keys``: at the first keyframe of
    a landmark-memory segment, the previous segment's landmarks, re-eliminated too.

    What is left: at start-up, while the warm-up's relinearisations settle, a keyframe's update
    can re-order a deep part of the tree; the marginalisation then finds the order lost and the
    whole window is re-ordered (:func:`order_all`, ``stats["reorders"]``).

    The group numbers are ranks among the marked keys' levels (:func:`time_level`) -- iSAM2 passes
    them to CCOLAMD as they are, which needs each below the number of variables re-eliminated --
    and any other key re-eliminated with them gets the rank of the nearest level below its own
    (0, the default, below them all). ``stamps``: the smoother's key timestamps.
    """
    current = set(current_keys)
    marked = set(marked) | current | {X(k), V(k), B(k), X(k - 1), V(k - 1), B(k - 1)}
    if previous_keys is not None:  # the previous segment's landmarks, last re-eliminated at its end
        marked |= set(previous_keys)
    level = time_level
    marked = [key for key in marked if key in stamps]
    levels = sorted({level(key, stamps[key]) for key in marked if key not in current})
    top = len(levels) + 1
    groups = gtsam.KeyGroupMap()
    s_min = levels[0][0] if levels else math.inf
    for key, st in stamps.items():  # 0 (by default): older than every marked key; 1..: the marked keys' levels
        if key in current:
            groups.insert2(key, top)
        elif st >= s_min:
            g = bisect.bisect_right(levels, level(key, st))
            if g:
                groups.insert2(key, g)
    reeliminate(smoother, groups, marked)


def order_all(smoother: gtsam.IncrementalFixedLagSmoother, current_keys: list[int], stamps: dict) -> None:
    """Re-eliminate the whole window in time order (as :func:`order_recent`, all keys marked;
    ``current_keys`` last): after the warm-up's graph is handed to iSAM2, and as the fallback when
    a marginalisation found the order lost (``stats["reorders"]``)."""
    current = set(current_keys)
    level = time_level
    rank = {v: i for i, v in enumerate(sorted({level(key, st) for key, st in stamps.items()}))}
    groups = gtsam.KeyGroupMap()
    for key, st in stamps.items():  # every key re-eliminated: GTSAM's batch path, which compacts the groups
        groups.insert2(key, len(rank) if key in current else rank[level(key, st)])
    reeliminate(smoother, groups, stamps)


def reeliminate(smoother: gtsam.IncrementalFixedLagSmoother, groups: gtsam.KeyGroupMap, keys) -> None:
    """Re-eliminate ``keys`` (and the tree above them) under the ordering constraint ``groups``.
    ``getISAM2()`` is the smoother's own iSAM2 (a reference); an update without factors leaves
    the fixed-lag bookkeeping (timestamps, factor slots) as it was."""
    reelim = gtsam.KeyList()
    for key in keys:
        reelim.push_back(key)
    smoother.getISAM2().update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [], groups, None, reelim)
