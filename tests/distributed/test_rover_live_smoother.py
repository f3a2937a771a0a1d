"""The live fixed-lag smoother on a driving rover (issue 17; backend/rover_node.py).

Node level, without Zenoh and deterministic: a smoother-only :class:`BackendNode` (as ``nvbm up`` runs
it) fed through its subscriber callbacks in time order with a 4 s ``rover-drive`` recording's UAV IMU,
rover IMU and NVBM windows made from the simulator's true projections with 0.1 px of seeded noise; the
node's wall clock is the data's (``rover_node.time`` replaced). Its keyframe estimates are compared with
the offline fixed-lag smoother (``FixedLagSmoother(rig, rover=RoverMotion(...))``, as ``nvbm run``
builds it) on the same windows, and with the node under ``--rover-model static``. Then the rover IMU
stops for 0.8 s mid-run: heartbeat state, the static fallback (no crash, finite, bounded), the IMU model
back with a fresh smoother. Then the rover IMU arriving late: the keyframes wait for it.

Across processes: ``nvbm up rover-drive`` with both estimators: the live smoother's error within a stated
factor of the offline one (the same command's offline run), and the smoother process's heartbeat says
``imu``.
"""

from __future__ import annotations

import json
import queue
import time as _time
from pathlib import Path

import numpy as np
import pytest

from nvbm.messages.events import NVBM_DTYPE
from nvbm.messages.keys import Keys
from nvbm.messages.recording import open_recording
from nvbm.messages.streamclock import ClockConfig
from nvbm.messages.transport import Received
from nvbm.messages.wire import decode, encode, imu_batch, nvbm_batch, rover_imu_batch

T_FROM_S = 1.0  # errors after the first second (the reports' convention)


@pytest.fixture(scope="module")
def drive4(tmp_path_factory) -> Path:
    """4 s of rover-drive (seed 0): the rover at up to 1.5 m/s turning at 30-40 deg/s, its IMU at 200 Hz."""
    from nvbm.sim.generate import run_sim

    return Path(run_sim("rover-drive", tmp_path_factory.mktemp("rec") / "drive4", seed=0, duration_s=4.0,
                        fmt="npz", progress=False))


class FakeIO:
    """The parts of NodeIO a node uses: publishers collect, callbacks are kept, heartbeats recorded."""

    def __init__(self):
        self.inbox: queue.Queue = queue.Queue()
        self.callbacks: dict = {}
        self.sent: dict[str, list] = {}
        self.beats: list = []

    def publisher(self, stream, key, *, express=True, drop=False, priority=None):
        self.sent[stream] = []
        return lambda msg: self.sent[stream].append(decode(encode(msg))) or 0

    def subscribe(self, stream, key, expect=None, callback=None, limits=None):
        self.callbacks[stream] = callback

    def heartbeat(self, state, t_s, counters):
        self.beats.append((t_s, dict(counters)))


class DataClock:
    """The node's wall clocks at the data's time (``time`` of ``rover_node``: arrival, staleness)."""

    def __init__(self):
        self.s = 0.0

    def monotonic(self):
        return self.s

    def time(self):
        return 1e9 + self.s

    def time_ns(self):
        return int(round((1e9 + self.s) * 1e9))

    perf_counter = staticmethod(_time.perf_counter)


def _windows(rec_dir: Path, seed: int = 0, every: int = 10, sigma_px: float = 0.1) -> list[np.ndarray]:
    """NVBM windows every 10 ms from the true projections (1 kHz) plus seeded noise."""
    z = np.load(rec_dir / "truth_projections.npz")
    rng = np.random.default_rng(seed)
    out = []
    for k in range(every, z["t"].shape[0], every):
        vis = z["visible"][k]
        n = int(vis.sum())
        rows = np.zeros(n, NVBM_DTYPE)
        rows["t"], rows["window_s"] = z["t"][k], 0.01
        rows["landmark_id"] = z["landmark_ids"][vis]
        rows["u_px"] = z["u"][k][vis] + rng.normal(0.0, sigma_px, n)
        rows["v_px"] = z["v"][k][vis] + rng.normal(0.0, sigma_px, n)
        out.append(rows)
    return out


