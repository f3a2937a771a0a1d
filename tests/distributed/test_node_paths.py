"""The nodes' latency paths without Zenoh: the filter steps in the subscriber callback, hop stamps, renice."""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from nvbm.messages.keys import Keys
from nvbm.messages.streamclock import ClockConfig
from nvbm.messages.transport import HopLog, Received
from nvbm.messages.wire import decode, encode, imu_batch, track_set


class FakeIO:
    """The parts of :class:`messages.transport.NodeIO` a node uses: publishers collect, callbacks are kept."""

    def __init__(self):
        self.inbox: queue.Queue = queue.Queue()
        self.callbacks: dict[str, object] = {}
        self.sent: dict[str, list] = {}
        self.priorities: dict[str, str | None] = {}

    def publisher(self, stream, key, *, express=True, drop=False, priority=None):
        self.sent[stream] = []
        self.priorities[stream] = priority
        return lambda msg: self.sent[stream].append(decode(encode(msg))) or 0

    def subscribe(self, stream, key, expect=None, callback=None, limits=None):
        self.callbacks[stream] = callback
        self.limits = limits

    def heartbeat(self, *a, **k):
        pass

    def watch_alive(self, callback):
        self.callbacks["alive"] = callback


@pytest.fixture(scope="module")
def steps(square3, closed_loop):
    """(imu sample, tracks at its camera time) of the first 0.8 s of square3, from the offline front end
    fed back by an offline back end (as `nvbm run` has them)."""
    from nvbm.backend.pipeline import BackEnd
    from nvbm.frontend.pipeline import FrontEnd
    from nvbm.messages.recording import open_recording

    rec = open_recording(square3)
    loop = closed_loop(rec, FrontEnd(rec.rig), BackEnd(rec.rig), batch_events=100_000, until_s=0.8)
    return rec, [(sample, o.tracks, t) for sample, t, o in loop if sample is not None]


def _received(stream, msg, recv_ns):
    return Received(stream, msg, recv_ns, 0)


#: the input clock set by the first sample: these tests are about the callbacks' timing, not the boundary
FIRST_SETS_CLOCK = ClockConfig(settle_n=1)


def test_filter_publishes_in_the_callback_as_soon_as_both_inputs_are_in(steps):
    """Each estimate leaves in the callback that brings the second of (sample, tracks) -- in either order,
    with nothing else to wait for -- and the estimates equal the offline BackEnd's on the same inputs."""
    from nvbm.backend.node import BackendNode, BackendNodeOptions
    from nvbm.backend.pipeline import BackEnd

    rec, st = steps
    io = FakeIO()
    node = BackendNode(rec.rig, Keys(), io, BackendNodeOptions(estimators=("tdkf",), clock=FIRST_SETS_CLOCK))
    # (rover_imu, clock_pong: the rover model and the clock sync, callbacks too)
    assert set(io.callbacks) == {"imu", "tracks", "rover_imu", "clock_pong"} and all(io.callbacks.values())  # no inbox on the filter's path
    assert io.priorities["tdkf"] == "interactive_high"
    ref, ref_rows = BackEnd(rec.rig), []
    for j, (s, tr, t) in enumerate(st):
        stamp = 1_000_000_000 + j * 5_000_000
        m_imu, m_tr = imu_batch(s, j + 1, stamp), track_set(tr, t, j + 1, stamp)
        first, second = (("tracks", m_tr), ("imu", m_imu)) if j % 3 == 2 else (("imu", m_imu), ("tracks", m_tr))
        n0 = len(io.sent["tdkf"])
        io.callbacks[first[0]](_received(first[0], first[1], stamp + 100_000))
        assert len(io.sent["tdkf"]) == n0, f"sample {j}: published before both inputs were in"
        io.callbacks[second[0]](_received(second[0], second[1], stamp + 200_000))
        pred = ref.process_imu(s)
        corr = ref.process_tracks(tr)
        row = corr if corr.shape[0] else pred
        if row.shape[0]:
            ref_rows.append(row[-1])
            assert len(io.sent["tdkf"]) == n0 + 1, f"sample {j}: no estimate once both inputs were in"
            assert io.sent["tdkf"][-1].t_s == pytest.approx(t, abs=1e-9)
            assert io.sent["tdkf"][-1].origin_stamp_ns == stamp  # the tracks' stamp: the window close
    assert len(ref_rows) > 100
    got = np.array([m.p_LB for m in io.sent["tdkf"]])
    want = np.array([[r["px"], r["py"], r["pz"]] for r in ref_rows])
    np.testing.assert_allclose(got, want, atol=1e-12)  # the live wiring is the offline runner's
    h = node.hops.summary()["tdkf"]
    assert h["n"] == len(ref_rows)
    assert h["uav_to_rover"]["p50"] == pytest.approx(0.2, abs=1e-9)  # the second input's arrival: +0.2 ms
    assert set(h["inbox"]) == {"p50", "p99", "max"}  # (from the test's made-up receive stamps to this host's clock)
    for k in ("wait", "estimator"):  # stamps taken in path order on this host's clock: ms, not epoch-sized
        assert set(h[k]) == {"p50", "p99", "max"} and 0.0 <= h[k]["p50"] <= h[k]["p99"] <= h[k]["max"] < 1e4, h[k]
    assert h["estimator"]["max"] > 0.0  # its stamps bracket the update, not both taken before it
    assert node.counters["tracks_missing"] == 0


