"""``nvbm up``: play, front end, back end, smoother and station as processes on localhost, compared.

:func:`cmd_up` checks every argument, resolves the recording (a folder, or a scenario simulated into
``OUT/recording``), loads the front end's kernels, starts the hub (the back end) and then the other
nodes as ``python -m nvbm.distributed ROLE ...`` (:func:`node_command`) with the priorities of
:mod:`nvbm.scheduling`, waits for the player, stops the nodes in the order that lets each drain
(:func:`stop_processes`), and writes ``comparison.md``: the station's live figures beside the
offline runner's on the same recording (:func:`comparison_text`).

``OUT`` follows the output-folder rule (:mod:`nvbm.messages.outdir`): a non-empty one is refused
unless ``force``, which replaces only an earlier ``nvbm up`` folder (marker kind ``"up"``).
"""

from __future__ import annotations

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

from nvbm.messages.outdir import check_disjoint, check_out_dir, prepare_dir

from .flags import (FlagError, UpError, calibration_mode, check_calibration, check_rate, check_realtime, check_seconds,
                    parse_estimators)
from .scheduling import UP_NICE, UP_NICE_NO_REALTIME, UP_REALTIME, realtime_permitted, up_priorities

log = logging.getLogger(__name__)

# how long the player waits for the nodes' tokens: a front end's first start (cold numba cache, after
# an install without `nvbm compile` or a change of its sources) compiles its kernels, about a minute
UP_WAIT_S = 300.0
# how much slower than asked the player may replay before nvbm up gives up on it: a normal-class
# process, it falls behind real time on a host busy with real-time nodes (bench/soak.py)
UP_SLOW_PLAYER = 3.0


def parse_nice(spec: str | None) -> dict[str, int] | None:
    """``"smoother=5,play=2"`` -> ``{"smoother": 5, "play": 2}`` (``None`` stays ``None``: the defaults)."""
    if spec is None:
        return None
    out = {}
    for item in (x.strip() for x in spec.split(",") if x.strip()):
        name, sep, val = item.partition("=")
        try:
            out[name.strip()] = int(val)
        except ValueError:
            raise UpError(f"--nice {spec!r}: expected NODE=INTEGER items separated by commas") from None
        if not sep:
            raise UpError(f"--nice {spec!r}: expected NODE=INTEGER items separated by commas")
    return out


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
    from nvbm.sim import list_scenarios, run_sim

    names = [n for n, _d in list_scenarios()]
    if spec not in names:
        raise UpError(f"{spec!r} is neither a recording folder nor a scenario (scenarios: {', '.join(names)})")
    return Path(run_sim(spec, out / "recording", seed=seed, duration_s=duration_s, fmt="npz", progress=False,
                        overwrite=True))


def _compile_front_end(rig) -> None:
    """Load -- on a first run compile, ~1 min -- the front end's kernels here, saying so when it takes
    a while, so that the front end node finds them in numba's cache and announces itself at once."""
    from nvbm.frontend.node import warm_up

    note = threading.Timer(3.0, lambda: print("nvbm up: compiling the front end's kernels (a first run, about a "
                                              "minute; `nvbm compile` does it beforehand) ...",
                                              file=sys.stderr, flush=True))
    note.daemon = True
    note.start()
    try:
        warm_up(rig)
    except Exception:  # an odd rig: the front end's own warm-up (which logs it) or first window pays
        log.warning("up: the front end's warm-up failed here", exc_info=True)
    finally:
        note.cancel()


#: ``nvbm up --secure``'s PKI folder inside ``out``, and the certificates it issues (vehicle role, name):
#: the node names ``nvbm up`` gives its processes
PKI_DIR = "pki"
UP_CERTS = (("rover", "rover"), ("rover", "rover-smoother"), ("uav", "uav"), ("ground", "ground"))


def throwaway_pki(folder: Path) -> Path:
    """A fresh CA and the :data:`UP_CERTS` in ``folder`` (0700, keys 0600) for one ``nvbm up --secure``
    run on localhost (the rover's certificate names ``127.0.0.1`` and ``localhost``)."""
    from . import pki

    pki.init(folder, days=1)
    for role, name in UP_CERTS:
        pki.issue(folder, role, name, hosts=("127.0.0.1", "localhost") if role == "rover" else (), days=1)
    return folder


