"""The distributed commands: ``nvbm play | frontend | backend | station | up``.

Each command is a plain typed function returning an exit code; :func:`add_commands` registers
their argparse subcommands (``args.func(args)`` dispatches). ``python -m nvbm.distributed
COMMAND ...`` runs them without the main CLI (what ``nvbm up`` spawns).

Every node takes ``--zenoh CONFIG`` (a JSON5 file, ``deploy/*.json5``) and the overrides
``--mode``, ``--listen``, ``--connect``, ``--no-shm``; ``--prefix/--uav/--rover`` name the keys.
The UAV's same-host bus (``events`` and raw ``imu`` from the player to the front end) is a second,
local-only session: the front end listens on ``--local`` (default ``tcp/127.0.0.1:7448``), the
player connects to it, and nothing on it is routed to the rover.

Numeric and list flags (rates, durations, waits, priorities, estimator and role names) are checked
before a recording is read, a session opened or a process started: a bad one is one
:class:`FlagError` line naming the flag and what it expects.

A node stops cleanly on SIGINT/SIGTERM: its loop ends, its Zenoh entities are undeclared and its
session closed (``with``), the station writes its outputs.

Priorities: every node takes ``--nice N`` and ``--realtime PRIO`` (``SCHED_RR``, applied once the
node is built and warmed up). ``nvbm up`` runs the filter's path -- front end, back end (TDKF),
station -- at ``SCHED_RR`` :data:`UP_REALTIME` and the smoother :data:`UP_SMOOTHER_BELOW` lower
where it may (root, CAP_SYS_NICE or RLIMIT_RTPRIO), else at the normal class with the smoother
niced (:data:`UP_NICE_NO_REALTIME`); its ``comparison.md`` says which.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from nvbm.messages.errors import NvbmError

log = logging.getLogger("nvbm.distributed")

DEFAULT_LOCAL = "tcp/127.0.0.1:7448"
#: the packaged Zenoh configs (``deploy/`` installed as ``nvbm.deploy``: no source checkout needed)
DEPLOY = Path(__import__("nvbm.deploy", fromlist=["_"]).__file__).resolve().parent


class UpError(NvbmError):
    """``nvbm up`` could not start or finish its processes."""


class FlagError(NvbmError):
    """A command-line flag's value is outside what the command accepts (checked before anything starts)."""


#: The roles of the nodes' liveliness tokens (``nvbm play --wait-for``).
ROLES = ("play", "frontend", "backend", "station")


def check_seconds(flag: str, value: float | None, *, zero: bool = False,
                  what: str = "a finite number of seconds") -> None:
    """``value`` of ``flag`` must be a finite number > 0 (>= 0 with ``zero``); ``None`` is accepted
    (the flag's default). Raises :class:`FlagError` naming the flag and what was expected."""
    if value is None:
        return
    v = float(value)
    if not math.isfinite(v) or v < 0 or (v == 0 and not zero):
        raise FlagError(f"{flag} {value:g}: expected {what} {'>= 0' if zero else '> 0'}")


def check_rate(value: float) -> None:
    """``--rate``: the replay's speed factor, finite and > 0."""
    check_seconds("--rate", value, what="a finite speed factor (x real time)")


def check_realtime(flag: str, value: int) -> None:
    """A ``SCHED_RR`` priority flag: 0 (off) or 1..99."""
    if not 0 <= value <= 99:
        raise FlagError(f"{flag} {value}: expected a SCHED_RR priority 1..99 (0: off)")


def parse_estimators(spec: str, flag: str = "--estimators") -> tuple[str, ...]:
    """``"tdkf,smoother"`` -> ``("tdkf", "smoother")``: a non-empty comma list of the live estimators."""
    from nvbm.backend.node import ESTIMATORS

    names = tuple(e.strip() for e in spec.split(",") if e.strip())
    bad = [e for e in names if e not in ESTIMATORS]
    if bad or not names:
        raise FlagError(f"{flag} {spec!r}: expected a comma list of {', '.join(ESTIMATORS)}"
                        + (f" (unknown: {', '.join(bad)})" if bad else ""))
    return names


def parse_roles(spec: str, flag: str = "--wait-for") -> tuple[str, ...]:
    """``"frontend,backend"`` -> the roles (of :data:`ROLES`) a player waits for; ``""``: none."""
    names = tuple(r.strip() for r in spec.split(",") if r.strip())
    bad = [r for r in names if r not in ROLES]
    if bad:
        raise FlagError(f"{flag} {spec!r}: unknown role {', '.join(bad)}; expected a comma list of "
                        f"{', '.join(ROLES)} (empty: wait for none)")
    return names