def test_a_sample_without_tracks_publishes_its_prediction_after_hold(steps):
    from nvbm.backend.node import BackendNode, BackendNodeOptions

    rec, st = steps
    io = FakeIO()
    node = BackendNode(rec.rig, Keys(), io,
                       BackendNodeOptions(estimators=("tdkf",), hold_s=0.02, clock=FIRST_SETS_CLOCK))
    for j, (s, tr, t) in enumerate(st[:150]):
        stamp = j * 5_000_000
        io.callbacks["imu"](_received("imu", imu_batch(s, j + 1, stamp), time.time_ns()))
        if j < 149:
            io.callbacks["tracks"](_received("tracks", track_set(tr, t, j + 1, stamp), time.time_ns()))
    n = len(io.sent["tdkf"])
    node.step_filter(time.time_ns())  # within hold_s: still waiting for the tracks
    assert len(io.sent["tdkf"]) == n and node.counters["tracks_missing"] == 0
    node.step_filter(time.time_ns() + 30_000_000)  # past hold_s (the node's loop does this)
    assert len(io.sent["tdkf"]) == n + 1 and node.counters["tracks_missing"] == 1
    assert io.sent["tdkf"][-1].t_s == pytest.approx(st[149][2], abs=1e-9)


def test_hoplog_percentiles_and_names():
    h = HopLog(("a", "b", "c"), {"ab": ("a", "b"), "ac": ("a", "c")}, max_n=100)
    for k in range(200):  # only the newest 100 are kept: k = 100..199
        h.add("x", 0, k * 1_000_000, 2 * k * 1_000_000)
    s = h.summary()["x"]
    assert s["n"] == 100
    assert s["ab"]["p50"] == pytest.approx(149.5) and s["ab"]["max"] == pytest.approx(199.0)
    assert s["ac"]["p99"] == pytest.approx(2 * np.percentile(np.arange(100, 200), 99))
    assert h.summary().get("y") is None
    with pytest.raises(ValueError, match="outside"):
        HopLog(("a",), {"ab": ("a", "b")})


