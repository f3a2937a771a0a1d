"""Overload of the live front end (issue 19, item 3): is the UAV's local bus or the front end the bottleneck,
and what the node does at 2x its capacity.

    python bench/overload.py                    # bus, frontend, live (all three)
    python bench/overload.py bus                # (a) the local Zenoh bus alone
    python bench/overload.py frontend           # (b) the front end's processing rate, in-process
    python bench/overload.py live --x 2         # (c) nvbm backend + frontend + station, a flood at 2x (b)

(a) Event packets of realistic size (one per 200 Hz IMU sample: 100 000 events = 1.3 MB at
20 Mev/s, and smaller ones) encoded with the wire codec (``event_packet``, ``encode``) and put on
a Zenoh session as fast as it takes them (congestion control BLOCK, as the player's), in a
process of their own, to a subscriber session (the front end's local bus: peer, TCP on
127.0.0.1) that decodes each one (``NodeIO.subscribe``, the node's own path) and counts; also
with the event array taken out of each (``EventPacket.events()``, what the node's loop does).
Mev/s and MB/s at the subscriber.
(b) The front end (``FrontEnd.process_events`` + ``process_imu`` per IMU sample, events in
memory, compiled kernels warmed) on paper-square's events plus uniformly random background
events at several rates (a stand-in for a textured scene until the simulator has one), Mev/s
(samples that took over 5x the median, stalled by another process, left out).
(c) The real nodes as processes (``python -m nvbm.distributed backend|frontend|station``) and
this script's ``flood`` publisher on the front end's local bus, paced at real time by the IMU:
paper-square plus background at ``--x`` times the front end's capacity measured as in (b) in the
publisher's process just before; every second the front end's heartbeat (inbox age and depth,
shed level, events processed and shed) and the TDKF's estimate rate; the station's report.json
``shed`` section at the end. Figures depend on the machine's load (printed); asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

IMU_DT = 0.005  # the rigs' 200 Hz IMU: one event packet per sample, as the player sends them


def _free_port() -> int:
    from nvbm.up import free_port

    return free_port()


def _load() -> str:
    """The load average and this process's memory copy rate (1.3 MB buffers): what the figures scale with."""
    buf = np.frombuffer(np.random.default_rng(0).bytes(1_300_000), np.uint8)
    buf.copy()
    t0 = time.perf_counter()
    for _ in range(50):
        buf.copy()
    mbs = 50 * 1.3 / (time.perf_counter() - t0)
    return "load average %.2f %.2f %.2f, copy %.0f MB/s" % (*os.getloadavg(), mbs)


# ----------------------------------------------------------------------------- scenes


