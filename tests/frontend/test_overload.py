"""The live front end's overload shedding (issue 19, item 3), in-process and without Zenoh.

The controller is driven by a seeded synthetic load (a queue simulated in virtual time: packets
arrive at a rate, the node serves them at a cost per packet that the shed level lowers), so the
figures are counts of a deterministic simulation, never of this host's speed. The node's own
inbox logic (:meth:`FrontendNode._watch_inbox`) runs on hand-made queues with a stand-in for the
front end that has ``set_shed_level`` and the region-of-interest counters.
"""

from __future__ import annotations

import queue
import time
from collections import deque

import numpy as np
import pytest

from nvbm.frontend.node import FrontendNode, ShedConfig, ShedController
from nvbm.messages.events import make_events, make_imu
from nvbm.messages.keys import Keys
from nvbm.messages.transport import Received
from nvbm.messages.wire import decode, encode, event_packet, imu_batch
from nvbm.sim.scenarios import get_scenario


def simulate(ctl: ShedController, phases, seed: int = 0, dt: float = 1e-3, cost_s: float = 0.01,
             level_cost=(1.0, 0.8, 0.6, 0.6)):
    """A single-server queue in virtual time. ``phases``: (duration s, arrival rate in packets/s); the
    server takes ``cost_s * level_cost[level]`` s a packet (capacity 1/cost_s at level 0). Returns the
    per-step (time, level, age of the oldest queued packet, depth) and the packets shed and served."""
    rng = np.random.default_rng(seed)
    q: deque[float] = deque()
    t, busy_until = 0.0, 0.0
    shed = served = 0
    rows = []
    for duration, rate in phases:
        t_end = t + duration
        while t < t_end:
            for _ in range(rng.poisson(rate * dt)):
                q.append(t)
            age = t - q[0] if q else 0.0
            ctl.update(t, age)
            for _ in range(ctl.to_drop([t - b for b in q])):
                q.popleft()
                shed += 1
            if t >= busy_until and q:
                q.popleft()
                served += 1
                busy_until = t + cost_s * level_cost[ctl.level]
            rows.append((t, ctl.level, t - q[0] if q else 0.0, len(q)))
            t += dt
    return np.array(rows), shed, served


def test_twice_the_capacity_raises_the_level_sheds_and_recovers_when_the_load_drops():
    ctl = ShedController(FAST)
    cap = 100.0  # packets/s at level 0 (cost 10 ms)
    rows, shed, served = simulate(ctl, [(1.0, 0.5 * cap), (4.0, 2.0 * cap), (6.0, 0.5 * cap)])
    t, level, age, depth = rows.T
    calm = t < 1.0
    over = (t >= 1.0) & (t < 5.0)
    after = t >= 5.0
    assert level[calm].max() == 0  # half the capacity: nothing shed
    assert level[over].max() == 3  # 2x: levels 1 and 2 (cost x0.8, x0.6) are not enough, packets go
    assert shed > 0 and ctl.level_max == 3
    # never behind real time: the oldest queued packet is at most max_age_s old (+ one step), the
    # queue bounded by what arrives in that time
    assert age.max() <= FAST.max_age_s + 2e-3
    assert depth[over].max() <= 2.0 * cap * FAST.max_age_s * 1.5
    # past the first second of overload the level's drops hold the age near behind_s
    settled = over & (t >= 2.0)
    assert age[settled].max() <= FAST.behind_s + 0.02
    # the load drops: one level down per down_s of caught-up inbox, back to 0
    assert level[-1] == 0 and level[after & (t > 10.0)].max() == 0
    assert ctl.changes >= 6  # 0 -> 3 and back down
    assert sum(ctl.time_at) == pytest.approx(t[-1], abs=1e-6)


def test_the_level_holds_between_the_thresholds_and_a_short_spike_does_not_raise_it():
    c = ShedConfig(behind_s=0.1, clear_s=0.02, up_s=0.2, down_s=1.0)
    ctl = ShedController(c)
    t = np.arange(0.0, 0.5, 0.01)
    for ti in t:  # a 150 ms spike of age 0.3 s: shorter than up_s
        ctl.update(ti, 0.3 if 0.1 <= ti < 0.25 else 0.0)
    assert ctl.level == 0 and ctl.changes == 0
    for ti in np.arange(0.5, 1.0, 0.01):
        ctl.update(ti, 0.3)
    assert ctl.level == 2  # 0.5 s behind: two steps of up_s
    for ti in np.arange(1.0, 5.0, 0.01):  # between clear_s and behind_s: hold
        ctl.update(ti, 0.05)
    assert ctl.level == 2
    for ti in np.arange(5.0, 6.5, 0.01):  # caught up 1.5 s: one step down (down_s = 1 s)
        ctl.update(ti, 0.0)
    assert ctl.level == 1


