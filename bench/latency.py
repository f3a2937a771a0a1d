"""End-to-end latency of the distributed system and the wire codec's size and speed.

    python bench/latency.py                      # codec figures + loopback run (nvbm up, 5 s paper-square)
    python bench/latency.py --repeat 3           # three loopback runs (the load average before each)
    python bench/latency.py --netns              # ... and the same across the uav/rover/ground namespaces (root)
    python bench/latency.py --codec-only
    python bench/latency.py --secure --repeat 4  # TLS (mutual, access control) vs plain TCP, alternating runs

Latency: from the window close on the UAV (the ``stamp_ns`` of the tracks / NVBM the front end
publishes right after the IMU sample that closes the window) to the estimate's arrival at the
station, p50/p99/max per estimator; ``to_publish`` is the part up to the estimator's publish.
Per hop (loopback): the nodes' own stamps (``hops_ms`` in their exit summaries) -- sensor (the
player's publish) -> front end -> tracks/NVBM published (not part of the end-to-end figure),
-> back end's arrival (``uav_to_rover``), -> estimator step begins (``inbox`` + ``wait``), ->
published (``estimator``), -> station (``transit``); and the end-to-end figures over the first
2 s of estimates (start-up) and after, from the station's MCAP. Per node: its CPU share and how
often its threads were preempted (involuntary context switches) over the replay's steady part,
beside a reference measured in the same run -- Zenoh alone carrying 1000 messages a second
through a router. Per stream: messages, mean size, rate and bandwidth as received by the
station -- i.e. what crosses the vehicle links (raw events never do). Every figure depends on the load: the load average (all of the machine's processes, this
run included) is printed before and after each run, and the priorities ``nvbm up`` gave its
processes (the filter's path ``SCHED_RR`` where permitted, see ``nvbm up --realtime``). Prints
figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402


def _time_us(fn, n: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e6


def codec_figures() -> None:
    from nvbm.messages import wire
    from nvbm.messages.events import ESTIMATE_DTYPE, EVENT_DTYPE, NVBM_DTYPE, TRACK_DTYPE, make_imu

    rng = np.random.default_rng(0)
    imu = make_imu([0.1], rng.normal(size=(1, 3)), rng.normal(size=(1, 3)))
    tr = np.zeros(7, TRACK_DTYPE)
    tr["t"], tr["landmark_id"], tr["u_px"], tr["v_px"], tr["var_px2"] = 0.1, np.arange(1, 8), rng.uniform(0, 640, 7), rng.uniform(0, 480, 7), 0.1
    nv = np.zeros(7, NVBM_DTYPE)
    nv["t"], nv["window_s"], nv["landmark_id"], nv["freq_hz"] = 0.1, 0.01, np.arange(1, 8), 200.0
    nv["u_px"], nv["v_px"], nv["n_transitions"] = rng.uniform(0, 640, 7), rng.uniform(0, 480, 7), 100
    est = np.zeros(1, ESTIMATE_DTYPE)
    ev = np.zeros(2600, EVENT_DTYPE)
    ev["t"] = np.sort(rng.uniform(0, 0.005, ev.size))
    cases = {
        "imu (1 sample)": (wire.imu_batch(imu, 1, 1), imu),
        "tracks (7)": (wire.track_set(tr, 0.1, 1, 1), tr),
        "nvbm (7)": (wire.nvbm_batch(nv, 1, 1), nv),
        "estimate": (wire.estimate_from_row(est, "tdkf", 1, 1, compute_ms=1, origin_stamp_ns=1, feedback=True,
                                            gyro_bias_B=np.zeros(3)), est),
        "events (2600, 5 ms)": (wire.event_packet(ev, 1, 1), ev),
    }
    print("| message | msgspec B | enc+dec us | json B | json us | pickle(numpy) B | pickle us |")
    print("|---|---|---|---|---|---|---|")
    for name, (msg, rows) in cases.items():
        data = wire.encode(msg)
        t_ms = _time_us(lambda: wire.decode(wire.encode(msg)), 2000 if rows.size < 100 else 200)
        d = wire.to_builtins(msg) if not isinstance(msg, wire.EventPacket) else {
            k: rows[k].tolist() for k in rows.dtype.names}
        js = json.dumps(d)
        t_js = _time_us(lambda: json.loads(json.dumps(d)), 500 if rows.size < 100 else 20)
        pk = pickle.dumps(rows)
        t_pk = _time_us(lambda: pickle.loads(pickle.dumps(rows)), 2000)
        print(f"| {name} | {len(data)} | {t_ms:.1f} | {len(js)} | {t_js:.1f} | {len(pk)} | {t_pk:.1f} |")


def live_figures(report: dict, wall_s: float) -> None:
    lat = report.get("latency_ms", {})
    print("| estimator | n | latency p50 ms | p99 ms | max ms | to publish p50 / p99 ms | compute p50 / p99 ms |")
    print("|---|---|---|---|---|---|---|")
    for name, l in lat.items():
        print(f"| {name} | {l['n']} | {l['p50']:.2f} | {l['p99']:.2f} | {l['max']:.2f} | {l['to_publish_p50']:.2f} / "
              f"{l['to_publish_p99']:.2f} | {l['compute_p50']:.2f} / {l['compute_p99']:.2f} |")
    dur = max(report.get("wall_s", wall_s), 1e-9)
    print("\n| stream (at the station) | messages | mean B | rate Hz | kB/s |")
    print("|---|---|---|---|---|")
    total = 0.0
    for name, s in report.get("streams", {}).items():
        total += s["bytes"] / dur
        print(f"| {name} | {s['rx']} | {s['mean_bytes']:.0f} | {s['rx'] / dur:.1f} | {s['bytes'] / dur / 1e3:.2f} |")
    print(f"| all | | | | {total / 1e3:.2f} |  (averaged over the station's {dur:.1f} s, start-up included)")
    for name, e in report.get("estimates", {}).items():
        print(f"{name}: {e['received']} / {e['expected']} estimates received")


def node_hops(logs: Path) -> dict:
    """``{node: hops_ms}`` from the exit summaries the nodes print into ``nvbm up``'s logs."""
    out = {}
    for name in ("frontend", "backend", "smoother"):
        f = logs / f"{name}.log"
        if not f.is_file():
            continue
        for line in reversed(f.read_text().splitlines()):
            if line.startswith("{"):
                try:
                    out[name] = json.loads(line).get("hops_ms", {})
                except json.JSONDecodeError:
                    pass
                break
    return out