#: ``nvbm up`` runs the filter's path (front end -> back end -> station) ``SCHED_RR`` at this
#: priority where permitted (0: never), the smoother ``UP_SMOOTHER_BELOW`` lower (behind the
#: filter, ahead of every ordinary process): on a shared 2-core machine the filter's p99 latency
#: then stays at ~2 ms and the smoother's at ~10 ms instead of 5-20 ms and 30-200 ms
#: (bench/latency.py). The player (the sensor's stand-in) keeps the normal class.
UP_REALTIME = 10
# how long the player waits for the nodes' tokens: a front end's first start (cold numba cache, after
# an install without `nvbm compile` or a change of its sources) compiles its kernels, ~1 min on 2 cores
UP_WAIT_S = 300.0
UP_REALTIME_NODES = ("frontend", "backend", "station")
# how much slower than asked the player may replay before nvbm up gives up on it: a normal-class process,
# it was measured at 0.47x real time on a 2-core host busy with other real-time nodes (bench/soak.py)
UP_SLOW_PLAYER = 3.0
UP_SMOOTHER_BELOW = 5

#: Niceness increments of ``nvbm up``'s processes when the filter's path is real-time (none) and
#: when it cannot be (the smoother below the filter's path, at the cost of its own latency).
UP_NICE: dict[str, int] = {}
UP_NICE_NO_REALTIME: dict[str, int] = {"smoother": 5}


def up_priorities(rt: int, smoother_rt: int | None = None) -> dict[str, int]:
    """``{node: SCHED_RR priority}`` of ``nvbm up``'s real-time nodes (``{}`` when ``rt`` is 0): the
    filter's path at ``rt``, the smoother at ``smoother_rt`` (``None``: :data:`UP_SMOOTHER_BELOW`
    below ``rt``, at least 1; 0: the normal class). Measured on a 2-vCPU host (README): the smoother
    above the filter's path gets p99 ~7 ms and pushes the TDKF's from ~3 to 5-7 ms."""
    if smoother_rt is not None and not 0 <= smoother_rt <= 99:
        raise UpError(f"--smoother-realtime {smoother_rt}: expected a SCHED_RR priority 1..99 (0: off)")
    if not rt:
        return {}
    out = {n: rt for n in UP_REALTIME_NODES}
    sm = max(1, rt - UP_SMOOTHER_BELOW) if smoother_rt is None else smoother_rt
    if sm:
        out["smoother"] = sm
    return out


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


def _thread_ids() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]  # no /proc: the calling thread only


def renice(increment: int) -> int:
    """Add ``increment`` to the niceness of every thread of this process (Linux keeps one per thread;
    threads started later inherit it); returns the main thread's new niceness. Positive: lower CPU
    priority (no privilege needed); negative needs CAP_SYS_NICE (raises :class:`UpError`)."""
    if increment == 0:
        return os.getpriority(os.PRIO_PROCESS, 0)
    try:
        for tid in _thread_ids():
            try:
                os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + increment)
            except ProcessLookupError:
                pass  # a thread that just ended
    except PermissionError:
        raise UpError(f"--nice {increment}: not permitted (a negative increment needs root or CAP_SYS_NICE)") from None
    return os.getpriority(os.PRIO_PROCESS, 0)


def set_realtime(priority: int) -> bool:
    """Put every thread of this process (and those it starts later, which inherit it) in the
    round-robin real-time class (``SCHED_RR``) at ``priority`` (1-99): they then run as soon as they
    wake, ahead of every ordinary process. Needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO of at least
    ``priority``; returns False (threads unchanged) where it is not permitted or not supported."""
    if not 1 <= priority <= 99:
        raise UpError(f"--realtime {priority}: expected a SCHED_RR priority 1..99 (0: off)")
    if not hasattr(os, "sched_setscheduler"):
        return False
    param = os.sched_param(priority)
    done = []
    try:
        for tid in _thread_ids():
            try:
                os.sched_setscheduler(tid, os.SCHED_RR, param)
                done.append(tid)
            except ProcessLookupError:
                pass
    except (PermissionError, OSError):
        for tid in done:  # all or nothing
            try:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass
        return False
    return True


