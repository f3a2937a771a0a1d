"""The node commands: ``nvbm play | frontend | backend | station``, and their process entry point.

Each command is a plain typed function returning an exit code (the argparse subcommands are in
:mod:`nvbm.cli`); :func:`run_command` runs a parsed one, :func:`main` is ``python -m
nvbm.distributed ROLE ...``, what ``nvbm up`` spawns.

Every node takes ``--zenoh CONFIG`` (a JSON5 file, ``deploy/*.json5``, :data:`DEPLOY` in an
install) and the overrides ``--mode``, ``--listen``, ``--connect``, ``--no-shm``;
``--prefix/--uav/--rover`` name the keys. The UAV's same-host bus (``events`` and raw ``imu`` from
the player to the front end) is a second, local-only session: the front end listens on ``--local``
(default ``tcp/127.0.0.1:7448``), the player connects to it, and nothing on it is routed to the
rover. Flags are checked (:mod:`nvbm.flags`) before a recording is read or a session opened.

A node stops cleanly on SIGINT/SIGTERM: its loop ends, its Zenoh entities are undeclared and its
session closed (``with``), the station writes its outputs. Its priorities (``--nice``,
``--realtime``) are :mod:`nvbm.scheduling`'s.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path

from nvbm.messages.errors import NvbmError

from .flags import (FlagError, calibration_mode, check_calibration, check_rate, check_rover_model, check_seconds,
                    parse_estimators, parse_roles)
from .scheduling import settle

log = logging.getLogger(__name__)

DEFAULT_LOCAL = "tcp/127.0.0.1:7448"
#: the packaged Zenoh configs, systemd units and netns script (``deploy/`` installed as ``nvbm.deploy``:
#: no source checkout needed; ``nvbm deploy-dir`` prints it)
DEPLOY = Path(__import__("nvbm.deploy", fromlist=["_"]).__file__).resolve().parent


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
    from nvbm.messages.keys import Keys

    return Keys(prefix, uav, rover)


def _options(mode: str | None, listen: str | None, connect: str | None, no_shm: bool):
    from nvbm.messages.transport import SessionOptions, endpoints

    return SessionOptions(mode=mode, listen=endpoints(listen), connect=endpoints(connect),
                          shared_memory=False if no_shm else None)


def _link_config(zenoh: Path | None, opts, pki: Path | None, role: str, name: str, keys):
    """The link session's config: ``zenoh`` with the overrides, made secure with ``--pki`` (:mod:`nvbm.secure`:
    TLS, mutual TLS, the certificate ``ROLE/name`` -- refused when it is not this node's -- and on a
    router the access control)."""
    from nvbm.messages.transport import make_config

    cfg = make_config(zenoh, opts)
    if pki is not None:
        from .secure import secure_config

        secure_config(cfg, pki, role, name, keys)
    return cfg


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
             wait_for: str | None = None, wait_s: float = 180.0, events_topic: str | None = None,
             imu_topic: str | None = None, loop: bool = False, loop_s: float | None = None, role: str = "uav",
             rover_imu_topic: str | None = None, pki: Path | None = None, clock_offset_s: float = 0.0) -> int:
    """``nvbm play``: replay a recording of any readable format (events + IMU on the local bus, truth on the link).

    ``loop``: pass after pass with continuous time (:mod:`nvbm.play`), until stopped or, with
    ``loop_s``, that many seconds of replayed time (``loop_s`` implies ``loop``). ``role``: ``uav``
    (the UAV's sensors; never a rover key) or ``rover`` (:func:`cmd_play_rover`: only the rover's IMU,
    on the rover's bus)."""
    if role not in PLAY_ROLES:
        raise FlagError(f"--role {role!r}: expected one of {', '.join(PLAY_ROLES)}")
    if role == "rover":
        return cmd_play_rover(recording, rate=rate, zenoh=zenoh, mode=mode, connect=connect, listen=listen,
                              no_shm=no_shm, rig=rig, prefix=prefix, uav=uav, rover=rover,
                              wait_for="backend" if wait_for is None else wait_for, wait_s=wait_s,
                              rover_imu_topic=rover_imu_topic, loop=loop or loop_s is not None, pki=pki,
                              clock_offset_s=clock_offset_s)
    if clock_offset_s:
        raise FlagError("--clock-offset-s: only with --role rover (it shifts the rover IMU's clock)")
    if rover_imu_topic is not None:
        raise FlagError("--rover-imu-topic: only with --role rover (the UAV's player never publishes the rover's IMU)")
    if wait_for is None:
        wait_for = "frontend"
    from nvbm.messages.formats import open_any
    from nvbm.messages.transport import NodeIO, open_session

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
        link_cfg = _link_config(zenoh, _options(mode or "client", listen, connect, no_shm), pki, "play", uav, keys)
    with open_session(_local_config(local, listen=False)) as ls:
        lio = NodeIO(ls, keys, "play", uav, bus="local")
        lio.watch_alive(lambda r, n, a: seen.__setitem__((r, n), a))
        settle()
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


#: ``nvbm play --role``: whose sensors the player replays.
PLAY_ROLES = ("uav", "rover")


def cmd_play_rover(recording: Path, *, rate: float = 1.0, zenoh: Path | None = None, mode: str | None = None,
                   connect: str | None = None, listen: str | None = None, no_shm: bool = False,
                   rig: Path | None = None, prefix: str = "nvbm", uav: str = "uav", rover: str = "rover",
                   wait_for: str = "backend", wait_s: float = 180.0, rover_imu_topic: str | None = None,
                   loop: bool = False, pki: Path | None = None, clock_offset_s: float = 0.0) -> int:
    """``nvbm play --role rover``: the rover-side player -- the recording's rover IMU on ``<rover>/rover_imu``
    (the rover's bus: ``--zenoh``/``--connect`` as for the back end), paced like the UAV's player
    (:func:`nvbm.play.play_rover`); its node role is ``rover_play`` under the rover's name (a rover
    process: messages/keys.py's tables)."""
    from nvbm.messages.formats import open_any
    from nvbm.messages.transport import NodeIO, open_session

    from .play import PlayOptions, play_rover

    check_rate(rate)
    check_seconds("--wait-s", wait_s, zero=True)
    _check_clock_offset(clock_offset_s)
    if loop:
        raise FlagError("--loop: not with --role rover (the rover player replays the recording once)")
    roles = parse_roles(wait_for)
    keys = _keys(prefix, uav, rover)
    rec = open_any(recording, rig, rover_imu_topic=rover_imu_topic)
    if rec.rover_imu() is None:
        raise FlagError(f"--role rover: {recording} has no rover IMU; expected a rover_imu.txt (ECD folder), a "
                        "rover_imu/ group (HDF5) or --rover-imu-topic (ROS bag), and the rig's [rover_imu]")
    opts = PlayOptions(rate=rate, wait_for=roles, wait_s=wait_s)
    stop = _stop_event()
    seen: dict = {}

    def started() -> None:
        print(json.dumps({"play_start": {"role": "rover", "rate": rate, "wall_time": time.time()}}), flush=True)

    cfg = _link_config(zenoh, _options(mode, listen, connect, no_shm), pki, "rover_play", rover, keys)
    with open_session(cfg) as s:
        io = NodeIO(s, keys, "rover_play", rover)
        io.watch_alive(lambda r, n, a: seen.__setitem__((r, n), a))
        settle()
        io.announce()
        res = play_rover(rec, io, keys, opts, stop, seen, started, clock_offset_s=clock_offset_s)
        time.sleep(0.2)  # let the last messages leave before the session closes
        io.close()
    print(json.dumps({"play": {"role": "rover", "rover_imu": res.rover_imu, "wall_s": round(res.wall_s, 3),
                               "late_ms_max": round(res.late_ms_max, 2), "stopped": res.stopped}}), flush=True)
    return 0


def cmd_frontend(*, rig: Path | None, zenoh: Path | None = None, local: str = DEFAULT_LOCAL, stale_s: float = 0.25,
                 sync_s: float = 0.01,
                 mode: str | None = None,
                 connect: str | None = None, listen: str | None = None, no_shm: bool = False, prefix: str = "nvbm",
                 uav: str = "uav", rover: str = "rover", pki: Path | None = None, roi: bool = True,
                 source: str | None = None, record: Path | None = None, shed: bool = False) -> int:
    """``nvbm frontend``: the UAV's front end (local bus in, NVBMs / tracks / IMU to the rover).

    ``roi=False`` (``--no-roi``): no region-of-interest gating (on by default). ``source``: a live input read by a
    child process that publishes on the local bus (:mod:`nvbm.frontend.livesource`: ``dv[:SERIAL]``,
    ``dvnet://HOST:PORT[?imu=PORT]``); None: the local bus's own publishers (``nvbm play``).
    ``record``: with ``source``, the raw input also goes to ``record/part-NNN`` (ECD folders, one per
    connection and per 10 s). ``shed=True`` (``--shed``): shed load when events come faster than
    they can be processed (:class:`~nvbm.frontend.node.ShedController`); off, the node falls behind real
    time rather than drop events (the inbox is measured and reported either way)."""
    from nvbm.frontend.ltkf import LtkfConfig
    from nvbm.frontend.node import FrontendNode, ShedConfig
    from nvbm.frontend.pipeline import FrontEndConfig
    from nvbm.messages.transport import NodeIO, open_session

    check_seconds("--stale-s", stale_s)
    check_seconds("--sync-s", sync_s, zero=True)
    r = _load_rig(rig)
    keys = _keys(prefix, uav, rover)
    live = _live_source(source, record, r, Path(rig), local, prefix, uav, rover)
    stop = _stop_event()
    link_cfg = _link_config(zenoh, _options(mode, listen, connect, no_shm), pki, "frontend", uav, keys)
    with open_session(link_cfg) as ks, open_session(_local_config(local, listen=True)) as ls:
        kio = NodeIO(ks, keys, "frontend", uav)
        lio = NodeIO(ls, keys, "frontend", uav, bus="local")
        node = FrontendNode(r, keys, lio, kio, FrontEndConfig(ltkf=LtkfConfig(stale_s=stale_s), roi_gating=roi),
                            sync_s=sync_s, shed=ShedConfig(enabled=shed))
        try:
            node.warm_up()  # before announcing: the player waits for the token, not for the first window
        except Exception:  # an odd rig must not stop the node; the first live window then pays instead
            log.exception("frontend: warm-up failed")
        settle()
        kio.announce()
        lio.announce()
        if live is not None:
            node.source = live
            live.start()
        try:
            node.run(stop)
        finally:
            if live is not None:
                live.stop()
            print(json.dumps({"frontend": node.counters() | {"rx_errors": lio.rx_errors() + kio.rx_errors()},
                              "status": node.fe.status, "hops_ms": node.hops.summary(),
                              **({"source": live.status()} if live is not None else {})}, default=str), flush=True)
            guard = _exit_if_closing_hangs()
            kio.heartbeat("stopping", 0.0, node.counters())
            lio.close()
            kio.close()
    guard.cancel()
    return 0


def _live_source(source: str | None, record: Path | None, rig, rig_path: Path, local: str, prefix: str, uav: str,
                 rover: str):
    """The :class:`~nvbm.frontend.livesource.SourceSupervisor` of ``--source`` (None without one), checked
    before any session opens: the spec, a DV camera's presence (``discover()``), ``--record``'s folder."""
    if source is None:
        if record is not None:
            raise FlagError("--record: only with --source (a replay's input is already on disk)")
        return None
    from nvbm.frontend.livesource import (SourceSupervisor, check_camera, check_record_dir, child_argv, clock_note,
                                          parse_source)

    spec = parse_source(source)
    if spec.kind == "dv":
        log.info("frontend: camera %s found", check_camera(spec))
    note = clock_note(spec, rig.camera_imu.time_offset_s)
    if note:
        log.warning("frontend: %s", note)
    if record is not None:
        check_record_dir(record)

    def on_change(status: dict) -> None:
        print(json.dumps({"source": status}, default=str), flush=True)

    return SourceSupervisor(lambda gen: child_argv(spec, rig=rig_path.resolve(), local=local, generation=gen,
                                                   prefix=prefix, uav=uav, rover=rover, record=record),
                            on_change=on_change)


def cmd_backend(*, rig: Path | None, zenoh: Path | None = None, estimators: str = "tdkf,smoother",
                calibration: str | None = None, name: str | None = None, mode: str | None = None, connect: str | None = None, listen: str | None = None, no_shm: bool = False,
                prefix: str = "nvbm", uav: str = "uav", rover: str = "rover", pki: Path | None = None,
                rover_model: str | None = None, clock_offset_s: float = 0.0) -> int:
    """``nvbm backend``: the rover's estimators (TDKF and/or fixed-lag smoother); the Zenoh hub."""
    from nvbm.backend.node import BackendNode, BackendNodeOptions
    from nvbm.messages.transport import NodeIO, open_session

    est = parse_estimators(estimators)
    check_calibration(calibration)
    _check_clock_offset(clock_offset_s)
    check_rover_model(rover_model)
    r = _load_rig(rig)
    from nvbm.backend.rover_live import live_rover_model

    keys = _keys(prefix, uav, rover)
    opts = BackendNodeOptions(estimators=est, calibration=calibration_mode(calibration, r),
                              rover_model=live_rover_model(rover_model, r), clock_offset_s=clock_offset_s)
    log.info("backend: calibration %s", opts.calibration)
    cfg = _link_config(zenoh, _options(mode, listen, connect, no_shm), pki, "backend", name or rover, keys)
    stop = _stop_event()
    with open_session(cfg) as s:
        io = NodeIO(s, keys, "backend", name or rover)
        node = BackendNode(r, keys, io, opts)
        settle()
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


def _check_clock_offset(v: float) -> None:
    import math

    if not (isinstance(v, (int, float)) and math.isfinite(v) and abs(v) <= 1e6):
        raise FlagError(f"--clock-offset-s {v!r}: expected a finite number of seconds")


def cmd_station(out: Path, *, zenoh: Path | None = None, mode: str | None = None, connect: str | None = None,
                listen: str | None = None, no_shm: bool = False, prefix: str = "nvbm", uav: str = "uav",
                rover: str = "rover", view: str = "auto", record: bool = True, name: str = "ground",
                pki: Path | None = None, rig: Path | None = None, foxglove: str | None = None) -> int:
    """``nvbm station``: the ground station (live view, MCAP recording, TUM files and report at the end;
    ``foxglove``: ``[HOST:]PORT`` of the live Foxglove server)."""
    from nvbm.messages.outdir import ensure_dir
    from nvbm.messages.transport import NodeIO, open_session
    from nvbm.station.foxglove import parse_bind
    from nvbm.station.node import StationNode

    bind = parse_bind(foxglove) if foxglove is not None else None
    if bind is not None and rig is None:
        raise NvbmError("--foxglove needs --rig RIG: the LEDs and the camera of the live 3D scene come from the rig")
    rig_obj = _load_rig(rig) if rig is not None else None
    ensure_dir(out, kind="station")  # a bad --out fails here, before any session opens
    keys = _keys(prefix, uav, rover)
    cfg = _link_config(zenoh, _options(mode, listen, connect, no_shm), pki, "station", name, keys)
    live = None
    if bind is not None:  # a port in use fails here too
        from nvbm.station.foxglove import LiveServer

        live = LiveServer(*bind)
    stop = _stop_event()
    show = None
    if view == "tty" or (view == "auto" and sys.stdout.isatty()):
        def show(text: str) -> None:
            sys.stdout.write("\x1b[H\x1b[J" + text + "\n")
            sys.stdout.flush()
    elif view == "log":
        def show(text: str) -> None:
            print(text + "\n", flush=True)
    with open_session(cfg) as s:
        io = NodeIO(s, keys, "station", name)
        node = StationNode(keys, io, out, record=record, view=show, rig=rig_obj, foxglove=live)
        if node.live is not None:
            print(f"nvbm station: Foxglove live view on {node.live.url}", file=sys.stderr, flush=True)
        settle()
        io.announce()
        try:
            node.run(stop)
        finally:
            io.close()
            rep = node.finish()
    summary = {k: rep.get(k) for k in ("estimates", "latency_ms", "rx_errors")}
    print(json.dumps({"station": summary}), flush=True)
    return 0



NODE_COMMANDS = ("play", "frontend", "backend", "station")


#: How long a node's Zenoh sessions may take to close after its summary is out (then the process ends).
CLOSE_TIMEOUT_S = 5.0
_OWN_PROCESS = False  # set by run_command() when this process is the node itself


def _exit_if_closing_hangs(timeout_s: float = CLOSE_TIMEOUT_S) -> threading.Timer:
    """Armed once a node's outputs are written, before its sessions close: if closing takes longer than
    ``timeout_s`` (Zenoh can keep waiting on a link that drops packets), the process ends with
    status 0 -- nothing is left to lose. Only in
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
    sessions closed: Zenoh's native runtime can block finalisation on a lossy link
    (tests/distributed/test_netns_faults.py)."""
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def main(argv: list[str] | None = None) -> int:
    """``python -m nvbm.distributed ROLE ...`` (what ``nvbm up`` spawns): the node commands and ``up``
    without the rest of the CLI."""
    from .cli import add_node_commands

    parser = argparse.ArgumentParser(prog="python -m nvbm.distributed")
    parser.add_argument("-v", "--verbose", action="count", default=0)
    sub = parser.add_subparsers(dest="command", required=True)
    add_node_commands(sub)
    args = parser.parse_args(argv)
    level = (logging.WARNING, logging.INFO, logging.DEBUG)[min(args.verbose, 2)]
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return run_command(args, argv)
    except NvbmError as exc:
        print(f"nvbm: error: {exc}", file=sys.stderr)
        return 2