def hop_figures(report: dict, hops: dict) -> None:
    def f(h: dict | None) -> str:
        return f"{h['p50']:.2f} / {h['p99']:.2f} / {h['max']:.1f}" if h else "–"

    fe = hops.get("frontend", {}).get("imu", {})
    est = {"tdkf": hops.get("backend", {}).get("tdkf", {}), "smoother": hops.get("smoother", {}).get("smoother", {})}
    lat = report.get("latency_ms", {})
    print("\n| hop (p50 / p99 / max ms) | tdkf | smoother |")
    print("|---|---|---|")
    print(f"| sensor -> front end (not in the latency) | {f(fe.get('sensor_to_uav'))} | same |")
    print(f"| front end: queue + processing -> tracks/NVBM published (not in the latency) | "
          f"{f(fe.get('sensor_to_tracks'))} | same |")
    for hop, label in (("uav_to_rover", "UAV -> back end (arrival in the callback)"), ("inbox", "-> taken up"),
                       ("wait", "-> estimator step begins (its inputs / queue)"), ("estimator", "-> published"),
                       ("to_publish", "= origin -> published")):
        print(f"| {label} | {f(est['tdkf'].get(hop))} | {f(est['smoother'].get(hop))} |")
    tr = {n: ({"p50": lat[n]["transit_p50"], "p99": lat[n]["transit_p99"],
               "max": lat[n].get("transit_max", float("nan"))} if "transit_p50" in lat.get(n, {}) else None)
          for n in ("tdkf", "smoother")}
    print(f"| published -> station | {f(tr['tdkf'])} | {f(tr['smoother'])} |")
    print(f"| **end to end** (station) | {f(lat.get('tdkf'))} | {f(lat.get('smoother'))} |")