def _events(rec, wins, *, rover_gap=None, rover_lag_s=0.0):
    """(camera time, kind, index) in arrival order: 0 UAV IMU, 1 rover IMU, 2 NVBM window (just after its close)."""
    rig = rec.rig
    off, roff = rig.camera_imu.time_offset_s, rig.rover_imu.time_offset_s
    ev = [(float(t) + off, 0, j) for j, t in enumerate(rec.imu()["t"])]
    for j, t in enumerate(rec.rover_imu()["t"]):
        tc = float(t) + roff
        if rover_gap is None or not (rover_gap[0] <= tc < rover_gap[1]):
            ev.append((tc + rover_lag_s, 1, j))
    ev += [(float(w["t"][0]) + 1e-4, 2, j) for j, w in enumerate(wins)]
    ev.sort()
    return ev


def feed(rec_dir: Path, monkeypatch, *, rover_model=None, rover_gap=None, rover_lag_s=0.0, beat_every_s=0.1,
         rover_clock_ahead_s=0.0):
    """A smoother-only node fed the recording in arrival order; (node, io, [(t, smoother model, state)]).
    ``rover_clock_ahead_s``: the rover computer's clock ahead of the UAV's by this (its IMU's stamps shifted),
    the node's rover model given the clock-sync estimate of it (``clock_UAV - clock_rover``)."""
    from nvbm.backend import rover_node
    from nvbm.backend.node import BackendNode, BackendNodeOptions

    rec = open_recording(rec_dir)
    clock = DataClock()
    monkeypatch.setattr(rover_node, "time", clock)
    io = FakeIO()
    node = BackendNode(rec.rig, Keys(), io, BackendNodeOptions(estimators=("smoother",), rover_model=rover_model,
                                                               clock=ClockConfig(settle_n=1)))
    imu, rimu, wins = rec.imu(), rec.rover_imu().copy(), _windows(rec_dir)
    rimu["t"] += rover_clock_ahead_s
    if node.rover is not None:
        node.rover.set_clock_offset(-rover_clock_ahead_s)  # (what _on_pong hands it)
    states, last_beat = [], -np.inf
    for t, kind, j in _events(rec, wins, rover_gap=rover_gap, rover_lag_s=rover_lag_s):
        clock.s = t
        ns = clock.time_ns()
        if kind == 0:
            io.callbacks["imu"](Received("imu", imu_batch(imu[j : j + 1], j + 1, ns), ns, 0))
        elif kind == 1 and "rover_imu" in io.callbacks:
            io.callbacks["rover_imu"](Received("rover_imu", rover_imu_batch(rimu[j : j + 1], j + 1, ns), ns, 0))
        elif kind == 2:
            node.route(Received("nvbm", nvbm_batch(wins[j], j + 1, ns), ns, 0))
        if node.rover is not None:  # (the loop's staleness check)
            node._rover_changed(node.rover.check(clock.s))
        node.step_smoother(ns, budget=10)
        if node._beat_now or t - last_beat >= beat_every_s:  # (the loop's heartbeat: at once on a change)
            node._beat_now, last_beat = False, t
            io.heartbeat("running", t, node.all_counters())
        if kind == 2 and node.sm_rover is not None:
            states.append((t, node.sm_rover.model, node.rover.state))
    return node, io, states


def _errors(rec_dir: Path, t: np.ndarray, p: np.ndarray) -> np.ndarray:
    from nvbm.evaluation.metrics import PoseInterpolator

    _R, pg = PoseInterpolator.from_poses(open_recording(rec_dir).groundtruth())(t)
    return np.linalg.norm(p - pg, axis=1)


def _live_errors(rec_dir, io):
    msgs = io.sent["smoother"]
    t = np.array([m.t_s for m in msgs])
    return t, _errors(rec_dir, t, np.array([m.p_LB for m in msgs]))


@pytest.fixture(scope="module")
def offline_error(drive4):
    """The offline fixed-lag smoother (``nvbm run``'s construction) on the same windows: (t, |e|)."""
    from nvbm.backend.rover import RoverMotion
    from nvbm.backend.smoother import FixedLagSmoother
    from nvbm.messages.camera import undistort_pixels

    rec = open_recording(drive4)
    rig = rec.rig
    sm = FixedLagSmoother(rig, rover=RoverMotion(rec.rover_imu(), rig.rover_imu, gravity=rig.imu.gravity))
    imu, wins, out = rec.imu(), _windows(drive4), []
    for t, kind, j in _events(rec, wins):
        if kind == 0:
            s = imu[j]
            sm.add_imu(t, np.array([s["ax"], s["ay"], s["az"]]), np.array([s["gx"], s["gy"], s["gz"]]), predict=False)
        elif kind == 2:
            w = wins[j]
            e = sm.add_nvbm(float(w["t"][0]), w["landmark_id"].astype(np.int64),
                            undistort_pixels(rig.camera, np.stack([w["u_px"], w["v_px"]], -1)))
            if e is not None:
                out.append((e.t_s, e.p_LB))
                sm.maintain()
    t = np.array([a for a, _ in out])
    return t, _errors(drive4, t, np.array([b for _, b in out]))