def test_renice_lowers_every_thread_of_the_process():
    """`--nice` (nvbm up's smoother): threads that exist already are lowered too, new ones inherit."""
    code = """
import json, os, threading, time
ev = threading.Event()
t = threading.Thread(target=ev.wait, daemon=True); t.start()
time.sleep(0.05)
from nvbm.scheduling import renice
base = os.getpriority(os.PRIO_PROCESS, 0)
new = renice(3)
late = []
t2 = threading.Thread(target=lambda: late.append(os.getpriority(os.PRIO_PROCESS, threading.get_native_id())))
t2.start(); t2.join()
print(json.dumps({"base": base, "main": new, "old_thread": os.getpriority(os.PRIO_PROCESS, t.native_id),
                  "new_thread": late[0]}))
ev.set()
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout.strip().splitlines()[-1])
    want = min(d["base"] + 3, 19)
    assert d["main"] == want and d["old_thread"] == want and d["new_thread"] == want


def test_front_end_warm_up_reaches_every_stage(square3):
    """The synthetic warm-up input yields NVBMs of every landmark (so the first live window finds the
    compiled kernels loaded) and leaves the node's own front end untouched."""
    from nvbm.frontend.node import FrontendNode, warm_up_data
    from nvbm.frontend.pipeline import FrontEnd
    from nvbm.messages.recording import open_recording

    rig = open_recording(square3).rig
    ev, imu = warm_up_data(rig)
    assert np.all(np.diff(ev["t"]) >= 0) and ev["x"].max() < rig.camera.width and ev["y"].max() < rig.camera.height
    fe = FrontEnd(rig)
    cut = np.searchsorted(ev["t"], imu["t"] + rig.camera_imu.time_offset_s, side="right")
    ids, k = set(), 0
    for j in range(imu.shape[0]):
        fe.process_events(ev[k : cut[j]])
        ids |= set(fe.process_imu(imu[j : j + 1]).nvbms["landmark_id"].tolist())
        k = cut[j]
    assert ids == {lm.id for lm in rig.landmarks}
    node = FrontendNode.__new__(FrontendNode)  # only what warm_up uses
    node.config, node.fe = None, FrontEnd(rig)
    assert node.warm_up() > 0
    assert node.fe.status["events"] == 0 and node.fe.status["imu"] == 0