def estimate_rows(mcap: Path) -> dict[str, np.ndarray]:
    """``{estimator: (N, 4) array}`` of the estimates in a station's MCAP, in arrival order: the
    station's receive time (ns, its ``log_time``), the estimate's ``origin_stamp_ns`` (the window
    close on the UAV), its ``seq`` (the estimator's publish count) and its ``t_s``. Latency =
    receive - origin, as the station's report computes it."""
    from mcap.reader import make_reader

    rows: dict[str, list] = {}
    with open(mcap, "rb") as fh:
        reader = make_reader(fh)
        topics = [c.topic for c in reader.get_summary().channels.values() if "/estimate/" in c.topic]
        for _schema, channel, message in reader.iter_messages(topics=topics):
            d = json.loads(message.data)
            rows.setdefault(channel.topic.rsplit("/", 1)[-1], []).append(
                (message.log_time, d["origin_stamp_ns"], d["seq"], d["t_s"]))
    return {name: np.array(r, dtype=np.float64) for name, r in rows.items()}


def phase_figures(mcap: Path, settle_s: float = 2.0) -> None:
    """End-to-end latency per estimator over the first ``settle_s`` of estimates (start-up: the
    smoother's warm-up and its first relinearisations) and after, from the station's MCAP (each
    estimate's receive time there minus its ``origin_stamp_ns``)."""
    print(f"\n| estimator | first {settle_s:g} s: n, p50 / p99 / max ms | after: n, p50 / p99 / max ms |")
    print("|---|---|---|")
    for name, r in sorted(estimate_rows(mcap).items()):
        t, lat = r[:, 3], (r[:, 0] - r[:, 1]) / 1e6
        early = t < t[0] + settle_s
        cells = [f"{m.sum()}, {np.median(lat[m]):.2f} / {np.percentile(lat[m], 99):.2f} / {lat[m].max():.1f}"
                 if m.any() else "–" for m in (early, ~early)]
        print(f"| {name} | {cells[0]} | {cells[1]} |")


ROLES = (("play", " play "), ("frontend", " frontend "), ("backend (tdkf + router)", "--estimators tdkf"),
         ("smoother", "--estimators smoother"), ("station", " station "))