def realtime_permitted(priority: int) -> bool:
    """Whether this process may use ``SCHED_RR`` at ``priority`` (tried on a short-lived thread)."""
    if not hasattr(os, "sched_setscheduler"):
        return False
    ok: list[bool] = []

    def probe() -> None:  # pid 0 = the calling thread only: the probe thread, which then ends
        try:
            os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(priority))
            ok.append(True)
        except (PermissionError, OSError):
            ok.append(False)

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return bool(ok and ok[0])


_REALTIME_PENDING = [0]  # the --realtime priority :func:`_settle` applies (0: none)


def _prioritised(fn):
    """Wrap a subcommand's ``func(args)``: first :func:`renice` by ``args.nice``; ``args.realtime``
    is applied by :func:`_settle` once the node is built (its start-up -- imports, warm-up -- at the
    normal priority: a second of real-time compute on one core would trip the kernel's real-time
    throttling, a 50 ms stall of every real-time thread there)."""

    def run(a: argparse.Namespace) -> int:
        check_realtime("--realtime", getattr(a, "realtime", 0) or 0)
        if getattr(a, "nice", 0):
            renice(a.nice)
        _REALTIME_PENDING[0] = getattr(a, "realtime", 0) or 0
        return fn(a)

    return run


def _settle() -> None:
    """Call once the node is built, before announcing it: collect, then freeze what exists
    (modules, the node's set-up) out of the cyclic garbage collector -- its first full pass over a
    freshly imported process took ~15 ms, one 15 ms latency spike a second into every run -- and
    apply ``--realtime`` (a warning, not an error, where it is not permitted)."""
    import gc

    gc.collect()
    gc.freeze()
    prio, _REALTIME_PENDING[0] = _REALTIME_PENDING[0], 0
    if prio and not set_realtime(prio):
        log.warning("--realtime %d: not permitted here (needs root, CAP_SYS_NICE or RLIMIT_RTPRIO); "
                    "running at the normal priority", prio)


def _keys(prefix: str, uav: str, rover: str):
    from nvbm.messages.keys import Keys

    return Keys(prefix, uav, rover)


def _options(mode: str | None, listen: str | None, connect: str | None, no_shm: bool):
    from nvbm.messages.transport import SessionOptions, endpoints

    return SessionOptions(mode=mode, listen=endpoints(listen), connect=endpoints(connect),
                          shared_memory=False if no_shm else None)


def _local_config(endpoint: str, *, listen: bool):
    from nvbm.messages.transport import SessionOptions, make_config

    ep = (endpoint,)
    return make_config(None, SessionOptions(mode="peer", listen=ep if listen else (), connect=() if listen else ep))


def _load_rig(rig: Path | None, recording: Path | None = None):
    from nvbm.messages.rig import load_rig

    if rig is None and recording is not None:
        rig = Path(recording) / "rig.toml"
    if rig is None:
        raise NvbmError("--rig RIG is required (the rig.toml of the vehicle pair)")
    return load_rig(rig)


# ----------------------------------------------------------------------------- commands


#: Suffix of a role whose liveliness token the player saw on its link session (through the rover's router).
VIA_LINK = " across the link"


def link_waits(opts):
    """With a link, the player waits for the front end's token to come *across the link* too (seen
    through the rover, not only on the UAV's own bus): until then the front end's link session is
    still connecting -- on a lossy link a TCP/Zenoh handshake can take seconds -- and its
    publishers would drop what the replay makes."""
    import dataclasses

    if "frontend" not in opts.wait_for:
        return opts
    return dataclasses.replace(opts, wait_for=(*opts.wait_for, f"frontend{VIA_LINK}"))