def test_front_end_warm_up_compiles_every_kernel(square3):
    """After :func:`frontend.node.warm_up`, in a fresh process (nothing compiled by other tests), the
    front end over 1.5 s of the vibrating paper-square -- where the gyro's spectral model is used --
    compiles nothing more: no live window waits on numba (a first vibration stalled ~2 s)."""
    code = (
        "import sys, numba, numpy as np\n"
        "from nvbm.frontend import centroids, clustering, gyro, identify, ltkf, pipeline, transitions\n"
        "from nvbm.frontend.node import warm_up\n"
        "from nvbm.frontend.pipeline import FrontEnd\n"
        "from nvbm.messages.recording import open_recording\n"
        "rec = open_recording(sys.argv[1])\n"
        "assert warm_up(rec.rig) > 0\n"
        "ks = {f'{m.__name__}.{n}': f for m in (centroids, clustering, gyro, identify, ltkf, pipeline, transitions)\n"
        "      for n, f in vars(m).items() if isinstance(f, numba.core.registry.CPUDispatcher)}\n"
        "before = {k: len(f.signatures) for k, f in ks.items()}\n"
        "fe, ev = FrontEnd(rec.rig), np.concatenate(list(rec.events()))\n"
        "imu = rec.imu()[:300]\n"
        "cut = np.searchsorted(ev['t'], imu['t'] + rec.rig.camera_imu.time_offset_s, side='right')\n"
        "modelled, k = 0, 0\n"
        "for j in range(imu.shape[0]):\n"
        "    fe.process_events(ev[k : cut[j]]); fe.process_imu(imu[j : j + 1]); k = cut[j]\n"
        "    modelled += fe._theta is not None and fe._theta._mode is not None\n"
        "print(len(ks), modelled, sorted(k for k, f in ks.items() if len(f.signatures) != before[k]))\n"
    )
    out = subprocess.run([sys.executable, "-c", code, str(square3)], cwd=Path(__file__).resolve().parents[2],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    n, modelled, compiled = out.stdout.strip().split(" ", 2)
    assert int(n) >= 20 and int(modelled) > 0, out.stdout  # the model was reached
    assert compiled == "[]", out.stdout


def test_set_realtime_puts_every_thread_in_sched_rr():
    from nvbm.scheduling import realtime_permitted

    if not realtime_permitted(5):
        pytest.skip("SCHED_RR not permitted here (needs root, CAP_SYS_NICE or RLIMIT_RTPRIO)")
    code = """
import json, os, threading, time
ev = threading.Event()
t = threading.Thread(target=ev.wait, daemon=True); t.start()
time.sleep(0.05)
from nvbm.scheduling import set_realtime
ok = set_realtime(5)
late = []
t2 = threading.Thread(target=lambda: late.append(os.sched_getscheduler(threading.get_native_id())))
t2.start(); t2.join()
print(json.dumps({"ok": ok, "main": os.sched_getscheduler(0), "old_thread": os.sched_getscheduler(t.native_id),
                  "new_thread": late[0], "prio": os.sched_getparam(0).sched_priority, "rr": os.SCHED_RR}))
ev.set()
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout.strip().splitlines()[-1])
    assert d["ok"] and d["main"] == d["rr"] and d["old_thread"] == d["rr"] and d["new_thread"] == d["rr"]
    assert d["prio"] == 5


def test_up_nice_spec():
    from nvbm.flags import UpError
    from nvbm.up import parse_nice

    assert parse_nice(None) is None
    assert parse_nice("smoother=5, play=-2") == {"smoother": 5, "play": -2}
    for bad in ("smoother", "smoother=x", "=3x"):
        with pytest.raises(UpError, match="NODE=INTEGER"):
            parse_nice(bad)


def test_player_waits_for_the_roles_saying_which(caplog):
    """The player's wait says which role it still waits for (a front end's first start compiles for a
    minute), returns True once every role is alive, and False at its timeout."""
    import logging
    import threading

    from nvbm.play import wait_for_roles

    seen = {("backend", "rover"): True}
    stop = threading.Event()
    with caplog.at_level(logging.WARNING, logger="nvbm.play"):
        assert not wait_for_roles(seen, ("frontend", "backend"), 0.3, stop, say_every_s=0.05)
    said = [r.getMessage() for r in caplog.records]
    assert said and all("waiting for frontend " in m for m in said), said
    threading.Timer(0.1, lambda: seen.update({("frontend", "uav"): True})).start()
    assert wait_for_roles(seen, ("frontend", "backend"), 30.0, stop)  # True: the token came, not the timeout


def test_smoother_loop_is_woken_by_the_imu_sample_its_nvbm_waits_for(steps):
    """A smoother-only node: an IMU sample that comes (by callback) while an NVBM waits for its window's
    closing sample wakes the loop through the inbox at once (the loop polls only every 2 ms); one that
    comes with no NVBM waiting does not, and the wake-up itself is ignored by route()."""
    from nvbm.backend.node import _WAKE, BackendNode, BackendNodeOptions
    from nvbm.messages.events import NVBM_DTYPE
    from nvbm.messages.wire import nvbm_batch

    rec, st = steps
    io = FakeIO()
    node = BackendNode(rec.rig, Keys(), io, BackendNodeOptions(estimators=("smoother",), clock=FIRST_SETS_CLOCK))
    assert set(io.callbacks) == {"imu", "nvbm"} and io.callbacks["nvbm"] is None  # NVBMs come by the inbox
    s0, _tr, _t = st[0]
    io.callbacks["imu"](_received("imu", imu_batch(s0, 1, 0), time.time_ns()))
    assert io.inbox.empty() and len(node.slow_imu) == 1  # nothing waited: no wake-up
    nv = np.zeros(1, NVBM_DTYPE)
    nv["t"], nv["landmark_id"], nv["u_px"], nv["v_px"] = float(s0["t"][0]) + 1.0, 1, 320.0, 240.0
    node.route(_received("nvbm", nvbm_batch(nv, 1, 0), time.time_ns()))
    assert len(node.slow_nvbm) == 1
    s1, _tr, _t = st[1]
    io.callbacks["imu"](_received("imu", imu_batch(s1, 2, 0), time.time_ns()))
    assert io.inbox.get_nowait() is _WAKE and io.inbox.empty()
    node.route(_WAKE)  # ignored
    assert len(node.slow_nvbm) == 1 and len(node.slow_imu) == 2


def test_a_hanging_close_ends_only_a_node_process():
    """The close guard: in a node's own process a close that hangs past the timeout ends the process
    with status 0 after the summary is out; in a caller's process (here) it only logs."""
    code = (
        "import sys, time, nvbm.nodes as d\n"
        "d._OWN_PROCESS = sys.argv[1] == 'own'\n"
        "print('{\"summary\": 1}', flush=True)\n"
        "d._exit_if_closing_hangs(0.2)\n"
        "time.sleep(3)  # a close that hangs\n"
        "print('returned', flush=True)\n"
    )
    repo = Path(__file__).resolve().parents[2]
    own = subprocess.run([sys.executable, "-c", code, "own"], cwd=repo, capture_output=True, text=True, timeout=60)
    assert own.returncode == 0 and own.stdout.splitlines() == ['{"summary": 1}'], (own.stdout, own.stderr)
    assert "took over" in own.stderr and "exiting" in own.stderr
    caller = subprocess.run([sys.executable, "-c", code, "caller"], cwd=repo, capture_output=True, text=True,
                            timeout=60)
    assert caller.returncode == 0 and caller.stdout.splitlines()[-1] == "returned", caller.stdout