def node_pids(parent: int | None = None) -> dict[str, int]:
    """``{role: pid}`` of the running ``nvbm.distributed`` node processes (from /proc) that are
    children of ``parent`` (default: this process, which runs ``nvbm up`` in-process: the nodes of
    other runs on the machine are not counted)."""
    parent = os.getpid() if parent is None else parent
    out = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            cmd = open(f"/proc/{d}/cmdline", "rb").read().replace(b"\0", b" ").decode(errors="replace") + " "
            ppid = int(open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        if "nvbm.distributed" in cmd and ppid == parent:
            for role, marker in ROLES:
                if marker in cmd:
                    out[role] = int(d)
    return out


def rss_kb(pid: int) -> int | None:
    """The resident set size of ``pid`` (``VmRSS`` in /proc/PID/status, kB); None once it has gone."""
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def _proc_counts(pid: int) -> tuple[int, int]:
    """(CPU clock ticks, involuntary context switches summed over the threads) of ``pid``."""
    ticks = int(sum(int(x) for x in open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[11:13]))
    invol = 0
    for t in os.listdir(f"/proc/{pid}/task"):
        try:
            for line in open(f"/proc/{pid}/task/{t}/status"):
                if line.startswith("nonvoluntary_ctxt_switches"):
                    invol += int(line.split()[1])
        except OSError:
            pass
    return ticks, invol


class Periodic:
    """A background thread that calls :meth:`_sample` every ``every_s`` inside a ``with`` block."""

    def __init__(self, every_s: float):
        import threading

        self.every_s = every_s
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join()

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            if self._sample() is False:  # the sampler says there is nothing more to sample
                return

    def _sample(self) -> bool | None:
        raise NotImplementedError


class NodeLoad(Periodic):
    """Samples every node's CPU time and involuntary context switches (a thread preempted while
    runnable: by a higher-priority thread, or at the end of its slice) every ``every_s`` while
    ``nvbm up`` runs; :meth:`figures` gives each node's CPU share (% of one core) and preemptions
    per second over the replay's steady part -- from ``skip_s`` after the player appears to the
    last sample with every node alive."""

    def __init__(self, every_s: float = 0.5, skip_s: float = 3.0):
        super().__init__(every_s)
        self.skip_s = skip_s
        self.samples: list[tuple[float, dict]] = []
        self._t_play: float | None = None

    def _sample(self) -> bool | None:
        pids = node_pids()
        now = time.monotonic()
        if "play" in pids and self._t_play is None:
            self._t_play = now
        if self._t_play is None or now - self._t_play < self.skip_s or len(pids) < len(ROLES):
            return None
        try:
            self.samples.append((now, {r: _proc_counts(p) for r, p in pids.items()}))
        except OSError:  # a node ended: the steady part is over
            return False
        return None

    def figures(self) -> dict[str, tuple[float, float]]:
        if len(self.samples) < 2:
            return {}
        (t0, a), (t1, b) = self.samples[0], self.samples[-1]
        tick = os.sysconf("SC_CLK_TCK")
        return {r: (100.0 * (b[r][0] - a[r][0]) / tick / (t1 - t0), (b[r][1] - a[r][1]) / (t1 - t0))
                for r in a if r in b}


def load_figures(load: NodeLoad, zenoh_ref: dict | None) -> None:
    fig = load.figures()
    if not fig:
        print("\n(node CPU: too few samples)")
        return
    n = len(load.samples)
    print(f"\n| node (steady part, {load.samples[-1][0] - load.samples[0][0]:.1f} s, {n} samples) | CPU % of one core "
          f"| preempted /s |")
    print("|---|---|---|")
    for role, (cpu, inv) in fig.items():
        print(f"| {role} | {cpu:.0f} | {inv:.0f} |")
    total = sum(c for c, _ in fig.values())
    print(f"| all nodes | {total:.0f} of {100 * (os.cpu_count() or 1)} | |")
    if zenoh_ref:
        print(f"(reference, this run: Zenoh alone at {zenoh_ref['rate']:.0f} msg/s through a router costs "
              f"{zenoh_ref['pub']:.0f} % publishing, {zenoh_ref['router']:.0f} % routing, {zenoh_ref['sub']:.0f} % "
              f"receiving in Python: {zenoh_ref['us_per_msg']:.0f} us of CPU per routed message end to end)")


_ZENOH_PROBE = r"""
import json, sys, time, zenoh
role, port, rate, dur = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
c = zenoh.Config()
c.insert_json5("scouting/multicast/enabled", "false")
if role == "router":
    c.insert_json5("mode", '"router"'); c.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
else:
    c.insert_json5("mode", '"client"'); c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
s = zenoh.open(c)
if role == "pub":
    pub = s.declare_publisher("nvbm/bench/probe", express=True)
    time.sleep(1.5)
    data, t0, k = b"x" * 250, time.perf_counter(), 0
    while time.perf_counter() - t0 < dur:
        k += 1
        pub.put(data)
        d = t0 + k / rate - time.perf_counter()
        if d > 0:
            time.sleep(d)
elif role == "sub":
    n = [0]
    sub = s.declare_subscriber("nvbm/bench/probe", lambda smp: (smp.payload.to_bytes(), n.__setitem__(0, n[0] + 1)))
    time.sleep(dur + 2.0)
    print(n[0], flush=True)
else:
    time.sleep(dur + 3.0)
import os
os._exit(0)
"""


def zenoh_reference(rate: float = 1000.0, dur_s: float = 6.0) -> dict | None:
    """CPU of Zenoh itself: a publisher -> router -> Python subscriber of 250 B messages at ``rate``
    (three processes, as a node, the back end's router and the station are), measured over the
    middle of ``dur_s``. The fixed cost every message of the live system pays."""
    from nvbm.up import free_port

    port = str(free_port())
    py = [sys.executable, "-c", _ZENOH_PROBE]
    procs = {"router": subprocess.Popen([*py, "router", port, str(rate), str(dur_s)])}
    time.sleep(0.5)
    procs["sub"] = subprocess.Popen([*py, "sub", port, str(rate), str(dur_s)], stdout=subprocess.PIPE, text=True)
    procs["pub"] = subprocess.Popen([*py, "pub", port, str(rate), str(dur_s)])
    try:
        time.sleep(1.5 + 0.25 * dur_s)
        a, t0 = {k: _proc_counts(p.pid)[0] for k, p in procs.items()}, time.monotonic()
        time.sleep(0.5 * dur_s)
        b, t1 = {k: _proc_counts(p.pid)[0] for k, p in procs.items()}, time.monotonic()
        got = int((procs["sub"].communicate(timeout=dur_s + 10)[0] or "0").split()[-1])
    except (OSError, ValueError, IndexError, subprocess.TimeoutExpired):
        return None
    finally:
        for p in procs.values():
            p.kill()
            p.wait()
    if got < 0.5 * rate * dur_s:
        return None
    tick = os.sysconf("SC_CLK_TCK")
    cpu = {k: 100.0 * (b[k] - a[k]) / tick / (t1 - t0) for k in a}
    return {**cpu, "rate": rate, "us_per_msg": sum(cpu.values()) / 100.0 / rate * 1e6}


def run_loopback(rec: Path, rate: float, out: Path, secure: bool = False) -> tuple[dict, dict, NodeLoad]:
    from nvbm.up import cmd_up

    with NodeLoad() as load:
        cmd_up(str(rec), out, rate=rate, estimators="tdkf,smoother", offline=False, timeout_s=120, secure=secure)
    prio = [line for line in (out / "comparison.md").read_text().splitlines() if line.startswith("priorities:")]
    print(prio[0] if prio else "priorities: ?")
    return json.loads((out / "live" / "report.json").read_text()), node_hops(out / "logs"), load


def secure_figures(rec: Path, rate: float, tmp: Path, repeat: int) -> None:
    """TLS (``nvbm up --secure``: mutual TLS, the rover's access control) against plain TCP, alternating
    the two ``repeat`` times (TCP first in odd pairs, TLS first in even ones: a drifting load favours
    neither), one row per run, then the median of each figure per transport."""
    rows: dict[str, list[dict]] = {"tcp": [], "tls": []}
    print("\n## TLS vs plain TCP (nvbm up, loopback, alternating)\n")
    print("| run | links | load before | tdkf p50 / p99 ms | smoother p50 / p99 ms | received tdkf | CPU % "
          "play / frontend / backend / smoother / station |")
    print("|---|---|---|---|---|---|---|")
    k = 0
    for pair in range(repeat):
        for links in (("tcp", "tls") if pair % 2 == 0 else ("tls", "tcp")):
            k += 1
            load0 = os.getloadavg()[0]
            report, _hops, load = run_loopback(rec, rate, tmp / f"{links}{pair}", secure=links == "tls")
            lat, cpu = report.get("latency_ms", {}), {r.split()[0]: c for r, (c, _i) in load.figures().items()}
            row = {"load": load0, "cpu": cpu, **{f"{n}_{q}": lat.get(n, {}).get(q, float("nan"))
                                                for n in ("tdkf", "smoother") for q in ("p50", "p99")},
                   "ratio": report.get("estimates", {}).get("tdkf", {}).get("ratio", float("nan"))}
            rows[links].append(row)
            print(f"| {k} | {links} | {load0:.2f} | {row['tdkf_p50']:.2f} / {row['tdkf_p99']:.2f} | "
                  f"{row['smoother_p50']:.2f} / {row['smoother_p99']:.2f} | {100 * row['ratio']:.1f} % | "
                  + " / ".join(f"{cpu.get(r, float('nan')):.0f}" for r in ("play", "frontend", "backend", "smoother",
                                                                           "station")) + " |", flush=True)
    print(f"\n| median of {repeat} runs | tdkf p50 | tdkf p99 | smoother p50 | smoother p99 | CPU % play / frontend / "
          "backend / smoother / station |")
    print("|---|---|---|---|---|---|")
    med = {}
    for links, rs in rows.items():
        m = {q: float(np.nanmedian([r[q] for r in rs])) for q in ("tdkf_p50", "tdkf_p99", "smoother_p50",
                                                                   "smoother_p99")}
        c = {r: float(np.nanmedian([x["cpu"].get(r, np.nan) for x in rs])) for r in
             ("play", "frontend", "backend", "smoother", "station")}
        med[links] = m
        print(f"| {links} | {m['tdkf_p50']:.2f} | {m['tdkf_p99']:.2f} | {m['smoother_p50']:.2f} | "
              f"{m['smoother_p99']:.2f} | " + " / ".join(f"{v:.0f}" for v in c.values()) + " |")
    print(f"\nTLS - TCP on the TDKF's median p99: {med['tls']['tdkf_p99'] - med['tcp']['tdkf_p99']:+.2f} ms; "
          f"p50: {med['tls']['tdkf_p50'] - med['tcp']['tdkf_p50']:+.2f} ms (load average now {os.getloadavg()[0]:.2f})")
    # the two runs of a pair ran back to back, under nearly the same load: their difference is the
    # steadier estimate of TLS's cost when the host's load drifts between pairs
    paired = {q: float(np.median([b[q] - a[q] for a, b in zip(rows["tcp"], rows["tls"])]))
              for q in ("tdkf_p50", "tdkf_p99", "smoother_p50", "smoother_p99")}
    print("median over the pairs of (TLS - TCP): " + ", ".join(f"{q.replace('_', ' ')} {v:+.2f} ms"
                                                              for q, v in paired.items()))


def run_netns(rec: Path, rate: float, out: Path) -> dict:
    env = dict(os.environ, NVBM_NS_PREFIX=f"nvb{os.getpid() % 1000}-", NVBM_PYTHON=sys.executable)
    subprocess.run(["bash", str(REPO / "deploy" / "netns" / "nvbm-netns.sh"), "demo", str(rec), str(out), str(rate)],
                   env=env, check=True, timeout=300, stdout=subprocess.DEVNULL)
    return json.loads((out / "station" / "report.json").read_text())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-square")
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--rate", type=float, default=1.0)
    ap.add_argument("--netns", action="store_true", help="also across network namespaces (root, iproute2)")
    ap.add_argument("--codec-only", action="store_true")
    ap.add_argument("--repeat", type=int, default=1, help="loopback runs (default 1); with --secure, TCP/TLS pairs")
    ap.add_argument("--secure", action="store_true",
                    help="TLS (nvbm up --secure) vs plain TCP, alternating --repeat pairs, p50/p99 and CPU per node")
    a = ap.parse_args()
    print("## wire codec (msgspec msgpack, array-like structs) vs json and pickle of the numpy rows\n")
    codec_figures()
    if a.codec_only:
        return 0
    from nvbm.sim.generate import run_sim

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rec = Path(run_sim(a.scenario, tmp / "rec", seed=0, duration_s=a.duration, fmt="npz", progress=False))
        if a.secure:
            secure_figures(rec, a.rate, tmp, max(1, a.repeat))
            return 0
        runs = []
        zref = zenoh_reference()
        for k in range(a.repeat):
            load0 = os.getloadavg()[0]
            print(f"\n## loopback: nvbm up, {a.scenario} {a.duration:g} s at {a.rate:g}x, run {k + 1} "
                  f"(load average {load0:.2f} on {os.cpu_count()} cores before)\n")
            t0 = time.perf_counter()
            report, hops, load = run_loopback(rec, a.rate, tmp / f"loop{k}")
            live_figures(report, time.perf_counter() - t0)
            hop_figures(report, hops)
            phase_figures(tmp / f"loop{k}" / "live" / "recording.mcap")
            load_figures(load, zref)
            print(f"\nload average after: {os.getloadavg()[0]:.2f}")
            runs.append((load0, report.get("latency_ms", {})))
        if len(runs) > 1:
            print("\n| run | load before | tdkf p50 / p99 / max ms | smoother p50 / p99 / max ms |")
            print("|---|---|---|---|")
            for k, (load0, lat) in enumerate(runs):
                cells = [f"{lat[n]['p50']:.2f} / {lat[n]['p99']:.2f} / {lat[n]['max']:.1f}" if n in lat else "–"
                         for n in ("tdkf", "smoother")]
                print(f"| {k + 1} | {load0:.2f} | {cells[0]} | {cells[1]} |")
        if a.netns:
            print("\n## across the uav / rover / ground namespaces (veth, TCP)\n")
            t0 = time.perf_counter()
            live_figures(run_netns(rec, a.rate, tmp / "ns"), time.perf_counter() - t0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