def cmd_up(recording: str, out: Path, *, rate: float = 1.0, seed: int = 0, duration_s: float | None = None,
           estimators: str = "tdkf,smoother", offline: bool = True, live: bool = False,
           timeout_s: float | None = None, nice: dict[str, int] | None = None,
           realtime: int = UP_REALTIME, smoother_realtime: int | None = None, loop_s: float | None = None,
           force: bool = False, calibration: str | None = None, secure: bool = False,
           rover_model: str | None = None) -> int:
    """``nvbm up``: play, front end, back end and station as separate processes on localhost.

    ``secure`` (``--secure``): every link is TLS with mutual authentication and the back end's router
    enforces the access control (:mod:`nvbm.secure`), with a throwaway PKI (:func:`throwaway_pki`) in
    ``out/pki`` (0700; beside the recording and the station's folder, never in them).

    ``realtime``: ``SCHED_RR`` priority of :data:`~nvbm.scheduling.UP_REALTIME_NODES` where this
    process may use it (0: off); the smoother's ``smoother_realtime``, by default
    :data:`~nvbm.scheduling.UP_SMOOTHER_BELOW` lower (at least 1; see
    :func:`~nvbm.scheduling.up_priorities`). ``nice``: niceness increment per process (``play``,
    ``frontend``, ``backend``, ``smoother``, ``station``); default :data:`~nvbm.scheduling.UP_NICE`,
    or :data:`~nvbm.scheduling.UP_NICE_NO_REALTIME` when the filter's path is not real-time.
    ``loop_s``: the player replays the recording in a loop (``nvbm play --loop-s``) for that many
    seconds of replayed time. ``calibration``: ``fixed``, ``online`` or ``None`` (online when the
    recording's rig declares ``[uncertainty]``), for the back end, the smoother and the offline
    run. ``rover_model`` (``--rover-model``): the back end's, the smoother process's and the offline
    run's (default: imu with a rover IMU, static otherwise); a recording with a rover IMU (``rover-drive``) also gets
    the rover-side player (``nvbm play --role rover``, started with the UAV's and waiting for the same
    nodes, so the two replay in step). ``force`` (``--force``): replace an earlier ``nvbm up`` folder ``out``;
    without it a non-empty ``out`` is refused (:func:`~nvbm.messages.outdir.check_out_dir`). Every
    argument, ``out`` included, is checked before anything is simulated or started.
    """
    check_rate(rate)
    check_seconds("--duration", duration_s)
    check_seconds("--loop-s", loop_s)
    check_seconds("timeout_s", timeout_s)
    check_calibration(calibration)
    from .flags import check_rover_model

    check_rover_model(rover_model)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise FlagError(f"--seed {seed}: expected an integer >= 0")
    est = list(parse_estimators(estimators))
    if "tdkf" not in est:
        raise UpError(f"--estimators {estimators!r}: must include tdkf (it feeds the front end's LTKF)")
    check_realtime("--realtime", realtime)
    up_priorities(realtime, smoother_realtime)  # checks --smoother-realtime
    bad = sorted(set(nice or {}) - {"play", "frontend", "backend", "smoother", "station"})
    if bad:
        raise UpError(f"--nice names {', '.join(bad)}: expected play, frontend, backend, smoother or station")
    if Path(recording).is_dir():  # --force clears out: it must not hold the recording
        check_disjoint([recording], [out])
    check_out_dir(out, force=force)  # the messages name out as given
    out = Path(out).resolve()  # absolute before it crosses a process boundary
    rt = realtime if realtime and realtime_permitted(realtime) else 0
    if realtime and not rt:
        log.warning("up: SCHED_RR not permitted here; the filter's path runs at the normal priority")
    rt_of = up_priorities(rt, smoother_realtime)
    prepare_dir(out, kind="up", force=force)  # an earlier up's recording/, live/, offline/ go with it
    rec_dir = resolve_recording(recording, out, seed=seed, duration_s=duration_s).resolve()
    pki_args = ["--pki", str(throwaway_pki(out / PKI_DIR))] if secure else []
    from nvbm.messages.recording import open_recording

    rec = open_recording(rec_dir)
    t0, t1 = rec.duration_s()
    rig = str(rec_dir / "rig.toml")
    cal_mode = calibration_mode(calibration, rec.rig)
    _compile_front_end(rec.rig)
    hub = f"tcp/127.0.0.1:{free_port()}"
    local = f"tcp/127.0.0.1:{free_port()}"
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    live_dir = out / "live"
    common = ["--no-shm", "--prefix", "nvbm", *pki_args]
    cal = ["--calibration", cal_mode]
    from nvbm.backend.rover_live import live_rover_model

    live_rover_model(rover_model, rec.rig)  # (imu without [rover_imu]: one error before anything starts)
    rover_args = ["--rover-model", rover_model] if rover_model is not None else []
    rover_play = rec.rig.rover_imu is not None and getattr(rec, "rover_imu", lambda: None)() is not None
    specs = [("backend", ["--rig", rig, "--mode", "router", "--listen", hub, "--estimators", "tdkf", *cal,
                          *rover_args, *common])]
    if "smoother" in est:  # its own process: a GTSAM update holds the GIL and would delay the filter
        specs.append(("smoother", ["--rig", rig, "--mode", "client", "--connect", hub, "--estimators", "smoother",
                                   "--name", "rover-smoother", *cal, *rover_args, *common]))
    specs += [
        ("station", ["--out", str(live_dir), "--rig", rig, "--mode", "client", "--connect", hub,
                     "--view", "tty" if live else "none", *common]),
        ("frontend", ["--rig", rig, "--mode", "client", "--connect", hub, "--local", local, *common]),
    ]
    if rover_play:  # the rover's own IMU, from the rover's side (never the UAV's player)
        specs.append(("rover-play", [str(rec_dir), "--role", "rover", "--rate", repr(rate), "--mode", "client",
                                     "--connect", hub, "--wait-for", "frontend,backend,station", "--wait-s",
                                     str(UP_WAIT_S), *common]))
    specs += [
        ("play", [str(rec_dir), "--rate", repr(rate), "--local", local, "--mode", "client", "--connect", hub,
                  "--wait-for", "frontend,backend,station", "--wait-s", str(UP_WAIT_S), *common,
                  *(["--loop-s", repr(loop_s)] if loop_s is not None else [])]),
    ]
    nice = dict((UP_NICE if rt else UP_NICE_NO_REALTIME) if nice is None else nice)
    specs = [(n, [*a, *(["--nice", str(nice[n])] if nice.get(n) else []),
                  *(["--realtime", str(rt_of[n])] if n in rt_of else [])]) for n, a in specs]
    procs: list[tuple[str, subprocess.Popen]] = []
    files = []
    env = _child_env()
    # the player's time limit: its replay up to UP_SLOW_PLAYER x slower than asked (a busy host), the start-up waits
    span = t1 - t0 if loop_s is None else loop_s
    budget = timeout_s if timeout_s is not None else UP_SLOW_PLAYER * span / rate + 60.0 + UP_WAIT_S
    try:
        for name, args in specs:
            f = open(logs / f"{name}.log", "w")
            files.append(f)
            stdout = None if (live and name == "station") else f
            role = "backend" if name == "smoother" else "play" if name == "rover-play" else name
            procs.append((name, subprocess.Popen(node_command(role, *args), stdout=stdout, stderr=f, env=env,
                                                 stdin=subprocess.DEVNULL)))
            if name == "backend":  # the hub first: the others connect to it
                wait_port(hub, 30.0, p=procs[-1][1])
        play_p = procs[-1][1]
        try:
            play_rc = play_p.wait(timeout=budget)
        except subprocess.TimeoutExpired:
            raise UpError(f"nvbm up: the player did not finish within {budget:.0f} s (see {logs})") from None
        for name, p in procs[:-1]:
            if p.poll() is not None and not (name == "rover-play" and p.returncode == 0):  # (it may end first)
                raise UpError(f"nvbm up: {name} exited early with code {p.returncode} (see {logs / (name + '.log')})")
        time.sleep(1.0)  # drain: the last windows, estimates and smoother keyframes
        order = (["rover-play"] if rover_play else []) + ["frontend", "backend"] + (["smoother"] if "smoother" in est else []) + ["station"]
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

        res = run_offline(rec, out / "offline", estimators=tuple(e for e in ESTIMATORS),
                          overwrite=True, calibration=cal_mode, rover_model=rover_model)  # an earlier up's offline run is replaced
        off = res.report
    prio = "no real-time class"
    if rt:
        prio = f"front end, back end, station SCHED_RR {rt}" + (
            f", smoother {rt_of.get('smoother', 'normal class')}" if "smoother" in est else "")
    prio += "; niceness " + (", ".join(f"{k} {v:+d}" for k, v in nice.items() if v) or "default")
    text = comparison_text(report, off, rate=rate) + f"\npriorities: {prio}" + (
        f"\nlinks: TLS, mutual authentication, access control (throwaway PKI in {out / PKI_DIR})" if secure else "")
    (out / "comparison.md").write_text(text + "\n")
    print(text)
    none = silent_estimators(report, est)
    if none:
        print(f"\nnvbm up: no {' or '.join(none)} estimates reached the station (see {logs})")
    if bad:
        print(f"\nnon-zero exit codes: {bad} (see {logs})")
    return 1 if bad or none else 0


def silent_estimators(report: dict, estimators) -> list[str]:
    """The ``estimators`` of which the station's ``report`` received no estimate: ``nvbm up`` then
    fails (exit 1) instead of printing an empty table with status 0 (a front end stalled by a
    compile on a cold start delivered nothing that way)."""
    return [n for n in estimators if not (report.get("estimates", {}).get(n) or {}).get("received")]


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