def test_player_with_a_link_waits_for_the_front_end_across_it():
    """With a link the player also waits for the front end's token seen across the link (its link session
    connected), not only on the UAV's own bus; a player waiting for no front end is left as it is."""
    import threading

    from nvbm.nodes import VIA_LINK, link_waits
    from nvbm.play import PlayOptions, wait_for_roles

    opts = link_waits(PlayOptions(wait_for=("frontend", "backend")))
    assert opts.wait_for == ("frontend", "backend", f"frontend{VIA_LINK}")
    assert link_waits(PlayOptions(wait_for=("backend",))).wait_for == ("backend",)
    seen = {("frontend", "uav"): True, ("backend", "rover"): True}  # the front end seen on the local bus only
    assert not wait_for_roles(seen, opts.wait_for, 0.2, threading.Event())
    seen[(f"frontend{VIA_LINK}", "uav")] = True
    assert wait_for_roles(seen, opts.wait_for, 30.0, threading.Event())


def test_up_priorities_put_the_smoother_where_asked():
    from nvbm.flags import UpError
    from nvbm.scheduling import UP_SMOOTHER_BELOW, up_priorities

    path = {"frontend": 10, "backend": 10, "station": 10}
    assert up_priorities(10) == {**path, "smoother": 10 - UP_SMOOTHER_BELOW}
    assert up_priorities(3) == {"frontend": 3, "backend": 3, "station": 3, "smoother": 1}
    assert up_priorities(10, 20) == {**path, "smoother": 20}  # the smoother first
    assert up_priorities(10, 0) == path  # the smoother in the normal class
    assert up_priorities(0, 20) == {}  # no real-time class at all
    for bad in (-1, 100):
        with pytest.raises(UpError, match="--smoother-realtime"):
            up_priorities(10, bad)


def test_up_refuses_a_bad_smoother_priority_before_starting_anything(tmp_path):
    r = subprocess.run([sys.executable, "-m", "nvbm.cli", "up", "paper-square", "--out", str(tmp_path / "up"),
                        "--smoother-realtime", "150"], capture_output=True, text=True, timeout=60,
                       cwd=Path(__file__).resolve().parents[2])
    assert r.returncode == 2
    assert "--smoother-realtime 150" in r.stderr and "1..99" in r.stderr
    assert not (tmp_path / "up" / "recording").exists()  # nothing simulated, no node started


def test_front_end_does_not_wait_for_answers_while_behind(square3):
    """While the back end answers, a sample waits (up to ``sync_s``) for the answer to the previous one;
    a sample that already waited ``sync_max_lag_s`` in the queue does not (``sync_behind``): behind real
    time, each wait would add to the lag (a back-end restart once left the front end 2 s behind)."""
    from nvbm.frontend.node import FrontendNode
    from nvbm.messages.events import make_imu
    from nvbm.messages.recording import open_recording

    rig = open_recording(square3).rig
    node = FrontendNode(rig, Keys(), FakeIO(), FakeIO(), sync_s=0.002, sync_max_lag_s=0.05, clock=FIRST_SETS_CLOCK)
    g = np.array([[0.0, 0.0, 9.81]])

    def sample(k: int, age_s: float):
        msg = imu_batch(make_imu([0.005 * k], g, np.zeros((1, 3))), k, time.time_ns())
        node.handle(_received("imu", msg, time.time_ns() - int(age_s * 1e9)))

    sample(1, 0.0)
    node._answered_wall = time.monotonic()  # the back end answers (but not yet sample 1)
    sample(2, 0.2)  # 200 ms in the queue: no wait
    assert (node.stats.sync_behind, node.stats.sync_timeouts) == (1, 0)
    node._answered_wall = time.monotonic()
    sample(3, 0.0)  # on time: waits for the answer to sample 2, which does not come
    assert (node.stats.sync_behind, node.stats.sync_timeouts) == (1, 1)
    assert node.stats.imu == 3