class Scene:
    """Per IMU sample: (IMU row, the events before it) of a recording plus uniformly random background
    events at ``background_mevs`` (a pool of ``pool`` distinct packets drawn at random, time-shifted into
    each interval: no pixel blinks at the packet rate). Loops over the recording."""

    def __init__(self, rec_dir: Path, background_mevs: float, seed: int = 0, pool: int = 32):
        from nvbm.messages.events import make_events
        from nvbm.messages.recording import open_recording

        self.rec = open_recording(rec_dir)
        self.rig = self.rec.rig
        self.imu = self.rec.imu()
        ev = np.concatenate(list(self.rec.events()))
        off = self.rig.camera_imu.time_offset_s
        self.t_cam = self.imu["t"] + off
        self.cut = np.searchsorted(ev["t"], self.t_cam, side="right")
        self.ev = ev
        self.period = float(self.t_cam[-1] - self.t_cam[0] + IMU_DT)
        rng = np.random.default_rng(seed)
        self.rng = rng
        n = int(round(background_mevs * 1e6 * IMU_DT))
        w, h = self.rig.camera.width, self.rig.camera.height
        self.bg = [make_events(np.sort(rng.uniform(0.0, IMU_DT, n)), rng.integers(0, w, n), rng.integers(0, h, n),
                               rng.integers(0, 2, n)) for _ in range(pool if n else 0)]
        self.scene_mevs = ev.shape[0] / self.period / 1e6

    def packet(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Sample ``j`` (any j >= 0, looping) as (IMU row(s), time-ordered events before it)."""
        from nvbm.messages.events import EVENT_DTYPE

        n = self.imu.shape[0]
        k, i = divmod(j, n)
        shift = k * self.period
        lo = self.cut[i - 1] if i else 0
        sq = self.ev[lo : self.cut[i]].copy()
        sq["t"] += shift
        imu = self.imu[i : i + 1].copy()
        imu["t"] += shift
        if not self.bg:
            return imu, sq
        b = self.bg[int(self.rng.integers(len(self.bg)))].copy()
        b["t"] += self.t_cam[i] + shift - IMU_DT
        out = np.concatenate([sq, b])
        out = out[np.argsort(out["t"], kind="stable")]
        return imu, out.astype(EVENT_DTYPE, copy=False)


def square_recording(out: Path, seconds: float = 3.0) -> Path:
    from nvbm.sim.generate import run_sim

    p = out / "square"
    if not (p / "rig.toml").exists():
        run_sim("paper-square", p, seed=1, duration_s=seconds, fmt="npz", progress=False)
    return p


#: The front end's region-of-interest gating in the rates measured here (``--no-roi``: off, as the node's
#: ``nvbm frontend --no-roi``; a gated front end drops uniform background cheaply, so a flood of it
#: overloads mostly the bus).
ROI = True


def frontend_rate(scene: Scene, n_samples: int = 200, skip: int = 20) -> float:
    """Events per second the front end takes on ``scene``'s packets (in-process, after ``skip`` samples)."""
    from nvbm.frontend.pipeline import FrontEnd, FrontEndConfig

    fe = FrontEnd(scene.rig, FrontEndConfig(roi_gating=ROI))
    n_ev, dts = [], []
    for j in range(n_samples + skip):
        imu, ev = scene.packet(j)
        t0 = time.perf_counter()
        fe.process_events(ev)
        fe.process_imu(imu)
        dt = time.perf_counter() - t0
        if j >= skip:
            n_ev.append(ev.shape[0])
            dts.append(dt)
    n_ev, dts = np.array(n_ev), np.array(dts)
    keep = dts <= 5.0 * np.median(dts)  # not the samples the host's load stalled (another process ran)
    return float(n_ev[keep].sum() / dts[keep].sum())


# ----------------------------------------------------------------------------- (a) the bus


def _bus_publisher(endpoint: str, n_events: int, seconds: float, ready, encode_each: bool) -> None:
    from nvbm.messages.events import make_events
    from nvbm.messages.keys import Keys
    from nvbm.messages.transport import NodeIO, SessionOptions, make_config, open_session
    from nvbm.messages.wire import encode, event_packet

    rng = np.random.default_rng(0)
    ev = make_events(np.sort(rng.uniform(0, IMU_DT, n_events)), rng.integers(0, 640, n_events),
                     rng.integers(0, 480, n_events), rng.integers(0, 2, n_events))
    keys = Keys()
    with open_session(make_config(None, SessionOptions(mode="peer", connect=(endpoint,)))) as s:
        io = NodeIO(s, keys, "bench", "pub", bus="local")
        put = io.publisher("events", keys.events)
        pub = s.declare_publisher(keys.events)  # the same key, raw bytes: Zenoh alone
        payload = encode(event_packet(ev, 1, time.time_ns()))
        t_end = time.monotonic() + 30
        while not io.matching["events"]() and time.monotonic() < t_end:
            time.sleep(0.01)
        ready.set()
        t_end = time.monotonic() + seconds
        seq = 0
        while time.monotonic() < t_end:
            seq += 1
            if encode_each:
                put(event_packet(ev, seq, time.time_ns()))  # encode + put, per packet
            else:
                pub.put(payload)
        pub.undeclare()
        io.close()


def bus(sizes=(100_000, 20_000), seconds: float = 4.0) -> list[dict]:
    from nvbm.messages.keys import Keys
    from nvbm.messages.transport import NodeIO, SessionOptions, make_config, open_session
    from nvbm.messages.wire import EventPacket, WireLimits

    rows = []
    keys = Keys()
    for n in sizes:
        for encode_each, take in ((True, False), (False, False), (False, True)):
            ep = f"tcp/127.0.0.1:{_free_port()}"
            got = {"n": 0, "ev": 0, "bytes": 0, "t0": None, "t1": None}

            def on(r, take=take):
                now = time.perf_counter()
                if take:
                    r.msg.events()
                got["n"] += 1
                got["ev"] += r.msg.n
                got["bytes"] += r.size
                got["t0"] = got["t0"] or now
                got["t1"] = now

            with open_session(make_config(None, SessionOptions(mode="peer", listen=(ep,)))) as s:
                io = NodeIO(s, keys, "bench", "sub", bus="local")
                io.subscribe("events", keys.events, EventPacket, callback=on, limits=WireLimits())
                ctx = mp.get_context("spawn")
                ready = ctx.Event()
                p = ctx.Process(target=_bus_publisher, args=(ep, n, seconds, ready, encode_each))
                p.start()
                p.join(seconds + 60)
                io.close()
            dt = (got["t1"] - got["t0"]) if got["n"] > 1 else float("nan")
            rows.append({"events_per_packet": n, "packet_MB": 13 * n / 1e6, "events_taken": take,
                         "encoded_per_packet": encode_each,
                         "packets": got["n"], "Mev_s": got["ev"] / dt / 1e6, "MB_s": got["bytes"] / dt / 1e6})
            r = rows[-1]
            what = ("encode+put" if encode_each else "put") + " -> " + ("decode+events()" if take else "decode")
            print(f"  bus  {n:7d} ev/packet ({r['packet_MB']:.2f} MB) {what:26s}"
                  f" {r['packets']:6d} packets  {r['Mev_s']:7.1f} Mev/s  {r['MB_s']:7.0f} MB/s", flush=True)
    return rows


# ----------------------------------------------------------------------------- (b) the front end


def frontend(rec: Path, backgrounds=(0.0, 2.0, 5.0, 20.0)) -> list[dict]:
    from nvbm.frontend.node import warm_up

    rows = []
    for b in backgrounds:
        scene = Scene(rec, b)
        warm_up(scene.rig)
        n = 200 if b <= 5 else 60
        r = frontend_rate(scene, n_samples=n)
        total = scene.scene_mevs + b
        rows.append({"background_Mev_s": b, "scene_Mev_s": total, "frontend_Mev_s": r / 1e6,
                     "realtime_x": r / 1e6 / total})
        print(f"  front end  scene {total:5.1f} Mev/s (background {b:4.1f}): {r / 1e6:6.2f} Mev/s = "
              f"{r / 1e6 / total:5.2f}x real time", flush=True)
    return rows


# ----------------------------------------------------------------------------- (c) live: the flood publisher


def flood(local: str, rec: Path, x: float, seconds: float, background_mevs: float | None = None,
          wait_s: float = 120.0) -> dict:
    """Publish ``rec`` + background on ``local`` at real time for ``seconds``: the background rate is
    ``background_mevs``, or (``x``) set so that the scene is ``x`` times the front end's capacity as this
    process measures it on the same packets just before. Returns what it sent (and the calibration)."""
    from nvbm.messages.keys import Keys
    from nvbm.messages.transport import NodeIO, SessionOptions, make_config, open_session
    from nvbm.messages.wire import event_packet, imu_batch

    info: dict = {}
    if background_mevs is None:
        from nvbm.frontend.node import warm_up

        probe = Scene(rec, 1.0)
        warm_up(probe.rig)
        cap = frontend_rate(probe, n_samples=60)
        b = max(0.0, x * cap / 1e6 - probe.scene_mevs)
        cap2 = frontend_rate(Scene(rec, b), n_samples=40)  # the capacity on the flood's own mix
        b = max(0.0, x * cap2 / 1e6 - probe.scene_mevs)
        info.update(capacity_Mev_s=cap2 / 1e6, capacity_probe_Mev_s=cap / 1e6)
        background_mevs = b
    scene = Scene(rec, background_mevs, seed=7)
    info.update(background_Mev_s=background_mevs, offered_Mev_s=scene.scene_mevs + background_mevs, x=x)
    keys = Keys()
    sent_ev = sent_imu = 0
    late_max = 0.0
    with open_session(make_config(None, SessionOptions(mode="peer", connect=(local,)))) as s:
        io = NodeIO(s, keys, "bench", "flood", bus="local")
        put_ev = io.publisher("events", keys.events)
        put_imu = io.publisher("imu", keys.imu)
        alive = threading.Event()
        io.watch_alive(lambda role, name, up: up and role == "frontend" and alive.set())
        t_end = time.monotonic() + wait_s
        while not (alive.is_set() and io.matching["events"]() and io.matching["imu"]()) and time.monotonic() < t_end:
            time.sleep(0.02)  # the front end announces itself after its warm-up
        print(json.dumps({"flood_start": info}), flush=True)
        n = int(seconds / IMU_DT)
        packets = [scene.packet(j) for j in range(min(n, 400))]  # prepared: the pacing is not the scene's cost
        wall0 = time.perf_counter()
        for j in range(n):
            imu, ev = packets[j % len(packets)] if j < len(packets) else scene.packet(j)
            delay = wall0 + j * IMU_DT - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            else:
                late_max = max(late_max, -delay)
            put_ev(event_packet(ev, j + 1, time.time_ns(), imu_seq=j))
            put_imu(imu_batch(imu, j + 1, time.time_ns(), events_seq=j + 1))
            sent_ev += ev.shape[0]
            sent_imu += 1
        wall = time.perf_counter() - wall0
        io.close()
    info.update(sent_events=sent_ev, sent_imu=sent_imu, wall_s=wall, late_ms_max=late_max * 1e3,
                sent_Mev_s=sent_ev / wall / 1e6)
    print(json.dumps({"flood": info}), flush=True)
    return info


class Watch:
    """The link's heartbeats and estimates, per wall second."""

    def __init__(self, hub: str):
        from nvbm.messages.keys import Keys
        from nvbm.messages.transport import SessionOptions, make_config, open_session
        from nvbm.messages.wire import decode

        self.keys = Keys()
        self._cm = open_session(make_config(None, SessionOptions(mode="client", connect=(hub,))))
        self.s = self._cm.__enter__()
        self.status: dict = {}
        self.n_est = 0
        self.lock = threading.Lock()

        def on_status(sample):
            m = decode(sample.payload.to_bytes())
            with self.lock:
                self.status[f"{m.role}/{m.name}"] = dict(m.counters)

        def on_est(sample):
            with self.lock:
                self.n_est += 1

        self.subs = [self.s.declare_subscriber(self.keys.all_status, on_status),
                     self.s.declare_subscriber(self.keys.estimate("tdkf"), on_est)]

    def close(self):
        for s in self.subs:
            s.undeclare()
        self._cm.__exit__(None, None, None)


def live(rec: Path, x: float, seconds: float, out: Path, background_mevs: float | None = None) -> dict:
    hub, local = f"tcp/127.0.0.1:{_free_port()}", f"tcp/127.0.0.1:{_free_port()}"
    rig = str(rec / "rig.toml")
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs = {}

    def start(name, *argv):
        f = open(logs / f"{name}.log", "w")
        procs[name] = (subprocess.Popen([sys.executable, *argv], stdout=f, stderr=subprocess.STDOUT, env=env,
                                        stdin=subprocess.DEVNULL), f)

    from nvbm.up import wait_port

    start("backend", "-m", "nvbm.distributed", "backend", "--rig", rig, "--mode", "router", "--listen", hub,
          "--estimators", "tdkf", "--no-shm")
    wait_port(hub, 30.0)
    start("station", "-m", "nvbm.distributed", "station", "--out", str(out / "station"), "--mode", "client",
          "--connect", hub, "--view", "none", "--no-shm")
    start("frontend", "-m", "nvbm.distributed", "frontend", "--rig", rig, "--mode", "client", "--connect", hub,
          "--local", local, "--no-shm")
    fl = [str(Path(__file__).resolve()), "flood", "--local", local, "--rec", str(rec), "--x", str(x),
          "--seconds", str(seconds)]
    if background_mevs is not None:
        fl += ["--background", str(background_mevs)]
    start("flood", *fl)
    w = Watch(hub)
    series = []
    try:
        t_end = time.monotonic() + seconds + 400
        prev = None
        while procs["flood"][0].poll() is None and time.monotonic() < t_end:
            time.sleep(1.0)
            with w.lock:
                fe = dict(w.status.get("frontend/uav", {}))
                n_est = w.n_est
            if not fe:
                continue
            row = {"events": fe.get("events", 0), "shed_events": fe.get("shed.events", 0), "imu": fe.get("imu", 0),
                   "level": fe.get("shed.level", 0), "age_ms": fe.get("inbox.age_ms", 0),
                   "depth": fe.get("inbox.depth", 0), "estimates": n_est, "t": time.monotonic()}
            if prev is not None and row["imu"] > prev["imu"]:
                dt = row["t"] - prev["t"]
                series.append(row)
                print(f"  live  level {row['level']:.0f}  inbox {row['age_ms']:6.1f} ms {row['depth']:4.0f} queued  "
                      f"processed {(row['events'] - prev['events']) / dt / 1e6:5.2f} Mev/s  "
                      f"shed {(row['shed_events'] - prev['shed_events']) / dt / 1e6:5.2f} Mev/s  "
                      f"imu {(row['imu'] - prev['imu']) / dt:5.0f}/s  "
                      f"estimates {(row['estimates'] - prev['estimates']) / dt:5.0f}/s", flush=True)
            prev = row
        time.sleep(2.0)
    finally:
        w.close()
        for name in ("frontend", "station", "backend"):
            p, f = procs[name]
            if p.poll() is None:
                p.send_signal(2)
        for name, (p, f) in procs.items():
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
            f.close()
    flood_info = _last_json(logs / "flood.log", "flood")
    fe_sum = _last_json(logs / "frontend.log", "frontend")
    rep_p = out / "station" / "report.json"
    shed = json.loads(rep_p.read_text()).get("shed") if rep_p.exists() else None
    res = {"flood": flood_info, "frontend": {k: v for k, v in (fe_sum or {}).items()
                                             if k.startswith(("shed.", "inbox.", "events", "imu", "tracks",
                                                              "nvbm_windows"))},
           "station_shed": shed}
    print(json.dumps(res, indent=1, default=str))
    return res


def _last_json(path: Path, key: str):
    for line in reversed(path.read_text().splitlines()):
        if line.startswith("{"):
            try:
                d = json.loads(line)
            except ValueError:
                continue
            if key in d:
                return d[key]
    return None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("part", nargs="?", default="all", choices=("all", "bus", "frontend", "live", "flood"))
    p.add_argument("--x", type=float, default=2.0, help="live: the flood as a multiple of the front end's capacity")
    p.add_argument("--seconds", type=float, default=10.0, help="live: seconds of flood")
    p.add_argument("--background", type=float, default=None, help="live/flood: background Mev/s instead of --x")
    p.add_argument("--local", help="flood: the front end's local bus endpoint")
    p.add_argument("--no-roi", action="store_true",
                   help="the front end's rates (and the flood's calibration) without region-of-interest gating")
    p.add_argument("--rec", type=Path, help="flood/live: the recording (default: 3 s of paper-square, simulated)")
    a = p.parse_args(argv)
    global ROI
    ROI = not a.no_roi
    if a.part == "flood":
        flood(a.local, a.rec, a.x, a.seconds, a.background)
        return 0
    print(_load(), f"cpus {os.cpu_count()}", flush=True)
    with tempfile.TemporaryDirectory(prefix="nvbm-overload-") as tmp:
        rec = a.rec or square_recording(Path(tmp))
        if a.part in ("all", "bus"):
            print("(a) the local bus: codec + Zenoh publisher -> subscriber on 127.0.0.1 (TCP, peer)", flush=True)
            bus()
        if a.part in ("all", "frontend"):
            print("(b) the front end in-process (paper-square + uniform background)", flush=True)
            frontend(rec)
        if a.part in ("all", "live"):
            print(f"(c) live at {a.x}x the front end's capacity", flush=True)
            live(rec, a.x, a.seconds, Path(tmp) / "live", a.background)
    print(_load(), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