def test_without_set_shed_level_the_level_goes_straight_to_dropping_packets():
    ctl = ShedController(FAST, soft=False)
    rows, shed, _ = simulate(ctl, [(2.0, 200.0), (3.0, 20.0)], level_cost=(1.0, 1.0, 1.0, 1.0))
    assert set(np.unique(rows[:, 1]).astype(int)) == {0, 3}
    assert shed > 0 and rows[-1, 1] == 0


def test_a_drop_jumps_to_now_keeping_the_newest_packet():
    ctl = ShedController(ShedConfig(behind_s=0.1, clear_s=0.02, max_age_s=0.5))
    assert ctl.to_drop([0.3, 0.2, 0.05]) == 0  # level 0: only past max_age_s
    assert ctl.to_drop([0.6, 0.3, 0.05, 0.01, 0.005]) == 3  # down to clear_s: a contiguous stretch is left
    assert ctl.to_drop([0.9]) == 0 and ctl.to_drop([0.9, 0.8]) == 1  # the newest is always processed
    ctl.level = 3
    assert ctl.to_drop([0.15, 0.12, 0.03, 0.015]) == 3 and ctl.to_drop([0.09, 0.05]) == 0


def test_disabled_sheds_nothing_but_still_measures():
    ctl = ShedController(ShedConfig(enabled=False))
    rows, shed, _ = simulate(ctl, [(1.0, 300.0)])
    assert shed == 0 and rows[:, 1].max() == 0 and rows[:, 2].max() > 0.5


@pytest.mark.parametrize("bad", [dict(behind_s=0.0), dict(clear_s=0.3), dict(max_age_s=0.05), dict(up_s=np.nan)])
def test_bad_shed_config_is_refused_naming_the_field(bad):
    with pytest.raises(ValueError, match="ShedConfig"):
        ShedConfig(**bad)


# ----------------------------------------------------------------------------- the node's inbox logic


class FakeIO:
    """The parts of :class:`NodeIO` the node uses: publishers collect what they send."""

    def __init__(self):
        self.inbox: queue.Queue = queue.Queue()
        self.sent: dict[str, list] = {}

    def publisher(self, stream, key, *, express=True, drop=False, priority=None):
        self.sent[stream] = []
        return lambda msg: self.sent[stream].append(decode(encode(msg))) or 0

    def subscribe(self, *a, **k):
        pass

    def heartbeat(self, *a, **k):
        pass

    def watch_alive(self, callback):
        pass


class SheddingFrontEnd:
    """Stands in for a front end with region-of-interest gating: records the levels it is told."""

    def __init__(self, fe):
        self._fe = fe
        self.levels: list[int] = []
        self.roi = {"events_in": 0, "events_kept": 0, "full_frame_windows": 0, "gated_windows": 0,
                    "shed_windows": 0}

    def set_shed_level(self, level: int) -> None:
        self.levels.append(level)

    @property
    def status(self):
        return {**self._fe.status, "roi": dict(self.roi)}

    def __getattr__(self, k):
        return getattr(self._fe, k)


#: The thresholds these tests were written for (quicker than the node's defaults, so that a test takes seconds).
FAST = ShedConfig(behind_s=0.1, clear_s=0.02, up_s=0.2, down_s=1.0, max_age_s=0.5)


class _WithoutShedding:
    """A front end as it was before region-of-interest gating: everything but ``set_shed_level``."""

    def __init__(self, fe):
        self._fe = fe

    def __getattr__(self, name):
        if name == "set_shed_level":
            raise AttributeError(name)
        return getattr(self._fe, name)


def _node(shedding_fe: bool = True) -> FrontendNode:
    node = FrontendNode(get_scenario("paper-square").rig, Keys(), FakeIO(), FakeIO(), sync_s=0.0, shed=FAST)
    if shedding_fe:
        node.fe = SheddingFrontEnd(node.fe)
        node.shed.soft = True
    return node