def cmd_play(recording: Path, *, rate: float = 1.0, local: str = DEFAULT_LOCAL, zenoh: Path | None = None,
             mode: str | None = None, connect: str | None = None, listen: str | None = None, no_shm: bool = False,
             rig: Path | None = None, prefix: str = "nvbm", uav: str = "uav", rover: str = "rover",
             wait_for: str = "frontend", wait_s: float = 180.0, events_topic: str | None = None,
             imu_topic: str | None = None, loop: bool = False, loop_s: float | None = None) -> int:
    """``nvbm play``: replay a recording of any readable format (events + IMU on the local bus, truth on the link).

    ``loop``: pass after pass with continuous time (:mod:`nvbm.play`), until stopped or, with
    ``loop_s``, that many seconds of replayed time (``loop_s`` implies ``loop``)."""
    from nvbm.messages.formats import open_any
    from nvbm.messages.transport import NodeIO, make_config, open_session

    from .play import PlayOptions, play

    check_rate(rate)
    check_seconds("--wait-s", wait_s, zero=True)
    check_seconds("--loop-s", loop_s)
    roles = parse_roles(wait_for)
    keys = _keys(prefix, uav, rover)
    rec = open_any(recording, rig, events_topic=events_topic, imu_topic=imu_topic)
    loop = loop or loop_s is not None
    if loop and not rec.imu().shape[0]:
        raise FlagError(f"--loop: {recording} has no IMU samples; a looped replay needs them (they pace it)")
    opts = PlayOptions(rate=rate, wait_for=roles, wait_s=wait_s, loop=loop, loop_s=loop_s)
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
        _settle()
        lio.announce()
        if link_cfg is None:
            res = play(rec, lio, None, keys, opts, stop, seen, started)
            lio.close()
        else:
            with open_session(link_cfg) as ks:
                kio = NodeIO(ks, keys, "play", uav)
                kio.watch_alive(lambda r, n, a: seen.update({(r, n): a, (f"{r}{VIA_LINK}", n): a}))
                kio.announce()
                res = play(rec, lio, kio, keys, link_waits(opts), stop, seen, started)
                time.sleep(0.2)  # let the last messages leave before the session closes
                kio.close()
            lio.close()
    print(json.dumps({"play": {"events": res.events, "imu": res.imu, "truth": res.truth, "wall_s": round(res.wall_s, 3),
                               "late_ms_max": round(res.late_ms_max, 2), "stopped": res.stopped,
                               "passes": res.passes}}), flush=True)
    return 0


def cmd_frontend(*, rig: Path | None, zenoh: Path | None = None, local: str = DEFAULT_LOCAL, stale_s: float = 0.25,
                 sync_s: float = 0.01,
                 mode: str | None = None,
                 connect: str | None = None, listen: str | None = None, no_shm: bool = False, prefix: str = "nvbm",
                 uav: str = "uav", rover: str = "rover") -> int:
    """``nvbm frontend``: the UAV's front end (local bus in, NVBMs / tracks / IMU to the rover)."""
    from nvbm.frontend.ltkf import LtkfConfig
    from nvbm.frontend.node import FrontendNode
    from nvbm.frontend.pipeline import FrontEndConfig
    from nvbm.messages.transport import NodeIO, make_config, open_session

    check_seconds("--stale-s", stale_s)
    check_seconds("--sync-s", sync_s, zero=True)
    r = _load_rig(rig)
    keys = _keys(prefix, uav, rover)
    stop = _stop_event()
    link_cfg = make_config(zenoh, _options(mode, listen, connect, no_shm))
    with open_session(link_cfg) as ks, open_session(_local_config(local, listen=True)) as ls:
        kio = NodeIO(ks, keys, "frontend", uav)
        lio = NodeIO(ls, keys, "frontend", uav)
        node = FrontendNode(r, keys, lio, kio, FrontEndConfig(ltkf=LtkfConfig(stale_s=stale_s)),
                            sync_s=sync_s)
        try:
            node.warm_up()  # before announcing: the player waits for the token, not for the first window
        except Exception:  # an odd rig must not stop the node; the first live window then pays instead
            log.exception("frontend: warm-up failed")
        _settle()
        kio.announce()
        lio.announce()
        try:
            node.run(stop)
        finally:
            print(json.dumps({"frontend": node.counters() | {"rx_errors": lio.rx_errors() + kio.rx_errors()},
                              "status": node.fe.status, "hops_ms": node.hops.summary()}, default=str), flush=True)
            guard = _exit_if_closing_hangs()
            kio.heartbeat("stopping", 0.0, node.counters())
            lio.close()
            kio.close()
    guard.cancel()
    return 0