def test_live_smoother_uses_the_rover_imu_as_offline(drive4, offline_error, monkeypatch):
    """The smoother-only node subscribes the rover IMU and runs its own clock sync; its keyframes use the
    rover IMU from the first sample (no tilt wait), its stamps (a rover clock 0.2 s ahead) on the camera
    clock by the clock-sync estimate, within 1.5x of the offline fixed-lag's mean error
    (measured: 1.2x on 6 s, the newest rover rows' end-fit angular acceleration), while the static model,
    the same node under --rover-model static, is metres off."""
    node, io, states = feed(drive4, monkeypatch, rover_clock_ahead_s=0.2)
    assert {"rover_imu", "clock_pong"} <= set(io.callbacks) and "clock_ping" in io.sent
    assert node.counters["errors"] == 0
    t, e = _live_errors(drive4, io)
    m = t > T_FROM_S
    assert m.sum() > 250 and np.isfinite(e).all()
    to, eo = offline_error
    mo = to > T_FROM_S
    live, off = float(np.mean(e[m])), float(np.mean(eo[mo]))
    print(f"live smoother {1e3 * live:.2f} mm mean (max {1e3 * e[m].max():.2f}), offline {1e3 * off:.2f} mm")
    assert off < 0.004  # (the offline figure itself: a few mm)
    assert live <= 1.5 * off, (live, off)
    assert {s for _t, s, _st in states if _t > 0.05} == {"imu"}
    c = io.beats[-1][1]
    from nvbm.messages.feedback import ROVER_IMU_STATES, ROVER_MODEL_CODES

    assert ROVER_MODEL_CODES[int(c["smoother.rover_model"])] == "imu"
    assert ROVER_IMU_STATES[int(c["smoother.rover_imu.state"])] == "ok"
    assert "rover_model" not in c and "rover_imu.state" not in c  # (the station's, the TDKF host's names)
    assert c["smoother_rover_uncovered"] == 0 and c["smoother.rover_imu.samples"] > 700

    node_s, io_s, _ = feed(drive4, monkeypatch, rover_model="static")
    assert node_s.rover is None and "rover_imu" not in io_s.callbacks  # the smoother of before
    ts, es = _live_errors(drive4, io_s)
    static = float(np.mean(es[ts > T_FROM_S]))
    print(f"static model {1e3 * static:.0f} mm mean")
    assert static > 50 * live, (static, live)


def test_rover_imu_stops_then_returns(drive4, offline_error, monkeypatch):
    """The rover IMU silent from 2.0 to 2.8 s: stale after 0.3 s, said in an extra heartbeat
    (``smoother.rover_imu.state`` stale, ``smoother.rover_model`` static); the smoother goes on with the
    static model and the fallback's noise, finite and within centimetres (the static model without it:
    0.16 m mean on the same kind of gap); samples again: imu at the next keyframe with a fresh smoother,
    and back near the offline error 0.5 s later."""
    from nvbm.messages.feedback import ROVER_IMU_STATES, ROVER_MODEL_CODES

    node, io, states = feed(drive4, monkeypatch, rover_gap=(2.0, 2.8))
    assert node.counters["errors"] == 0
    seq = [s[1:] for k, s in enumerate(states) if k == 0 or states[k - 1][1:] != s[1:]]
    assert seq[-3:] == [("imu", "ok"), ("static", "stale"), ("imu", "ok")], seq
    t_stale = next(t for t, m, st in states if st == "stale")
    t_back = next(t for t, m, st in states if t > t_stale and m == "imu")
    assert 2.29 <= t_stale <= 2.36 and 2.8 <= t_back <= 2.82, (t_stale, t_back)
    # the change went out in a heartbeat at once (the loop puts one at a change), 0.3 s after the last sample
    t_beat, beat = next((t, c) for t, c in io.beats if ROVER_IMU_STATES[int(c["smoother.rover_imu.state"])] == "stale")
    assert ROVER_MODEL_CODES[int(beat["smoother.rover_model"])] == "static"
    assert 0.3 <= t_beat - (beat["smoother.rover_imu.last_rx_wall_s"] - 1e9) <= 0.31
    c = io.beats[-1][1]
    assert c["smoother_rover_rebuilds"] == 1 and ROVER_MODEL_CODES[int(c["smoother.rover_model"])] == "imu"
    t, e = _live_errors(drive4, io)
    assert np.isfinite(e).all()
    gap = (t > t_stale) & (t < t_back)
    after = t > t_back + 0.5
    assert gap.sum() > 30 and after.sum() > 50
    to, eo = offline_error
    off_after = float(np.mean(eo[to > t_back + 0.5]))
    print(f"fallback {1e3 * e[gap].mean():.1f} mm mean / {1e3 * e[gap].max():.1f} max; after {1e3 * e[after].mean():.2f} "
          f"mm (offline {1e3 * off_after:.2f})")
    assert float(np.mean(e[gap])) < 0.03 and float(np.max(e[gap])) < 0.08
    assert float(np.mean(e[after])) <= 2.0 * off_after