def _packet(seq: int, born_ns: int, n: int = 10, imu_seq: int = 0) -> Received:
    ev = make_events(np.linspace(0.001 * seq, 0.001 * seq + 5e-4, n), np.full(n, 10), np.full(n, 20), np.ones(n))
    return Received("events", event_packet(ev, seq, born_ns, imu_seq=imu_seq), born_ns, 13 * n)


def _imu(seq: int, born_ns: int, events_seq: int) -> Received:
    s = make_imu([0.005 * seq], np.array([[0.0, 0.0, 9.81]]), np.zeros((1, 3)))
    return Received("imu", imu_batch(s, seq, born_ns, events_seq=events_seq), born_ns, 100)


def test_node_raises_the_front_ends_level_drops_old_packets_and_counts_them():
    node = _node()
    c = node.shed.config
    t0 = time.time_ns()
    q = {"events": deque(), "imu": deque()}
    # a backlog whose oldest packet is always 0.3 s old (behind_s 0.1 s, max_age_s 0.5 s)
    step = int(0.05e9)
    at3 = 0  # steps at level 3
    for k in range(16):  # 0.75 s: a level up every up_s (0.2 s) behind
        now = t0 + k * step
        q["events"].extend([_packet(2 * k + 1, now - int(0.3e9)), _packet(2 * k + 2, now)])
        node._watch_inbox(q, now)
        at3 += node.shed.level == 3
        while q["events"]:
            node._done["events"] = q["events"].popleft().msg.seq  # served, as the loop would
    # levels 1, 2 told to the front end, then 3: packets older than behind_s dropped, counted
    assert node.fe.levels == [1, 2]
    assert node.shed.level == 3
    cnt = node.counters()
    assert cnt["shed.level"] == 3 and cnt["shed.level_max"] == 3
    assert cnt["shed.packets"] >= 1 and cnt["shed.events"] == 10 * cnt["shed.packets"]
    assert at3 >= 3 and cnt["shed.packets"] == at3  # the old one of each pair at level 3, never the newest
    assert cnt["inbox.age_ms"] == pytest.approx(300.0, abs=1.0) and cnt["inbox.depth"] == 2  # measured before the drop
    assert cnt["inbox.age_ms_max"] >= 299.0
    assert node._done["events"] == 32  # what waited for the dropped packets goes on
    # the front end's own shed counters reach the heartbeat's
    node.fe.roi.update(shed_windows=7, events_in=1000, events_kept=100)
    assert node.counters()["shed.windows"] == 7 and node.counters()["shed.roi_events_kept"] == 100
    # caught up: down one level per down_s, the front end told each time
    now = t0 + 16 * step
    q["events"].clear()
    for k in range(int(3.5 * c.down_s / 0.05) + 1):
        node._watch_inbox(q, now + k * step)
    assert node.shed.level == 0 and node.fe.levels == [1, 2, 1, 0]


def test_at_level_3_an_imu_sample_does_not_wait_behind_its_event_backlog():
    node = _node()
    node.shed.level = 1  # levels 1 and 2 shed inside the front end: the sample waits for its packets
    now = time.time_ns()
    old = now - int(2 * node.shed.config.behind_s * 1e9)
    q = {"events": deque([_packet(1, old), _packet(2, old)]), "imu": deque([_imu(1, old, 2)])}
    node._watch_inbox(q, now)
    assert len(q["events"]) == 2 and node.stats.shed_packets == 0
    node = _node()
    node.shed.level = 3
    now = time.time_ns()
    old = now - int(2 * node.shed.config.behind_s * 1e9)
    q = {"events": deque([_packet(1, old), _packet(2, old), _packet(3, now)]), "imu": deque([_imu(1, old, 2)])}
    node._watch_inbox(q, now)
    # the two packets the sample waits for are shed; the newer one, not waited for, stays
    assert [r.msg.seq for r in q["events"]] == [3]
    assert node.stats.shed_packets == 2 and node._done["events"] == 2
    nxt = node._next_in_order(q, node._done, {"events": "imu", "imu": "events"}, now, 0.05)
    assert nxt.stream == "imu"
    # at level 0 (not shedding) the same sample waits for its packets
    node = _node()
    q = {"events": deque([_packet(1, old)]), "imu": deque([_imu(1, old, 1)])}
    node._watch_inbox(q, now)
    assert len(q["events"]) == 1 and node.stats.shed_packets == 0