def cmd_backend(*, rig: Path | None, zenoh: Path | None = None, estimators: str = "tdkf,smoother",
                name: str | None = None, mode: str | None = None, connect: str | None = None, listen: str | None = None, no_shm: bool = False,
                prefix: str = "nvbm", uav: str = "uav", rover: str = "rover") -> int:
    """``nvbm backend``: the rover's estimators (TDKF and/or fixed-lag smoother); the Zenoh hub."""
    from nvbm.backend.node import BackendNode, BackendNodeOptions
    from nvbm.messages.transport import NodeIO, make_config, open_session

    est = parse_estimators(estimators)
    r = _load_rig(rig)
    keys = _keys(prefix, uav, rover)
    opts = BackendNodeOptions(estimators=est)
    stop = _stop_event()
    with open_session(make_config(zenoh, _options(mode, listen, connect, no_shm))) as s:
        io = NodeIO(s, keys, "backend", name or rover)
        node = BackendNode(r, keys, io, opts)
        _settle()
        io.announce()
        try:
            node.run(stop)
        finally:
            print(json.dumps({"backend": node.all_counters() | {"published": node.seq, "rx_errors": io.rx_errors()},
                              "hops_ms": node.hops.summary()}), flush=True)
            guard = _exit_if_closing_hangs()
            io.close()
    guard.cancel()
    return 0


def cmd_station(out: Path, *, zenoh: Path | None = None, mode: str | None = None, connect: str | None = None,
                listen: str | None = None, no_shm: bool = False, prefix: str = "nvbm", uav: str = "uav",
                rover: str = "rover", view: str = "auto", record: bool = True, name: str = "ground") -> int:
    """``nvbm station``: the ground station (live view, MCAP recording, TUM files and report at the end)."""
    from nvbm.messages.outdir import ensure_dir
    from nvbm.messages.transport import NodeIO, make_config, open_session
    from nvbm.station.node import StationNode

    ensure_dir(out, kind="station")  # a bad --out fails here, before any session opens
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
        _settle()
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