def test_keyframes_wait_for_the_rover_imu(drive4, monkeypatch):
    """The rover IMU arriving 30 ms after the UAV's data: each window waits for it (rover_hold_s 50 ms), none
    is made without it; 80 ms late: the windows go after the hold, counted, the estimates still right."""
    node, io, _ = feed(drive4, monkeypatch, rover_lag_s=0.03)
    c = node.all_counters()
    assert c["smoother_rover_uncovered"] == 0 and node.counters["errors"] == 0
    t, e = _live_errors(drive4, io)
    late = float(np.mean(e[t > T_FROM_S]))
    node2, io2, _ = feed(drive4, monkeypatch, rover_lag_s=0.08)
    c2 = node2.all_counters()
    assert c2["smoother_rover_uncovered"] > 200
    t2, e2 = _live_errors(drive4, io2)
    assert np.isfinite(e2).all() and len(t2) >= 0.9 * len(t)
    print(f"rover IMU 30 ms late: {1e3 * late:.2f} mm; 80 ms late: {1e3 * np.mean(e2[t2 > T_FROM_S]):.2f} mm")
    assert late < 0.005


def test_nvbm_up_live_smoother_on_a_driving_rover(drive4, tmp_path):
    """``nvbm up`` with both estimators on the 4 s drive: the smoother's own process subscribes the rover IMU
    (every sample of the rover player), runs its own clock sync and says ``imu`` in its heartbeat; its
    estimates at the station within 1.5x of ``nvbm run REC --estimators tdkf,smoother`` (measured on 6 s with
    the host at load 3-4: RMSE 2.93 vs 2.91 mm; the static model, ``--rover-model static``: 1955 mm)."""
    from nvbm.messages.feedback import ROVER_MODEL_CODES
    from nvbm.runner import run_offline
    from nvbm.up import cmd_up

    out = tmp_path / "up"
    rc = cmd_up(str(drive4), out, rate=1.0, estimators="tdkf,smoother", offline=False, timeout_s=300)
    assert rc == 0, (out / "logs" / "smoother.log").read_text()[-3000:]
    rep = json.loads((out / "live" / "report.json").read_text())
    sm = rep["nodes"]["backend/rover-smoother"]
    assert ROVER_MODEL_CODES[int(sm["smoother.rover_model"])] == "imu"
    assert sm["smoother.rover_imu.samples"] + sm["smoother.rover_imu.rejected"] >= 0.95 * len(open_recording(drive4).rover_imu())
    assert sm["clock.exchanges"] >= 5 and abs(sm["clock.offset_ms"]) < 5.0  # (one host: no offset)
    assert sm["errors"] == 0 and rep["estimates"]["smoother"]["ratio"] >= 0.9
    live = rep["smoother_metrics"]["position_error_norm_mean_m"]
    # (the offline run with the TDKF too, as live: the front end's LTKF takes the TDKF's feedback; with the
    # smoother alone offline it takes the smoother's, and the smoother's error was 6.7 mm here)
    off = run_offline(open_recording(drive4), tmp_path / "offline", estimators=("tdkf", "smoother")).report["smoother_metrics"]
    print(f"nvbm up: live smoother {1e3 * live:.2f} mm mean |e| after 1 s, offline {1e3 * off['position_error_norm_mean_m']:.2f} mm")
    assert live <= 1.5 * off["position_error_norm_mean_m"], (live, off)
    assert live < 0.01
