"""Per-message costs of the ground station's hot paths, each beside the form it replaced.

    .venv/bin/python bench/station.py [--n 5000]

- JSON of a recorded message (``station/recorder.py``'s ``_json_encode``): msgspec's encoder
  against ``json.dumps`` and the pre-built ``json.JSONEncoder(check_circular=False)``, for an IMU
  message (one sample) and a smoother estimate (with its 6x6 covariance), from ``to_builtins``.
- An MCAP channel's schema (``McapRecorder._channel``): looked up once registered, against
  building it (``json_schema`` + ``json.dumps``) for every message.
- The rate window of a stream (``StationState.on_stream``, 2 s at 200 Hz = 400 stamps): a deque
  dropped from the front, against a ``searchsorted`` over the list of stamps and a slice delete.

Prints microseconds per message (best of 5 rounds); asserts nothing.

    .venv/bin/python bench/station.py --foxglove [--seconds 10] [--rounds 2]

- The station's CPU with its Foxglove server (``nvbm station --foxglove``) and no client, against a
  client (another process: its own CPU is not counted) subscribed to every channel, at the
  system's full message rate fed in real time through the node's handler (no Zenoh): IMU, LTKF
  tracks, the TDKF and the smoother's IMU-rate estimates at 200 Hz, NVBM windows at 100 Hz, ten
  truth samples at 20 Hz, heartbeats; recorded to MCAP as the station does. The CPU is the
  process's (every thread: the SDK's server threads too) over the wall time; the phases
  alternate, ``--rounds`` times each. Prints each phase, the medians, their difference in % of a
  core and their ratio.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# the repo root before bench/ (the script's folder, where this file would shadow the package)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nvbm.messages.wire import Estimate, ImuBatch, to_builtins  # noqa: E402
from nvbm.station.live import RATE_WINDOW_S, StationState  # noqa: E402
from nvbm.station.recorder import McapRecorder, _json_encode, json_schema  # noqa: E402


def us_per_call(fn, n: int, rounds: int = 5) -> float:
    fn()
    best = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def messages(rng: np.random.Generator) -> dict[str, object]:
    q = rng.normal(size=4)
    q = tuple((q / np.linalg.norm(q)).tolist())
    return {
        "IMU message (1 sample)": ImuBatch(1, 10, [0.005], [tuple(rng.normal(size=3).tolist())],
                                           [tuple(rng.normal(size=3).tolist())]),
        "smoother estimate": Estimate(6, 60, "smoother", 0.02, (1.0, 2.0, 3.0), q, (0.1, 0.2, 0.3),
                                      rng.normal(size=9).tolist(), 2, 4, 2.5, 55,
                                      cov_pose=rng.normal(size=36).tolist()),
    }


def json_figures(n: int) -> None:
    prebuilt = json.JSONEncoder(check_circular=False).encode
    print("| message | msgspec (us) | json.dumps (us) | JSONEncoder(check_circular=False) (us) | ratio dumps/msgspec |")
    print("|---|---|---|---|---|")
    for name, msg in messages(np.random.default_rng(0)).items():
        obj = to_builtins(msg)
        ours = us_per_call(lambda: _json_encode(obj), n)
        dumps = us_per_call(lambda: json.dumps(obj).encode(), n)
        pre = us_per_call(lambda: prebuilt(obj).encode(), n)
        print(f"| {name} | {ours:.2f} | {dumps:.2f} | {pre:.2f} | {dumps / ours:.1f}x |")


def schema_figures(n: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        rec = McapRecorder(Path(tmp) / "bench.mcap")
        try:
            rec._channel("/estimate/smoother", Estimate.SCHEMA, lambda: json_schema(Estimate))
            cached = us_per_call(lambda: rec._channel("/estimate/smoother", Estimate.SCHEMA,
                                                      lambda: json_schema(Estimate)), n)
        finally:
            rec.close()
    built = us_per_call(lambda: json.dumps(json_schema(Estimate)).encode(), max(n // 20, 100))
    print(f"\nMCAP channel of an estimate: looked up {cached:.2f} us; schema built per message {built:.1f} us")


def rate_window_figures(n: int) -> None:
    period_ns = 5_000_000  # 200 Hz
    window = int(RATE_WINDOW_S * 1e9 / period_ns)
    state = StationState()
    stamp = [0]

    def deque_step():
        stamp[0] += period_ns
        state.on_stream("imu", 100, stamp[0])

    recent: list = [(k * period_ns, 100) for k in range(window)]
    t_list = [window * period_ns]

    def list_step():  # the form it replaced: a search over the whole window, a slice delete
        t_list[0] += period_ns
        recent.append((t_list[0], 100))
        if len(recent) > 64 and recent[0][0] < t_list[0] - RATE_WINDOW_S * 1e9:
            cut = int(np.searchsorted([r[0] for r in recent], t_list[0] - RATE_WINDOW_S * 1e9))
            del recent[:cut]

    for _ in range(window + 10):
        deque_step()
    ours = us_per_call(deque_step, n)
    old = us_per_call(list_step, n)
    print(f"\nrate window ({window} stamps): deque {ours:.2f} us a message; list + searchsorted {old:.1f} us")


# ---------------------------------------------------------------- the Foxglove server's CPU
CLIENT = """
import json, sys
from websockets.sync.client import connect
with connect(sys.argv[1], subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"], proxy=None, max_size=None) as ws:
    chans = {}
    while True:
        try:
            m = ws.recv(timeout=1.0)
        except TimeoutError:
            break
        if isinstance(m, str) and json.loads(m)["op"] == "advertise":
            chans.update({c["id"]: c for c in json.loads(m)["channels"]})
    ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": i} for i in chans]}))
    print("subscribed", len(chans), flush=True)
    n = nbytes = 0
    while True:
        try:
            m = ws.recv(timeout=60.0)
        except Exception:
            break
        if isinstance(m, bytes):
            n += 1
            nbytes += len(m)
    print("received", n, nbytes, flush=True)
"""


class _FullRate:
    """The station's inputs at the system's full rate, one 5 ms step at a time (seeded)."""

    def __init__(self, rig):
        from nvbm.messages.wire import NvbmBatch, Status, TrackSet, TruthBatch

        self.NvbmBatch, self.Status, self.TrackSet, self.TruthBatch = NvbmBatch, Status, TrackSet, TruthBatch
        self.rng = np.random.default_rng(0)
        self.ids = [int(i) for i in rig.landmark_ids]
        self.k = 0

    def step(self, recv_ns: int) -> list:
        from nvbm.messages.transport import Received

        k, t = self.k, 0.005 * self.k
        self.k += 1
        p = (float(np.cos(0.2 * t)), float(np.sin(0.2 * t)), 5.0)
        q = (0.0, 0.0, float(np.sin(0.02 * t)), float(np.cos(0.02 * t)))
        ids = self.ids
        u = self.rng.uniform(0, 640, len(ids)).tolist()
        v = self.rng.uniform(0, 480, len(ids)).tolist()
        out = [("imu", ImuBatch(k + 1, recv_ns, [t], [(0.0, 0.0, 9.81)], [(0.0, 0.0, 0.01)]), 120),
               ("tracks", self.TrackSet(k + 1, recv_ns, t, ids, u, v, [0.01] * len(ids), window_closed=k % 2 == 0), 260)]
        if k % 2 == 0:
            out.append(("nvbm", self.NvbmBatch(k // 2 + 1, recv_ns, t, 0.01, ids, [400.0] * len(ids), u, v,
                                               [6] * len(ids)), 300))
        for src in ("tdkf", "smoother"):
            pe = (p[0] + 1e-3, p[1], p[2])
            out.append((src, Estimate(k + 1, recv_ns, src, t, pe, q, (0.0, 0.0, 0.0), [1e-4] * 9, 2, len(ids), 0.3,
                                      recv_ns - 3_000_000, cov_pose=[0.0] * 36 if src == "smoother" else None), 270))
        if k % 10 == 9:
            ts = [0.005 * j for j in range(k - 9, k + 1)]
            out.append(("truth", self.TruthBatch(k // 10 + 1, recv_ns, ts, [p] * 10, [q] * 10), 800))
        if k % 200 == 0:
            for role, name in (("frontend", "uav"), ("backend", "rover"), ("play", "uav")):
                out.append(("status", self.Status(k, recv_ns, role, name, "running", t, {"imu": float(k)}), 200))
        return [Received(s, m, recv_ns, size) for s, m, size in out]


def _fed_phase(node, gen, seconds: float) -> tuple[float, int, int]:
    """Feed ``gen`` in real time for ``seconds``; the process's CPU in % of a core at the nominal rate
    (CPU seconds a 5 ms step x 200 steps a second: the same figure when a busy host makes the feed
    fall behind), messages fed, steps fed."""
    import time as _t

    n = 0
    cpu0, w0 = _t.process_time(), _t.perf_counter()
    k = 0
    while True:
        target = w0 + 0.005 * k
        now = _t.perf_counter()
        if now - w0 >= seconds:
            break
        if target > now:
            _t.sleep(target - now)
        for r in gen.step(_t.time_ns()):
            node.handle(r)
            n += 1
        k += 1
        if k % 200 == 0:
            node.checkpoint()  # the station's loop does once a second
    return 100.0 * (_t.process_time() - cpu0) / max(k, 1) * 200.0, n, k


def foxglove_figures(seconds: float, rounds: int) -> None:
    import subprocess

    from nvbm.messages.keys import Keys
    from nvbm.sim.scenarios import get_scenario
    from nvbm.station.node import StationNode

    class FakeIO:
        stats: dict = {}

        def subscribe(self, *a, **k):
            pass

        def watch_alive(self, cb):
            pass

    rig = get_scenario("paper-square").rig
    gen = _FullRate(rig)
    with tempfile.TemporaryDirectory() as tmp:
        node = StationNode(Keys(), FakeIO(), Path(tmp) / "st", rig=rig, foxglove=("127.0.0.1", 0))
        _fed_phase(node, gen, 1.5)  # every channel exists; warm
        res: dict[str, list[float]] = {"no client": [], "client": []}
        print(f"station CPU at the full message rate, {seconds:g} s phases (% of one core):")
        for _ in range(rounds):
            cpu, n, k = _fed_phase(node, gen, seconds)
            res["no client"].append(cpu)
            print(f"  no client: {cpu:5.1f} %  ({n / k * 200:.0f} messages/s in)")
            client = subprocess.Popen([sys.executable, "-c", CLIENT, node.live.url], stdout=subprocess.PIPE, text=True)
            # the client subscribes after a second of advertisements: keep feeding meanwhile
            while True:
                _fed_phase(node, gen, 0.5)
                chans = [c for c in node.recorder._live_ch if c is not None]
                if chans and all(c.has_sinks() for c in chans):
                    break
                if client.poll() is not None:
                    raise SystemExit("bench: the client exited before subscribing")
            sent0 = sum(node.live.sent.values())
            cpu, n, k = _fed_phase(node, gen, seconds)
            sent = sum(node.live.sent.values()) - sent0
            res["client"].append(cpu)
            client.terminate()  # (its count is of no use once killed; the server's count of sent is)
            client.wait(10)
            print(f"  client:    {cpu:5.1f} %  ({n / k * 200:.0f} messages/s in, {sent / k * 200:.0f} out to the client, "
                  f"{len(chans)} channels)")
        node.finish()
    a, b = float(np.median(res["no client"])), float(np.median(res["client"]))
    print(f"median: no client {a:.1f} %, client {b:.1f} %: +{b - a:.1f} % of a core, ratio {b / a:.2f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5000, help="calls per round")
    ap.add_argument("--foxglove", action="store_true", help="only the Foxglove server's CPU, without and with a client")
    ap.add_argument("--seconds", type=float, default=6.0, help="--foxglove: seconds per phase (default 6)")
    ap.add_argument("--rounds", type=int, default=5, help="--foxglove: phases of each kind (default 5)")
    args = ap.parse_args()
    if args.foxglove:
        foxglove_figures(args.seconds, args.rounds)
        return 0
    json_figures(args.n)
    schema_figures(args.n)
    rate_window_figures(args.n)
    return 0


if __name__ == "__main__":
    sys.exit(main())