def cmd_up(recording: str, out: Path, *, rate: float = 1.0, seed: int = 0, duration_s: float | None = None,
           estimators: str = "tdkf,smoother", offline: bool = True, live: bool = False,
           timeout_s: float | None = None, nice: dict[str, int] | None = None,
           realtime: int = UP_REALTIME, smoother_realtime: int | None = None, loop_s: float | None = None) -> int:
    """``nvbm up``: play, front end, back end and station as separate processes on localhost.

    ``realtime``: ``SCHED_RR`` priority of :data:`UP_REALTIME_NODES` where this process may use it
    (0: off); the smoother's ``smoother_realtime``, by default :data:`UP_SMOOTHER_BELOW` lower (at
    least 1; see :func:`up_priorities`). ``nice``: niceness
    increment per process (``play``, ``frontend``, ``backend``, ``smoother``, ``station``); default
    :data:`UP_NICE`, or :data:`UP_NICE_NO_REALTIME` when the filter's path is not real-time.
    ``loop_s``: the player replays the recording in a loop (``nvbm play --loop-s``) for that many
    seconds of replayed time. Every argument is checked before anything is simulated or started.
    """
    check_rate(rate)
    check_seconds("--duration", duration_s)
    check_seconds("--loop-s", loop_s)
    check_seconds("timeout_s", timeout_s)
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
    rt = realtime if realtime and realtime_permitted(realtime) else 0
    if realtime and not rt:
        log.warning("up: SCHED_RR not permitted here; the filter's path runs at the normal priority")
    rt_of = up_priorities(rt, smoother_realtime)
    out = Path(out).resolve()  # absolute before it crosses a process boundary
    out.mkdir(parents=True, exist_ok=True)
    rec_dir = resolve_recording(recording, out, seed=seed, duration_s=duration_s).resolve()
    from nvbm.messages.recording import open_recording

    rec = open_recording(rec_dir)
    t0, t1 = rec.duration_s()
    rig = str(rec_dir / "rig.toml")
    _compile_front_end(rec.rig)
    hub = f"tcp/127.0.0.1:{free_port()}"
    local = f"tcp/127.0.0.1:{free_port()}"
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    live_dir = out / "live"
    common = ["--no-shm", "--prefix", "nvbm"]
    specs = [("backend", ["--rig", rig, "--mode", "router", "--listen", hub, "--estimators", "tdkf", *common])]
    if "smoother" in est:  # its own process: a GTSAM update holds the GIL and would delay the filter
        specs.append(("smoother", ["--rig", rig, "--mode", "client", "--connect", hub, "--estimators", "smoother",
                                   "--name", "rover-smoother", *common]))
    specs += [
        ("station", ["--out", str(live_dir), "--mode", "client", "--connect", hub,
                     "--view", "tty" if live else "none", *common]),
        ("frontend", ["--rig", rig, "--mode", "client", "--connect", hub, "--local", local, *common]),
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
            role = "backend" if name == "smoother" else name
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

        res = run_offline(rec, out / "offline", estimators=tuple(e for e in ESTIMATORS),
                          overwrite=True)  # an earlier up's offline run is replaced
        off = res.report
    prio = "no real-time class"
    if rt:
        prio = f"front end, back end, station SCHED_RR {rt}" + (
            f", smoother {rt_of.get('smoother', 'normal class')}" if "smoother" in est else "")
    prio += "; niceness " + (", ".join(f"{k} {v:+d}" for k, v in nice.items() if v) or "default")
    text = comparison_text(report, off, rate=rate) + f"\npriorities: {prio}"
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
    p.add_argument("--nice", type=int, default=0,
                   help="niceness increment of this node's process (e.g. 5: below the filter's path; "
                        "negative needs root)")
    p.add_argument("--realtime", type=int, default=0, metavar="PRIO",
                   help="run this node's threads SCHED_RR at PRIO 1-99 (the filter's path under load; needs root, "
                        "CAP_SYS_NICE or RLIMIT_RTPRIO; a warning where not permitted); 0: off (default)")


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
    p.add_argument("--wait-s", type=float, default=180.0,
                   help="seconds to wait for them, then start anyway (default 180: a front end's first start "
                        "compiles its kernels, about a minute; `nvbm compile` does it beforehand)")
    p.add_argument("--events-topic", default=None, help="ROS bags: the dvs_msgs/EventArray topic (default: by type)")
    p.add_argument("--imu-topic", default=None, help="ROS bags: the sensor_msgs/Imu topic (default: by type)")
    p.add_argument("--loop", action="store_true",
                   help="replay the recording again and again with continuous time (each pass shifted by the "
                        "recording's span plus one IMU interval: no node sees a restart), until stopped")
    p.add_argument("--loop-s", type=float, default=None, metavar="S",
                   help="loop for S seconds of replayed time, then stop (implies --loop)")
    _link_args(p)
    p.set_defaults(func=_prioritised(lambda a: cmd_play(a.recording, rate=a.rate, local=a.local, rig=a.rig,
                                                  wait_for=a.wait_for, wait_s=a.wait_s, events_topic=a.events_topic,
                                                  imu_topic=a.imu_topic, loop=a.loop, loop_s=a.loop_s,
                                                  **_link_kw(a))))

    p = sub.add_parser("frontend", help="UAV front end: events -> NVBMs and LTKF tracks, to the rover")
    p.add_argument("--rig", type=Path, required=True)
    p.add_argument("--local", default=DEFAULT_LOCAL, help=f"local bus endpoint to listen on ({DEFAULT_LOCAL})")
    p.add_argument("--stale-s", type=float, default=0.25,
                   help="back-end estimates older than this are not used: gyro-only LTKF (default 0.25 s)")
    p.add_argument("--sync-s", type=float, default=0.01,
                   help="wait this long for the back end's answer to the previous IMU sample (default 0.01 s)")
    _link_args(p)
    p.set_defaults(func=_prioritised(lambda a: cmd_frontend(rig=a.rig, local=a.local, stale_s=a.stale_s,
                                                            sync_s=a.sync_s, **_link_kw(a))))

    p = sub.add_parser("backend", help="rover back end: PnP/Madgwick/TDKF and the fixed-lag smoother")
    p.add_argument("--rig", type=Path, required=True)
    p.add_argument("--estimators", default="tdkf,smoother", help="comma list (default tdkf,smoother)")
    p.add_argument("--name", default=None, help="node name in its liveliness token (default: the rover's)")
    _link_args(p)
    p.set_defaults(func=_prioritised(lambda a: cmd_backend(rig=a.rig, estimators=a.estimators, name=a.name,
                                                           **_link_kw(a))))

    p = sub.add_parser("station", help="ground station: live view, MCAP recording, TUM files and report")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--view", choices=("auto", "tty", "log", "none"), default="auto")
    p.add_argument("--no-record", action="store_true", help="no MCAP recording")
    p.add_argument("--rig", type=Path, default=None, help="accepted for symmetry; the station needs no rig")
    _link_args(p)
    p.set_defaults(func=_prioritised(lambda a: cmd_station(a.out, view=a.view, record=not a.no_record,
                                                           **_link_kw(a))))

    p = sub.add_parser("up", help="play + frontend + backend + station as processes on localhost; compare")
    p.add_argument("recording", help="recording folder or scenario name")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--rate", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0, help="scenario seed")
    p.add_argument("--duration", type=float, default=None, help="scenario seconds")
    p.add_argument("--estimators", default="tdkf,smoother")
    p.add_argument("--no-offline", action="store_true", help="skip the offline run used for the comparison")
    p.add_argument("--live", action="store_true", help="show the station's live view")
    p.add_argument("--realtime", type=int, default=UP_REALTIME, metavar="PRIO",
                   help=f"SCHED_RR priority of the front end, back end and station where permitted, the "
                        f"smoother's {UP_SMOOTHER_BELOW} lower (default {UP_REALTIME}; 0: off)")
    p.add_argument("--smoother-realtime", type=int, default=None, metavar="PRIO",
                   help=f"the smoother's SCHED_RR priority with --realtime (default {UP_SMOOTHER_BELOW} below it; "
                        f"0: the normal class); above --realtime it comes first, at the filter's expense")
    p.add_argument("--nice", default=None, metavar="NODE=N,...",
                   help="niceness increments, e.g. smoother=5 (default: none, or smoother=5 without --realtime)")
    p.add_argument("--loop-s", type=float, default=None, metavar="S",
                   help="the player replays the recording in a loop for S seconds (nvbm play --loop-s): a long "
                        "run from a short recording (bench/soak.py)")
    p.set_defaults(func=lambda a: cmd_up(a.recording, a.out, rate=a.rate, seed=a.seed, duration_s=a.duration,
                                         estimators=a.estimators, offline=not a.no_offline, live=a.live,
                                         realtime=a.realtime, smoother_realtime=a.smoother_realtime,
                                         nice=parse_nice(a.nice), loop_s=a.loop_s))


NODE_COMMANDS = ("play", "frontend", "backend", "station")


#: How long a node's Zenoh sessions may take to close after its summary is out (then the process ends).
CLOSE_TIMEOUT_S = 5.0
_OWN_PROCESS = False  # set by run_command() when this process is the node itself


def _exit_if_closing_hangs(timeout_s: float = CLOSE_TIMEOUT_S) -> threading.Timer:
    """Armed once a node's outputs are written, before its sessions close: if closing takes longer than
    ``timeout_s`` (Zenoh waiting on a link that drops packets: measured, a front end still closing 15 s
    after SIGINT under 20 % loss), the process ends with status 0 -- nothing is left to lose. Only in
    the node's own process (:func:`run_command` sets ``_OWN_PROCESS``), never a caller's. Cancel it when the
    close returns."""
    def give_up() -> None:
        log.warning("closing the Zenoh sessions took over %.0f s (a lossy or dead link?)%s", timeout_s,
                    "; exiting" if _OWN_PROCESS else "")
        if _OWN_PROCESS:  # never a caller's process (tests, nvbm up's own code)
            exit_node(0)

    timer = threading.Timer(timeout_s, give_up)
    timer.daemon = True
    timer.start()
    return timer


def run_command(args: argparse.Namespace, argv: list[str] | None) -> int:
    """Run a parsed command (``args.func``). A node command run as a process of its own (``argv`` None:
    from the command line, not a caller's ``main([...])``) marks the process as the node's
    (``_OWN_PROCESS``, for :func:`_exit_if_closing_hangs`) and ends it with :func:`exit_node`."""
    global _OWN_PROCESS
    _OWN_PROCESS = args.command in NODE_COMMANDS and argv is None
    rc = int(args.func(args))
    if _OWN_PROCESS:
        exit_node(rc)
    return rc


def exit_node(rc: int) -> None:
    """End a node's process without interpreter finalisation, once its outputs are written and its
    sessions closed: Zenoh's native runtime can block finalisation on a lossy link (measured: about
    1 run in 10 under 20 % packet loss, the front end still alive 15 s after printing its summary)."""
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m nvbm.distributed")
    parser.add_argument("-v", "--verbose", action="count", default=0)
    sub = parser.add_subparsers(dest="command", required=True)
    add_commands(sub)
    args = parser.parse_args(argv)
    level = (logging.WARNING, logging.INFO, logging.DEBUG)[min(args.verbose, 2)]
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return run_command(args, argv)
    except NvbmError as exc:
        print(f"nvbm: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