def test_node_without_a_shedding_front_end_skips_to_dropping_packets():
    node = _node(shedding_fe=False)
    node.fe = _WithoutShedding(node.fe)  # a front end without region-of-interest shedding
    node.shed.soft = False  # what the node sets up for such a front end
    assert not callable(getattr(node.fe, "set_shed_level", None))
    now = time.time_ns()
    q = {"events": deque(), "imu": deque()}
    for k in range(8):
        q["events"].append(_packet(k + 1, now + k * int(0.05e9) - int(0.2e9)))
        node._watch_inbox(q, now + k * int(0.05e9))
    assert node.shed.level == 3 and node.stats.shed_packets >= 1


def test_loop_under_a_flood_keeps_the_inbox_bounded_and_the_tracks_coming():
    """The real loop (run) and front end, the inbox filled by a thread at several times what the node
    processed in a calibration phase (count-based: what it took per second, not an absolute rate)."""
    import threading

    node = FrontendNode(get_scenario("paper-square").rig, Keys(), FakeIO(), FakeIO(), sync_s=0.0, shed=FAST)
    rng = np.random.default_rng(3)
    w, h = node.rig.camera.width, node.rig.camera.height

    def base_events(n: int) -> np.ndarray:  # uniformly random events over the sensor in [0, 5 ms)
        t = np.sort(rng.uniform(0.0, 0.005, n))
        return make_events(t, rng.integers(0, w, n), rng.integers(0, h, n), rng.integers(0, 2, n))

    def shifted(base: np.ndarray, k: int) -> np.ndarray:  # the packet before IMU sample k
        ev = base.copy()
        ev["t"] += 0.005 * (k - 1)
        return ev

    # calibration: how many events a second this front end takes on such packets (median of 5, after one)
    n_cal = 20_000
    base = base_events(n_cal)
    dts = []
    for k in range(1, 7):
        ev = shifted(base, k)
        t_c = time.perf_counter()
        node.fe.process_events(ev)
        node.fe.process_imu(make_imu([0.005 * k], np.array([[0.0, 0.0, 9.81]]), np.zeros((1, 3))))
        dts.append(time.perf_counter() - t_c)
    cap_evs = n_cal / float(np.median(dts[1:]))
    node.fe = type(node.fe)(node.rig, node.config)
    # the flood: 200 packets a second (one per IMU sample), together 3x the capacity
    n_pk = int(np.clip(3.0 * cap_evs / 200.0, 1000, 250_000))
    base = base_events(n_pk)
    n_imu = 600  # 3 s of data at real time
    stop = threading.Event()
    inbox = node.local.inbox
    runner = threading.Thread(target=node.run, args=(stop,), daemon=True)
    runner.start()
    sent_imu = 0
    try:
        t_wall = time.perf_counter()
        for k in range(1, n_imu + 1):
            now = time.time_ns()
            inbox.put(Received("events", event_packet(shifted(base, k), k, now, imu_seq=k - 1), now, 13 * n_pk))
            inbox.put(_imu(k, now, k))
            sent_imu += 1
            delay = t_wall + 0.005 * k - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        t_end = time.monotonic() + 10.0
        while node.stats.imu < sent_imu and time.monotonic() < t_end:
            time.sleep(0.01)
    finally:
        stop.set()
        runner.join(10.0)
    cnt = node.counters()
    assert cnt["shed.packets"] > 0 and cnt["shed.events"] > 0
    assert cnt["shed.level_max"] >= 1
    # the IMU and the tracks kept flowing: every sample processed, a track set for each
    assert node.stats.imu == sent_imu and len(node.link.sent["tracks"]) == sent_imu
    # bounded: what arrives in max_age_s (+ 0.1 s of slack: 400 messages a second), where a queue that
    # grew at 2/3 of the arrivals would reach ~800 by the end
    assert cnt["inbox.depth_max"] <= 400 * (node.shed.config.max_age_s + 0.1) + 20 < 2 * n_imu * 2 / 3
    print(f"capacity {cap_evs / 1e6:.2f} Mev/s, flood {n_pk * 200 / 1e6:.2f} Mev/s; {cnt}")
