"""The distributed commands: ``nvbm play | frontend | backend | station | up``.

Each command is a plain typed function returning an exit code; :func:`add_commands` registers
their argparse subcommands (``args.func(args)`` dispatches). ``python -m nvbm.distributed
COMMAND ...`` runs them without the main CLI (what ``nvbm up`` spawns).

Every node takes ``--zenoh CONFIG`` (a JSON5 file, ``deploy/*.json5``) and the overrides
``--mode``, ``--listen``, ``--connect``, ``--no-shm``; ``--prefix/--uav/--rover`` name the keys.
The UAV's same-host bus (``events`` and raw ``imu`` from the player to the front end) is a second,
local-only session: the front end listens on ``--local`` (default ``tcp/127.0.0.1:7448``), the
player connects to it, and nothing on it is routed to the rover.

A node stops cleanly on SIGINT/SIGTERM: its loop ends, its Zenoh entities are undeclared and its
session closed (``with``), the station writes its outputs.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from messages.errors import NvbmError

log = logging.getLogger("nvbm.distributed")

DEFAULT_LOCAL = "tcp/127.0.0.1:7448"
REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"


class UpError(NvbmError):
    """``nvbm up`` could not start or finish its processes."""


# ----------------------------------------------------------------------------- helpers


def _stop_event() -> threading.Event:
    """An event set by SIGINT/SIGTERM (the node's main loop watches it).

    Also shortens the GIL switch interval (5 ms by default): a node's main thread and Zenoh's
    callback threads hand the GIL back and forth at every message, and 5 ms slices would add
    milliseconds of latency.
    """
    sys.setswitchinterval(0.0005)
    stop = threading.Event()

    def handler(_sig, _frame) -> None:
        stop.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)
    return stop


def _keys(prefix: str, uav: str, rover: str):
    from messages.keys import Keys

    return Keys(prefix, uav, rover)


def _options(mode: str | None, listen: str | None, connect: str | None, no_shm: bool):
    from messages.transport import SessionOptions, endpoints

    return SessionOptions(mode=mode, listen=endpoints(listen), connect=endpoints(connect),
                          shared_memory=False if no_shm else None)


def _local_config(endpoint: str, *, listen: bool):
    from messages.transport import SessionOptions, make_config

    ep = (endpoint,)
    return make_config(None, SessionOptions(mode="peer", listen=ep if listen else (), connect=() if listen else ep))


def _load_rig(rig: Path | None, recording: Path | None = None):
    from messages.rig import load_rig

    if rig is None and recording is not None:
        rig = Path(recording) / "rig.toml"
    if rig is None:
        raise NvbmError("--rig RIG is required (the rig.toml of the vehicle pair)")
    return load_rig(rig)


# ----------------------------------------------------------------------------- commands


def cmd_play(recording: Path, *, rate: float = 1.0, local: str = DEFAULT_LOCAL, zenoh: Path | None = None,
             mode: str | None = None, connect: str | None = None, listen: str | None = None, no_shm: bool = False,
             rig: Path | None = None, prefix: str = "nvbm", uav: str = "uav", rover: str = "rover",
             wait_for: str = "frontend", wait_s: float = 30.0, events_topic: str | None = None,
             imu_topic: str | None = None) -> int:
    """``nvbm play``: replay a recording of any readable format (events + IMU on the local bus, truth on the link)."""
    from messages.formats import open_any
    from messages.transport import NodeIO, make_config, open_session

    from .play import PlayOptions, play

    rec = open_any(recording, rig, events_topic=events_topic, imu_topic=imu_topic)
    keys = _keys(prefix, uav, rover)
    opts = PlayOptions(rate=rate, wait_for=tuple(r for r in wait_for.split(",") if r), wait_s=wait_s)
    stop = _stop_event()
    seen: dict = {}

    def started() -> None:
        print(json.dumps({"play_start": {"rate": rate, "wall_time": time.time()}}), flush=True)

    link_cfg = None
    if zenoh is not None or connect is not None:
        link_cfg = make_config(zenoh, _options(mode or "client", listen, connect, no_shm))
    with open_session(_local_config(local, listen=False)) as ls:
        lio = NodeIO(ls, keys, "play", uav)
        lio.watch_alive(lambda r, n, a: seen.__setitem__((r, n), a))
        lio.announce()
        if link_cfg is None:
            res = play(rec, lio, None, keys, opts, stop, seen, started)
            lio.close()
        else:
            with open_session(link_cfg) as ks:
                kio = NodeIO(ks, keys, "play", uav)
                kio.watch_alive(lambda r, n, a: seen.__setitem__((r, n), a))
                kio.announce()
                res = play(rec, lio, kio, keys, opts, stop, seen, started)
                time.sleep(0.2)  # let the last messages leave before the session closes
                kio.close()
            lio.close()
    print(json.dumps({"play": {"events": res.events, "imu": res.imu, "truth": res.truth, "wall_s": round(res.wall_s, 3),
                               "late_ms_max": round(res.late_ms_max, 2), "stopped": res.stopped}}), flush=True)
    return 0


def cmd_frontend(*, rig: Path | None, zenoh: Path | None = None, local: str = DEFAULT_LOCAL, stale_s: float = 0.25,
                 sync_s: float = 0.01,
                 mode: str | None = None,
                 connect: str | None = None, listen: str | None = None, no_shm: bool = False, prefix: str = "nvbm",
                 uav: str = "uav", rover: str = "rover") -> int:
    """``nvbm frontend``: the UAV's front end (local bus in, NVBMs / tracks / IMU to the rover)."""
    from frontend.ltkf import LtkfConfig
    from frontend.node import FrontendNode
    from frontend.pipeline import FrontEndConfig
    from messages.transport import NodeIO, make_config, open_session

    r = _load_rig(rig)
    keys = _keys(prefix, uav, rover)
    stop = _stop_event()
    link_cfg = make_config(zenoh, _options(mode, listen, connect, no_shm))
    with open_session(link_cfg) as ks, open_session(_local_config(local, listen=True)) as ls:
        kio = NodeIO(ks, keys, "frontend", uav)
        lio = NodeIO(ls, keys, "frontend", uav)
        node = FrontendNode(r, keys, lio, kio, FrontEndConfig(ltkf=LtkfConfig(stale_s=stale_s)),
                            sync_s=sync_s)
        kio.announce()
        lio.announce()
        try:
            node.run(stop)
        finally:
            kio.heartbeat("stopping", 0.0, node.counters())
            lio.close()
            kio.close()
    print(json.dumps({"frontend": node.counters() | {"rx_errors": lio.rx_errors() + kio.rx_errors()},
                      "status": node.fe.status}, default=str), flush=True)
    return 0


def cmd_backend(*, rig: Path | None, zenoh: Path | None = None, estimators: str = "tdkf,smoother",
                name: str | None = None, mode: str | None = None, connect: str | None = None, listen: str | None = None, no_shm: bool = False,
                prefix: str = "nvbm", uav: str = "uav", rover: str = "rover") -> int:
    """``nvbm backend``: the rover's estimators (TDKF and/or fixed-lag smoother); the Zenoh hub."""
    from backend.node import BackendNode, BackendNodeOptions
    from messages.transport import NodeIO, make_config, open_session

    r = _load_rig(rig)
    keys = _keys(prefix, uav, rover)
    opts = BackendNodeOptions(estimators=tuple(e.strip() for e in estimators.split(",") if e.strip()))
    stop = _stop_event()
    with open_session(make_config(zenoh, _options(mode, listen, connect, no_shm))) as s:
        io = NodeIO(s, keys, "backend", name or rover)
        node = BackendNode(r, keys, io, opts)
        io.announce()
        try:
            node.run(stop)
        finally:
            io.close()
    print(json.dumps({"backend": node.all_counters() | {"published": node.seq, "rx_errors": io.rx_errors()}}),
          flush=True)
    return 0


def cmd_station(out: Path, *, zenoh: Path | None = None, mode: str | None = None, connect: str | None = None,
                listen: str | None = None, no_shm: bool = False, prefix: str = "nvbm", uav: str = "uav",
                rover: str = "rover", view: str = "auto", record: bool = True, name: str = "ground") -> int:
    """``nvbm station``: the ground station (live view, MCAP recording, TUM files and report at the end)."""
    from messages.transport import NodeIO, make_config, open_session
    from station.node import StationNode

    keys = _keys(prefix, uav, rover)
    stop = _stop_event()
    show = None
    if view == "tty" or (view == "auto" and sys.stdout.isatty()):
        def show(text: str) -> None:
            sys.stdout.write("\x1b[H\x1b[J" + text + "\n")
            sys.stdout.flush()
    elif view == "log":
        def show(text: str) -> None:
            print(text + "\n", flush=True)
    with open_session(make_config(zenoh, _options(mode, listen, connect, no_shm))) as s:
        io = NodeIO(s, keys, "station", name)
        node = StationNode(keys, io, out, record=record, view=show)
        io.announce()
        try:
            node.run(stop)
        finally:
            io.close()
            rep = node.finish()
    summary = {k: rep.get(k) for k in ("estimates", "latency_ms", "rx_errors")}
    print(json.dumps({"station": summary}), flush=True)
    return 0


# ----------------------------------------------------------------------------- nvbm up


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(endpoint: str, timeout_s: float, p: subprocess.Popen | None = None) -> None:
    """Wait until a ``tcp/HOST:PORT`` endpoint accepts connections (or ``p`` exits, or the timeout)."""
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if p is not None and p.poll() is not None:
            raise UpError(f"nvbm up: the hub exited with code {p.returncode} before listening on {endpoint}")
        try:
            with socket.create_connection((host, int(port)), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise UpError(f"nvbm up: nothing listens on {endpoint} after {timeout_s:.0f} s")


def _child_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def node_command(role: str, *args: str) -> list[str]:
    """The argv that runs one node in its own interpreter."""
    return [sys.executable, "-m", "nvbm.distributed", role, *args]


def stop_processes(procs: list[tuple[str, subprocess.Popen]], timeout_s: float = 10.0) -> dict[str, int]:
    """SIGINT each (in order), then SIGTERM, then SIGKILL what is still there; returns exit codes."""
    codes = {}
    for name, p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
        try:
            codes[name] = p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            log.warning("up: %s did not stop on SIGINT; terminating", name)
            p.terminate()
            try:
                codes[name] = p.wait(timeout=3.0)
            except subprocess.TimeoutExpired:
                p.kill()
                codes[name] = p.wait()
    return codes


def resolve_recording(spec: str, out: Path, *, seed: int = 0, duration_s: float | None = None) -> Path:
    """A recording folder, or a scenario name simulated into ``out/recording``."""
    p = Path(spec)
    if p.is_dir():
        return p
    from sim import list_scenarios, run_sim

    names = [n for n, _d in list_scenarios()]
    if spec not in names:
        raise UpError(f"{spec!r} is neither a recording folder nor a scenario (scenarios: {', '.join(names)})")
    return Path(run_sim(spec, out / "recording", seed=seed, duration_s=duration_s, fmt="npz", progress=False,
                        overwrite=True))


def cmd_up(recording: str, out: Path, *, rate: float = 1.0, seed: int = 0, duration_s: float | None = None,
           estimators: str = "tdkf,smoother", offline: bool = True, live: bool = False,
           timeout_s: float | None = None) -> int:
    """``nvbm up``: play, front end, back end and station as separate processes on localhost."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rec_dir = resolve_recording(recording, out, seed=seed, duration_s=duration_s)
    from messages.recording import open_recording

    rec = open_recording(rec_dir)
    t0, t1 = rec.duration_s()
    rig = str(rec_dir / "rig.toml")
    hub = f"tcp/127.0.0.1:{free_port()}"
    local = f"tcp/127.0.0.1:{free_port()}"
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    live_dir = out / "live"
    common = ["--no-shm", "--prefix", "nvbm"]
    est = [e.strip() for e in estimators.split(",") if e.strip()]
    specs = [("backend", ["--rig", rig, "--mode", "router", "--listen", hub, "--estimators", "tdkf", *common])]
    if "smoother" in est:  # its own process: a GTSAM update holds the GIL and would delay the filter
        specs.append(("smoother", ["--rig", rig, "--mode", "client", "--connect", hub, "--estimators", "smoother",
                                   "--name", "rover-smoother", *common]))
    specs += [
        ("station", ["--out", str(live_dir), "--mode", "client", "--connect", hub,
                     "--view", "tty" if live else "none", *common]),
        ("frontend", ["--rig", rig, "--mode", "client", "--connect", hub, "--local", local, *common]),
        ("play", [str(rec_dir), "--rate", str(rate), "--local", local, "--mode", "client", "--connect", hub,
                  "--wait-for", "frontend,backend,station", *common]),
    ]
    if "tdkf" not in est:
        raise UpError("nvbm up: --estimators must include tdkf (it feeds the front end's LTKF)")
    procs: list[tuple[str, subprocess.Popen]] = []
    files = []
    env = _child_env()
    budget = timeout_s if timeout_s is not None else (t1 - t0) / rate + 60.0
    try:
        for name, args in specs:
            f = open(logs / f"{name}.log", "w")
            files.append(f)
            stdout = None if (live and name == "station") else f
            role = "backend" if name == "smoother" else name
            procs.append((name, subprocess.Popen(node_command(role, *args), stdout=stdout, stderr=f, env=env,
                                                 cwd=str(REPO), stdin=subprocess.DEVNULL)))
            if name == "backend":  # the hub first: the others connect to it
                wait_port(hub, 30.0, p=procs[-1][1])
        play_p = procs[-1][1]
        try:
            play_rc = play_p.wait(timeout=budget)
        except subprocess.TimeoutExpired:
            raise UpError(f"nvbm up: the player did not finish within {budget:.0f} s (see {logs})") from None
        for name, p in procs[:-1]:
            if p.poll() is not None:
                raise UpError(f"nvbm up: {name} exited early with code {p.returncode} (see {logs / (name + '.log')})")
        time.sleep(1.0)  # drain: the last windows, estimates and smoother keyframes
        order = ["frontend", "backend"] + (["smoother"] if "smoother" in est else []) + ["station"]
        codes = stop_processes([next(x for x in procs if x[0] == n) for n in order])
        codes["play"] = play_rc
    finally:
        stop_processes([(n, p) for n, p in procs if p.poll() is None], timeout_s=3.0)
        for f in files:
            f.close()
    bad = {k: v for k, v in codes.items() if v != 0}
    rep_path = live_dir / "report.json"
    if not rep_path.is_file():
        raise UpError(f"nvbm up: the station wrote no report (exit codes {codes}; see {logs})")
    report = json.loads(rep_path.read_text())
    off = None
    if offline:
        from .runner import ESTIMATORS, run_offline

        res = run_offline(rec, out / "offline", estimators=tuple(e for e in ESTIMATORS))
        off = res.report
    text = comparison_text(report, off, rate=rate)
    (out / "comparison.md").write_text(text + "\n")
    print(text)
    if bad:
        print(f"\nnon-zero exit codes: {bad} (see {logs})")
        return 1
    return 0


def comparison_text(report: dict, offline: dict | None, *, rate: float) -> str:
    """The table ``nvbm up`` prints: per estimator, messages, latency and errors (live vs offline)."""
    lines = [f"nvbm up (rate {rate:g}x): live estimates received at the station vs the offline runner", "",
             "| estimator | received / published | latency p50 / p99 ms | pos RMSE mm (live) | pos RMSE mm (offline)"
             " | max axis mm (live / offline) | mean rot deg (live) |",
             "|---|---|---|---|---|---|---|"]
    for name, e in report.get("estimates", {}).items():
        lat = report.get("latency_ms", {}).get(name, {})
        m = report.get(f"{name}_metrics") or {}
        o = (offline or {}).get(f"{name}_metrics") or {}

        def rmse(d):
            v = d.get("position_rmse_m")
            return f"{1e3 * (sum(x * x for x in v) ** 0.5):.2f}" if v else "–"

        def mx(d):
            v = d.get("position_max_axis_m")
            return f"{1e3 * v:.2f}" if v is not None else "–"

        ratio = e.get("ratio")
        lines.append(f"| {name} | {e['received']} / {e['expected']} ({100 * ratio:.1f} %) | "
                     f"{lat.get('p50', float('nan')):.2f} / {lat.get('p99', float('nan')):.2f} | {rmse(m)} | {rmse(o)} | "
                     f"{mx(m)} / {mx(o)} | {m.get('orientation_angle_mean_deg', float('nan')):.3f} |"
                     if ratio is not None else f"| {name} | none | | | | | |")
    bad = {k: v for k, v in report.get("rx_errors", {}).items() if v}
    lines += ["", f"malformed payloads dropped: {bad or 'none'}",
              "streams at the station: " + ", ".join(f"{k} {v['rx']} msgs ({v['mean_bytes']:.0f} B)"
                                                    for k, v in report.get("streams", {}).items())]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- argparse


def _link_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--zenoh", type=Path, default=None, help="zenoh JSON5 config (deploy/*.json5)")
    p.add_argument("--mode", choices=("router", "peer", "client"), default=None, help="override the config's mode")
    p.add_argument("--listen", default=None, help="override: comma list of endpoints to listen on")
    p.add_argument("--connect", default=None, help="override: comma list of endpoints to connect to")
    p.add_argument("--no-shm", action="store_true", help="no shared memory (behave like separate hosts)")
    p.add_argument("--prefix", default="nvbm", help="key prefix (default nvbm)")
    p.add_argument("--uav", default="uav", help="UAV name in the keys")
    p.add_argument("--rover", default="rover", help="rover name in the keys")


def _link_kw(a: argparse.Namespace) -> dict:
    return dict(zenoh=a.zenoh, mode=a.mode, listen=a.listen, connect=a.connect, no_shm=a.no_shm, prefix=a.prefix,
                uav=a.uav, rover=a.rover)


def add_commands(sub) -> None:
    """Register ``play``, ``frontend``, ``backend``, ``station`` and ``up`` on an argparse subparsers object."""
    p = sub.add_parser("play", help="replay a recording over Zenoh at real time x rate (UAV sensor source)")
    p.add_argument("recording", type=Path)
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1)")
    p.add_argument("--rig", type=Path, default=None, help="rig.toml (default: the recording's)")
    p.add_argument("--local", default=DEFAULT_LOCAL, help=f"the front end's local bus endpoint ({DEFAULT_LOCAL})")
    p.add_argument("--wait-for", default="frontend", help="roles to wait for before starting (comma list)")
    p.add_argument("--wait-s", type=float, default=30.0)
    p.add_argument("--events-topic", default=None, help="ROS bags: the dvs_msgs/EventArray topic (default: by type)")
    p.add_argument("--imu-topic", default=None, help="ROS bags: the sensor_msgs/Imu topic (default: by type)")
    _link_args(p)
    p.set_defaults(func=lambda a: cmd_play(a.recording, rate=a.rate, local=a.local, rig=a.rig, wait_for=a.wait_for,
                                           wait_s=a.wait_s, events_topic=a.events_topic, imu_topic=a.imu_topic,
                                           **_link_kw(a)))

    p = sub.add_parser("frontend", help="UAV front end: events -> NVBMs and LTKF tracks, to the rover")
    p.add_argument("--rig", type=Path, required=True)
    p.add_argument("--local", default=DEFAULT_LOCAL, help=f"local bus endpoint to listen on ({DEFAULT_LOCAL})")
    p.add_argument("--stale-s", type=float, default=0.25,
                   help="back-end estimates older than this are not used: gyro-only LTKF (default 0.25 s)")
    p.add_argument("--sync-s", type=float, default=0.01,
                   help="wait this long for the back end's answer to the previous IMU sample (default 0.01 s)")
    _link_args(p)
    p.set_defaults(func=lambda a: cmd_frontend(rig=a.rig, local=a.local, stale_s=a.stale_s, sync_s=a.sync_s,
                                               **_link_kw(a)))

    p = sub.add_parser("backend", help="rover back end: PnP/Madgwick/TDKF and the fixed-lag smoother")
    p.add_argument("--rig", type=Path, required=True)
    p.add_argument("--estimators", default="tdkf,smoother", help="comma list (default tdkf,smoother)")
    p.add_argument("--name", default=None, help="node name in its liveliness token (default: the rover's)")
    _link_args(p)
    p.set_defaults(func=lambda a: cmd_backend(rig=a.rig, estimators=a.estimators, name=a.name, **_link_kw(a)))

    p = sub.add_parser("station", help="ground station: live view, MCAP recording, TUM files and report")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--view", choices=("auto", "tty", "log", "none"), default="auto")
    p.add_argument("--no-record", action="store_true", help="no MCAP recording")
    p.add_argument("--rig", type=Path, default=None, help="accepted for symmetry; the station needs no rig")
    _link_args(p)
    p.set_defaults(func=lambda a: cmd_station(a.out, view=a.view, record=not a.no_record, **_link_kw(a)))

    p = sub.add_parser("up", help="play + frontend + backend + station as processes on localhost; compare")
    p.add_argument("recording", help="recording folder or scenario name")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--rate", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0, help="scenario seed")
    p.add_argument("--duration", type=float, default=None, help="scenario seconds")
    p.add_argument("--estimators", default="tdkf,smoother")
    p.add_argument("--no-offline", action="store_true", help="skip the offline run used for the comparison")
    p.add_argument("--live", action="store_true", help="show the station's live view")
    p.set_defaults(func=lambda a: cmd_up(a.recording, a.out, rate=a.rate, seed=a.seed, duration_s=a.duration,
                                         estimators=a.estimators, offline=not a.no_offline, live=a.live))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m nvbm.distributed")
    parser.add_argument("-v", "--verbose", action="count", default=0)
    sub = parser.add_subparsers(dest="command", required=True)
    add_commands(sub)
    args = parser.parse_args(argv)
    level = (logging.WARNING, logging.INFO, logging.DEBUG)[min(args.verbose, 2)]
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except NvbmError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
