"""Soak: ``nvbm up`` for N minutes on a looped recording -- memory, latency and losses per minute.

    python bench/soak.py                      # 10 minutes of paper-square's closed square, looped
    python bench/soak.py --minutes 3
    python bench/soak.py --recording REC      # loop this recording as it is
    python bench/soak.py --minutes 3 --memtrace 20   # and where the station's memory goes, every 20 s

The recording: paper-square simulated (30 s), cut to the stretch between two passes of the UAV at
the square's first corner after the take-off (:func:`seamless_segment`: hovering there both times,
the loop closes within centimetres), so that the looped replay (``nvbm play --loop``: every pass
shifted by the recording's span plus one IMU interval, no restart seen) is one continuing flight,
not a jump back to the ground every 30 s. ``nvbm up --loop-s`` runs the nodes as
``bench/latency.py`` does, without the offline comparison.

Per minute of the replay (from the player's start): each node's resident memory (``VmRSS`` of
/proc/PID/status at the minute's end), the load average, and per estimator the estimates received
at the station and published (from their sequence numbers), and the latency p50 / p99 (the
station's receive time minus the estimate's origin stamp, the window close on the UAV, from the
station's MCAP). Verdicts: RSS per node and latency p50 per estimator flat within 10 % over the
minutes after the first ((max - min) / min), nothing lost (every estimate published reached the
station; every IMU sample the player sent reached the front end and the back end's filter; no
malformed payload); p99 is reported (it follows the host's load). Prints figures; asserts nothing
(the exit status is 0 either way).

``--memtrace S`` runs the station with ``NVBM_STATION_MEMTRACE`` (:mod:`nvbm.station.memtrace`: its
RSS, the C allocator's totals, the Python heap's top growths by line, every S seconds) and prints
those per dump; tracemalloc slows the station, so its RSS figures are not the soak's verdict.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from latency import ROLES, Periodic, estimate_rows, node_pids, rss_kb  # noqa: E402  (bench/latency.py)

FLAT = 0.10  # the verdicts' tolerance: (max - min) / min over the minutes after the first


def seamless_segment(gt: np.ndarray, hover_speed: float = 0.1) -> tuple[float, float]:
    """(t_a, t_b): a stretch of a ground-truth trajectory (``POSE_DTYPE``) that loops closed. ``t_a``:
    the first moment after the climb (altitude within 5 cm of the later median) slower than
    ``hover_speed`` m/s; ``t_b``: in the second half after it, a moment as slow that is nearest
    to ``t_a``'s position."""
    t = gt["t"]
    p = np.stack([gt["px"], gt["py"], gt["pz"]], axis=1)
    speed = np.linalg.norm(np.gradient(p, t, axis=0), axis=1)
    z_hover = float(np.median(p[len(p) // 2 :, 2]))
    up = np.flatnonzero((p[:, 2] > z_hover - 0.05) & (speed < hover_speed))
    if not up.size:
        raise SystemExit("soak: the trajectory never hovers after a climb; pass --recording to loop one as it is")
    a = int(up[0])
    late = np.flatnonzero((t > t[a] + 0.5 * (t[-1] - t[a])) & (speed < hover_speed))
    if not late.size:
        raise SystemExit("soak: no slow moment in the trajectory's second half to close the loop")
    b = int(late[np.argmin(np.linalg.norm(p[late] - p[a], axis=1))])
    return float(t[a]), float(t[b])


def cut_recording(rec, t_a: float, t_b: float, out: Path) -> Path:
    """``rec``'s events, IMU (camera clock) and ground truth from ``t_a`` to ``t_b``, as a recording at ``out``."""
    from nvbm.messages.recording import write_recording

    def events():
        for b in rec.events(batch_events=500_000):
            b = b[(b["t"] >= t_a) & (b["t"] <= t_b)]
            if b.shape[0]:
                yield b

    imu = rec.imu()
    t_cam = imu["t"] + rec.rig.camera_imu.time_offset_s
    gt = rec.groundtruth()
    return Path(write_recording(out, rec.rig, events(), imu[(t_cam >= t_a) & (t_cam <= t_b)],
                                gt[(gt["t"] >= t_a) & (gt["t"] <= t_b)], fmt="npz"))


class Sampler(Periodic):
    """Every ``every_s``: each node's RSS (kB) and the load average, stamped with the wall time."""

    def __init__(self, every_s: float = 2.0):
        super().__init__(every_s)
        self.samples: list[tuple[float, float, dict[str, int]]] = []

    def _sample(self) -> None:
        rss = {role: kb for role, pid in node_pids().items() if (kb := rss_kb(pid)) is not None}
        if rss:
            self.samples.append((time.time(), os.getloadavg()[0], rss))


def play_start(logs: Path) -> float | None:
    """The player's start (wall clock, s) from the ``play_start`` line of its log."""
    f = logs / "play.log"
    if not f.is_file():
        return None
    for line in f.read_text().splitlines():
        if line.startswith('{"play_start"'):
            return json.loads(line)["play_start"]["wall_time"]
    return None


def summaries(logs: Path) -> dict[str, dict]:
    """Each node's exit summary (the last JSON line of its log)."""
    out = {}
    for f in logs.glob("*.log"):
        for line in reversed(f.read_text().splitlines()):
            if line.startswith("{"):
                try:
                    out[f.stem] = json.loads(line)
                except json.JSONDecodeError:
                    pass
                break
    return out


def per_minute(samples, rows: dict[str, np.ndarray], t0: float, t_played: float) -> list[dict]:
    """One dict per wall-clock minute from the player's start ``t0`` to the last estimate's arrival
    (a last part shorter than 30 s counts in the minute before): ``rss`` (the last sample in it
    with every node alive, up to the player's end ``t_played``: not the shutdown), ``load``,
    ``replayed_s`` (recording time the estimates advanced by: 60 at real time) and per estimator
    ``received``, ``published`` (its highest sequence number by the minute's end minus the one
    before) and ``p50``/``p99`` latency (ms)."""
    t_end = max((r[-1, 0] / 1e9 for r in rows.values() if r.size), default=t0 + 60.0)
    minutes = max(1, round((t_end - t0) / 60.0))
    out = [{"rss": {}, "load": float("nan"), "est": {}, "replayed_s": 0.0} for _ in range(minutes)]
    n_roles = max((len(rss) for _w, _l, rss in samples), default=0)
    for wall, load, rss in samples:
        m = int((wall - t0) // 60)
        if 0 <= m < minutes and wall <= t_played and len(rss) == n_roles:
            out[m]["rss"], out[m]["load"] = rss, load
    for name, r in rows.items():
        m_of = np.clip(((r[:, 0] / 1e9 - t0) // 60).astype(int), 0, minutes - 1)
        last_seq, last_t = 0.0, float(r[0, 3])
        for m in range(minutes):
            sel = m_of == m
            lat = (r[sel, 0] - r[sel, 1]) / 1e6
            top = float(r[sel, 2].max()) if sel.any() else last_seq
            out[m]["est"][name] = {"received": int(sel.sum()), "published": int(top - last_seq),
                                   "p50": float(np.median(lat)) if lat.size else float("nan"),
                                   "p99": float(np.percentile(lat, 99)) if lat.size else float("nan")}
            last_seq = max(last_seq, top)
            if name == "tdkf" and sel.any():
                out[m]["replayed_s"] = float(r[sel, 3].max()) - last_t
                last_t = float(r[sel, 3].max())
    return out


def spread(values: list[float]) -> float:
    """(max - min) / min of the finite values (NaN with fewer than two)."""
    v = [x for x in values if np.isfinite(x)]
    return (max(v) - min(v)) / min(v) if len(v) >= 2 and min(v) > 0 else float("nan")


def print_table(rows: list[dict], roles: list[str], names: list[str]) -> None:
    head = ["minute", "load", "replayed s"] + [f"RSS {r} MB" for r in roles] + [
        f"{n} received / published, p50 / p99 ms" for n in names]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for m, row in enumerate(rows):
        cells = [str(m + 1), f"{row['load']:.1f}", f"{row['replayed_s']:.0f}"]
        cells += [f"{row['rss'][r] / 1024:.0f}" if r in row["rss"] else "–" for r in roles]
        for n in names:
            e = row["est"].get(n)
            cells.append(f"{e['received']} / {e['published']}, {e['p50']:.2f} / {e['p99']:.2f}" if e else "–")
        print("| " + " | ".join(cells) + " |")


def verdicts(rows: list[dict], roles: list[str], names: list[str], report: dict, nodes: dict) -> list[str]:
    later = rows[1:]
    span = f"minutes 2-{len(rows)}" if len(later) >= 2 else "needs 3 minutes or more"

    def flat(values: list[float]) -> str:
        s = spread(values)
        return f"{'flat' if s <= FLAT else 'NOT flat'} ({100 * s:.1f} % over {span})" if s == s else f"– ({span})"

    out = []
    for r in roles:
        mb = [row["rss"].get(r, float("nan")) / 1024 for row in later]
        k = [i for i, x in enumerate(mb) if x == x]
        slope = f", {np.polyfit(k, [mb[i] for i in k], 1)[0]:+.1f} MB/min" if len(k) >= 2 else ""
        out.append(f"RSS {r}: {flat(mb)}{slope}")
    for n in names:
        p99 = [row["est"].get(n, {}).get("p99", float("nan")) for row in rows]
        out.append(f"latency p50 {n}: {flat([row['est'].get(n, {}).get('p50', float('nan')) for row in later])}; "
                   "p99 per minute " + " / ".join(f"{x:.1f}" for x in p99) + " ms")
    for n, e in report.get("estimates", {}).items():
        lost = e["expected"] - e["received"]
        out.append(f"estimates {n}: {e['received']} of {e['expected']} published reached the station"
                   + (" (nothing lost)" if lost == 0 else f" ({lost} LOST)"))
    played = nodes.get("play", {}).get("play", {})
    fe = nodes.get("frontend", {}).get("frontend", {})
    be = nodes.get("backend", {}).get("backend", {})
    n_play, n_fe, n_be = played.get("imu"), fe.get("imu"), be.get("tdkf.imu")
    ok = n_play is not None and n_play == n_fe == n_be
    out.append(f"IMU samples: player {n_play}, front end {n_fe}, TDKF {n_be} "
               f"({'nothing lost' if ok else 'LOST or unknown'}; {played.get('passes', '?')} passes)")
    wall = played.get("wall_s")
    if wall:
        rt = (rows and sum(row["replayed_s"] for row in rows)) / wall
        out.append(f"player: {wall:.0f} s of wall time, {rt:.2f}x real time, at most "
                   f"{played.get('late_ms_max', float('nan')) / 1e3:.1f} s behind its schedule")
    bad = {k: v for k, v in report.get("rx_errors", {}).items() if v}
    out.append(f"malformed payloads at the station: {bad or 'none'}")
    return out


def print_memtrace(path: Path) -> None:
    """The station's memory per dump of ``NVBM_STATION_MEMTRACE`` (MB), and the lines grown most by the last."""
    recs = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    print(f"\n## the station's memory ({path})\n")
    print("| t s | RSS | malloc heap | malloc mmap | malloc in use | malloc free | traced (Python heap) |")
    print("|---|---|---|---|---|---|---|")
    for r in recs:
        m = r.get("malloc") or {}
        cells = [f"{r['t_s']:.0f}", f"{(r['rss_kb'] or 0) / 1024:.1f}"]
        cells += [f"{m[k] / 1024:.1f}" if k in m else "–" for k in ("arena", "mmap", "in_use", "free")]
        cells.append(f"{r['py_kb'] / 1024:.1f}")
        print("| " + " | ".join(cells) + " |")
    if recs:
        print("\ngrown most since the first dump (kB):")
        for where, grown, now, blocks in recs[-1]["top"][:10]:
            print(f"  {grown:+9.1f}  ({now:.1f} kB now, {blocks} blocks)  {where}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=int, default=10, help="minutes of replay (default 10)")
    ap.add_argument("--recording", type=Path, default=None, help="loop this recording as it is (default: the "
                    "closed stretch of a simulated paper-square)")
    ap.add_argument("--seed", type=int, default=0, help="the simulation's seed")
    ap.add_argument("--rate", type=float, default=1.0)
    ap.add_argument("--estimators", default="tdkf,smoother")
    ap.add_argument("--nice", default=None, metavar="NODE=N,...",
                    help="nvbm up --nice, e.g. play=-10: the player (the sensor's stand-in, normal class) ahead "
                         "of the host's other processes, so that a busy host does not slow the replay itself")
    ap.add_argument("--out", type=Path, default=None, help="keep the run here (default: a temporary folder)")
    ap.add_argument("--memtrace", type=float, default=None, metavar="S",
                    help="trace the station's memory every S seconds (station/memtrace.py) into "
                         "station_memtrace.jsonl beside nvbm up's folder")
    a = ap.parse_args()
    if a.minutes < 1:
        raise SystemExit("soak: --minutes must be >= 1")
    from nvbm.up import cmd_up, parse_nice

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(a.out).resolve() if a.out else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        if a.recording is not None:
            rec_dir = a.recording.resolve()
            what = f"{rec_dir} looped as it is"
        else:
            from nvbm.messages.recording import open_recording
            from nvbm.sim.generate import run_sim

            full = open_recording(run_sim("paper-square", work / "full", seed=a.seed, fmt="npz", progress=False,
                                          overwrite=True))
            t_a, t_b = seamless_segment(full.groundtruth())
            rec_dir = cut_recording(full, t_a, t_b, work / "loop")
            what = f"paper-square (seed {a.seed}) from {t_a:.2f} to {t_b:.2f} s, looped"
        out = work / "up"
        print(f"## soak: nvbm up for {a.minutes} min at {a.rate:g}x{', --nice ' + a.nice if a.nice else ''}, {what} "
              f"(load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores before)\n", flush=True)
        trace = None
        if a.memtrace:
            from nvbm.station.memtrace import ENV_PATH, ENV_PERIOD

            trace = (work / "station_memtrace.jsonl").resolve()  # beside nvbm up's folder, which it prepares itself
            trace.parent.mkdir(parents=True, exist_ok=True)
            trace.unlink(missing_ok=True)
            os.environ[ENV_PATH], os.environ[ENV_PERIOD] = str(trace), str(a.memtrace)  # nvbm up passes them on
        t_run = time.perf_counter()
        with Sampler() as sampler:
            rc = cmd_up(str(rec_dir), out, rate=a.rate, estimators=a.estimators, offline=False,
                        loop_s=60.0 * a.minutes, nice=parse_nice(a.nice),
                        force=True)  # its own folder of an earlier soak (--out)
        wall = time.perf_counter() - t_run
        logs = out / "logs"
        t0 = play_start(logs)
        nodes = summaries(logs)
        t_played = t0 + nodes.get("play", {}).get("play", {}).get("wall_s", float("inf"))
        report = json.loads((out / "live" / "report.json").read_text())
        mcap = Path(report.get("files", {}).get("mcap", out / "live" / "recording.mcap"))
        rows = estimate_rows(mcap)
        names = sorted(rows)
        roles = [r for r, _m in ROLES if any(r in s[2] for s in sampler.samples)]
        table = per_minute(sampler.samples, rows, t0, t_played)
        (out / "soak_samples.json").write_text(json.dumps({"t0": t0, "t_played": t_played,
                                                           "samples": sampler.samples}))
        print(f"\n## per minute (nvbm up exit {rc}, {wall / 60:.1f} min in all)\n")
        print_table(table, roles, names)
        print()
        for line in verdicts(table, roles, names, report, nodes):
            print(line)
        if trace is not None and trace.is_file():
            print_memtrace(trace)
        if a.out:
            print(f"\nkept: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
