"""``nvbm <command>``: the command line.

Each command is a plain typed function returning an exit code, callable from tests; argparse only
lives in :func:`main`. ``-v``/``-q`` map to logging levels; the library itself installs no handlers.
Imports of the heavy packages happen inside the commands so that ``nvbm --help`` stays fast.

The node commands and ``nvbm up`` (:mod:`nvbm.nodes`, :mod:`nvbm.up`) are registered by
:func:`add_node_commands`, which ``python -m nvbm.distributed`` shares.

Every command that writes a folder (``sim``, ``run``, ``calibrate``, ``demo``, ``convert``, ``up``) follows one rule
(:mod:`messages.outdir`): a non-empty ``--out`` is refused unless ``--force``, and ``--force``
replaces only a folder nvbm wrote; the output is built beside its final name and renamed into place
when complete; an output that is, holds or lies inside an input is refused.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from nvbm.messages.errors import NvbmError

log = logging.getLogger("nvbm")


def _progress_bar(desc: str, enabled: bool = True):
    """A tqdm bar driven by ``(done, total)`` calls (seconds of recording); no-op when disabled."""
    if not enabled:
        return None, lambda: None
    from tqdm import tqdm

    bar = tqdm(total=100.0, desc=desc, unit="%", bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining}",
               file=sys.stderr, leave=False)

    def update(done: float, total: float) -> None:
        bar.n = min(100.0, 100.0 * done / total) if total > 0 else 100.0
        bar.refresh()

    return update, bar.close


# ----------------------------------------------------------------------------- commands


def cmd_sim(scenario: str | None, out: Path | None, *, seed: int = 0, duration_s: float | None = None,
            fmt: str = "txt", list_only: bool = False, overwrite: bool = False, progress: bool = True,
            miscalibrate: bool = False, calibration_seed: int | None = None,
            calibration_scale: float | None = None, texture_rate_mevs: float | None = None) -> int:
    """``nvbm sim``: write a simulated recording (or list the scenarios); ``overwrite`` is ``--force``;
    ``miscalibrate`` writes rig.toml with seeded calibration errors and the truth as rig_true.toml;
    ``texture_rate_mevs`` (``--texture-rate``) overrides the scenario's textured-ground event rate."""
    from nvbm.sim import list_scenarios, run_sim

    from .flags import check_calibration_flags

    check_calibration_flags(miscalibrate, calibration_seed, calibration_scale)

    if list_only or scenario is None:
        for name, desc in list_scenarios():
            print(f"{name:14s} {desc}")
        return 0
    if out is None:
        raise NvbmError("nvbm sim: --out DIR is required")
    out = Path(out)
    update, close = _progress_bar(f"sim {scenario}", progress)
    try:
        path = run_sim(scenario, out, seed=seed, duration_s=duration_s, fmt=fmt,
                       progress=(lambda f: update(f, 1.0)) if update else False, overwrite=overwrite,
                       miscalibrate=miscalibrate, calibration_seed=calibration_seed,
                       calibration_scale=calibration_scale, texture_rate_mevs=texture_rate_mevs)
    finally:
        close()
    files = sorted(p.name for p in Path(path).iterdir() if not p.name.startswith("."))
    print(f"wrote {path}: {', '.join(files)}")
    return 0


def cmd_run(recording: Path, out: Path, *, rig: Path | None = None, estimators: str | None = None,
            plots: bool = True, events_topic: str | None = None, imu_topic: str | None = None,
            progress: bool = True, force: bool = False, allow_gaps: bool = False, calibration: str | None = None,
            rover_imu_topic: str | None = None, rover_model: str | None = None, roi: bool = True) -> int:
    """``nvbm run``: the offline pipeline over a recording (any readable format); ``force`` replaces
    an earlier nvbm output in ``out``; ``calibration``: ``fixed``, ``online`` or ``None`` (online when
    the rig declares ``[uncertainty]``); ``roi=False`` (``--no-roi``): no region-of-interest gating."""
    from nvbm.frontend.pipeline import FrontEndConfig
    from nvbm.messages.formats import open_any
    from nvbm.messages.outdir import check_disjoint, check_out_dir

    from .flags import calibration_mode, check_calibration, check_rover_model
    from .runner import parse_estimators, run_offline

    est = parse_estimators(estimators)
    check_calibration(calibration)
    check_rover_model(rover_model)
    check_disjoint([recording, rig], [out])
    check_out_dir(out, force=force)  # before the recording is opened; run_offline checks again
    rec = open_any(recording, rig, events_topic=events_topic, imu_topic=imu_topic, rover_imu_topic=rover_imu_topic)
    update, close = _progress_bar(f"run {Path(recording).name}", progress)
    try:
        res = run_offline(rec, out, estimators=est, progress=update, plots=plots, overwrite=force,
                          allow_gaps=allow_gaps, calibration=calibration_mode(calibration, rec.rig),
                          rover_model=rover_model, frontend_config=FrontEndConfig(roi_gating=roi))
    finally:
        close()
    print(_summary(res))
    return 0


def cmd_demo(out: Path, *, seed: int = 0, duration_s: float | None = None, progress: bool = True,
             force: bool = False) -> int:
    """``nvbm demo``: simulate the paper's square trajectory, run the pipeline on it, show the results.

    ``out`` gets ``recording/`` and ``run/``; a non-empty ``out`` needs ``force`` (``make demo``
    passes ``--force``), which clears it first when nvbm wrote it."""
    from nvbm.messages.outdir import prepare_dir
    from nvbm.messages.recording import open_recording
    from nvbm.sim import run_sim

    from .runner import ESTIMATORS, run_offline

    out = prepare_dir(out, kind="demo", force=force)
    rec_dir = out / "recording"
    update, close = _progress_bar("simulating paper-square", progress)
    try:
        run_sim("paper-square", rec_dir, seed=seed, duration_s=duration_s, fmt="npz",
                progress=(lambda f: update(f, 1.0)) if update else False)
    finally:
        close()
    print(f"simulated paper-square (seed {seed}) -> {rec_dir}")
    update, close = _progress_bar("running the pipeline", progress)
    try:
        res = run_offline(open_recording(rec_dir), out / "run", estimators=ESTIMATORS, progress=update, plots=True)
    finally:
        close()
    print(_summary(res))
    return 0


def cmd_convert(inp: Path, out: Path, *, fmt: str = "ecd", rig: Path | None = None, events_topic: str | None = None,
                imu_topic: str | None = None, overwrite: bool = False, progress: bool = True,
                rover_imu_topic: str | None = None) -> int:
    """``nvbm convert``: any readable recording -> an ECD folder, ``events.npz`` folder or HDF5 file;
    ``overwrite`` is ``--force`` (alias ``--overwrite``)."""
    from .convert import convert

    update, close = _progress_bar(f"convert {Path(inp).name}", progress)
    try:
        path = convert(inp, out, fmt=fmt, rig=rig, events_topic=events_topic, imu_topic=imu_topic,
                       rover_imu_topic=rover_imu_topic, progress=update, overwrite=overwrite)
    finally:
        close()
    print(f"wrote {path}")
    return 0


def cmd_calibrate(recording: Path, out: Path, *, rig: Path, start_s: float | None = None,
                  duration_s: float | None = None, plots: bool = True, events_topic: str | None = None,
                  imu_topic: str | None = None, progress: bool = True, force: bool = False,
                  allow_gaps: bool = False) -> int:
    """``nvbm calibrate``: batch self-calibration over a recording (or a part of it) into ``out``
    (:mod:`nvbm.calibrate`): the refined ``rig.toml``, ``report.json``/``report.md`` and a plot."""
    from nvbm.messages.formats import open_any
    from nvbm.messages.outdir import check_disjoint, check_out_dir

    from .calibrate import calibrate
    from .flags import check_seconds

    check_seconds("--start-s", start_s, zero=True)
    check_seconds("--duration-s", duration_s)
    check_disjoint([recording, rig], [out])
    check_out_dir(out, force=force)  # before the recording is opened; calibrate checks again
    rec = open_any(recording, rig, events_topic=events_topic, imu_topic=imu_topic)
    update, close = _progress_bar(f"calibrate {Path(recording).name}: front end", progress)
    solve = {"update": None, "close": lambda: None}

    def solve_progress(it: float, n: float) -> None:
        if solve["update"] is None:
            close()
            solve["update"], solve["close"] = _progress_bar("calibrate: solve", progress)
        if solve["update"] is not None:
            solve["update"](it, n)

    try:
        final, rep = calibrate(rec, out, start_s=start_s, duration_s=duration_s, allow_gaps=allow_gaps,
                               overwrite=force, plots=plots, progress=update,
                               solve_progress=solve_progress if progress else None)
    finally:
        close()
        solve["close"]()
    print(_calibration_summary(final, rep))
    return 0


def _calibration_summary(final: Path, rep: dict) -> str:
    b, a = rep["residuals"]["before"], rep["residuals"]["after"]
    rms = lambda r: "n/a" if r["rms_px"] is None else f"{r['rms_px']:.3f} px"  # noqa: E731
    lines = [f"calibrated over {rep['t_span_s'][1] - rep['t_span_s'][0]:.2f} s ({rep['keyframes']} keyframes) "
             f"in {rep['wall_s']:.1f} s",
             f"reprojection RMS: input rig {rms(b)}, refined rig {rms(a)}"]
    for p in rep["parameters"]:
        s = p["sigma_posterior"]
        lines.append(f"  {p['name']:18s} {p['correction']:+.4g} {p['unit']}"
                     f"  (posterior sigma {'n/a' if s is None else f'{s:.3g}'}, prior {p['sigma_prior']:.3g})")
    n_warn = len(rep["warnings"]) + len(rep["unobserved"]) + len(rep["doubtful"])
    if n_warn:
        lines.append(f"{n_warn} warning{'s' if n_warn != 1 else ''} (report.md): "
                     + "; ".join(w["message"].split(":")[0] for w in rep["warnings"])
                     + ("; unobserved: " + ", ".join(rep["unobserved"]) if rep["unobserved"] else "")
                     + ("; observed but not excited: " + ", ".join(rep["doubtful"]) if rep["doubtful"] else ""))
    lines.append(f"wrote {final}: rig.toml, report.json, report.md" + (", calibration.png" if rep.get("plot") else ""))
    return "\n".join(lines)


def _summary(res) -> str:
    r = res.report
    lines = [
        f"{res.recording_s:.2f} s of recording, {res.n_events:,} events in {res.wall_s:.1f} s "
        f"({res.realtime_factor:.1f}x real time)",
        f"NVBMs: {res.n_nvbm:,} rows, tracks: {res.n_track_rows:,} rows",
    ]
    from nvbm.evaluation.report import table_i_rows

    if any(r.get(f"{n}_metrics", {}).get("n") for n in ("tdkf", "smoother", "batch")):
        lines += ["", "Relative localization vs the paper's Table I (after 1 s of convergence):", ""] + table_i_rows(r)
    m = r.get("frontend_metrics")
    if m:
        lines += [
            "",
            "| front end vs ground truth | this run | target |",
            "|---|---|---|",
            f"| identified (window, landmark in view) | {100 * m.get('identification_rate', float('nan')):.1f} % | >= 95 % |",
            f"| wrong identifications | {m.get('wrong_identifications', 0)} | 0 |",
            f"| max frequency error | {m.get('freq_error_max_hz', float('nan')):.2f} Hz | <= 3.21 Hz |",
            f"| mean centroid error | {m.get('centroid_error_mean_px', float('nan')):.3f} px | <= 0.5 px |",
            f"| mean LTKF track error | {m.get('track_error_mean_px', float('nan')):.3f} px | < centroid |",
        ]
    lines.append("")
    lines += [f"  {k:8s} {v}" for k, v in res.files.items()]
    return "\n".join(lines)


def cmd_compile(rig: Path | None = None) -> int:
    """``nvbm compile``: compile the front end's numba kernels into numba's cache (beside the sources,
    ``__pycache__``), by its warm-up (:func:`frontend.node.warm_up`) on ``rig`` (default: the
    paper-square scenario's; the kernels do not depend on the rig). A compile takes about a minute
    (the first time, and after the sources change); loading from the cache, seconds. ``make
    install`` runs it, so that the first ``nvbm up`` or ``nvbm frontend`` does not spend that
    minute before announcing itself; every command compiles what it needs anyway."""
    import time

    from nvbm.frontend.node import warm_up

    if rig is None:
        from nvbm.sim.scenarios import get_scenario

        r = get_scenario("paper-square").rig
    else:
        from nvbm.messages.rig import load_rig

        r = load_rig(rig)
    t0 = time.perf_counter()
    print("nvbm compile: loading or compiling the front end's kernels (about a minute the first time) ...",
          flush=True)
    warm_up(r)
    print(f"nvbm compile: done in {time.perf_counter() - t0:.1f} s")
    return 0


# ----------------------------------------------------------------------------- argparse


ROI_HELP = ("region-of-interest gating (the default; accepted for older command lines): drop the events outside "
            "small windows around the tracked and entering landmarks before the transition detector; every window is "
            "full-frame while there is no pose and fewer than four landmarks are tracked")
NO_ROI_HELP = ("no region-of-interest gating (overrides --roi): every event of every window goes through the transition "
               "detector")
FORCE_HELP = ("replace an earlier nvbm output there (without it a non-empty output folder is refused; a folder "
              "nvbm did not write, always)")

ROVER_IMU_TOPIC_HELP = ("ROS bags: the rover's own sensor_msgs/Imu topic (never found by type; needs the rig's "
                        "[rover_imu]); HDF5: its group (default rover_imu). ECD folders read rover_imu.txt; "
                        "AEDAT4 cannot hold it")

CALIBRATION_HELP = ("fixed: the rig file as it is; online: the smoother estimates the calibration, the filters and "
                    "the front end use it (default: online when the rig declares [uncertainty], fixed otherwise)")


LIVE_ROVER_MODEL_HELP = ("the TDKF's rover model: static (L inertial, the paper's), imu (the rover's own IMU from "
                         "nvbm/<rover>/rover_imu; constant-velocity while it is absent or stale), constant-velocity "
                         "(no rover IMU). Default: static until a rover IMU is heard, then imu")


def _link_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--zenoh", type=Path, default=None,
                   help="zenoh JSON5 config (deploy/*.json5; `nvbm deploy-dir` prints the installed folder)")
    p.add_argument("--mode", choices=("router", "peer", "client"), default=None, help="override the config's mode")
    p.add_argument("--listen", default=None, help="override: comma list of endpoints to listen on")
    p.add_argument("--connect", default=None, help="override: comma list of endpoints to connect to")
    p.add_argument("--no-shm", action="store_true", help="no shared memory (behave like separate hosts)")
    p.add_argument("--prefix", default="nvbm", help="key prefix (default nvbm)")
    p.add_argument("--uav", default="uav", help="UAV name in the keys")
    p.add_argument("--rover", default="rover", help="rover name in the keys")
    p.add_argument("--pki", type=lambda v: Path(v) if v else None, default=None, metavar="DIR",
                   help="secure links: TLS with mutual authentication by DIR's ca.crt and this node's ROLE/NAME.crt "
                        "(nvbm pki; its common name must be this node's name), access control on a router; empty: plain TCP")
    p.add_argument("--nice", type=int, default=0,
                   help="niceness increment of this node's process (e.g. 5: below the filter's path; "
                        "negative needs root)")
    p.add_argument("--realtime", type=int, default=0, metavar="PRIO",
                   help="run this node's threads SCHED_RR at PRIO 1-99 (the filter's path under load; needs root, "
                        "CAP_SYS_NICE or RLIMIT_RTPRIO; a warning where not permitted); 0: off (default)")


def _link_kw(a: argparse.Namespace) -> dict:
    return dict(zenoh=a.zenoh, mode=a.mode, listen=a.listen, connect=a.connect, no_shm=a.no_shm, prefix=a.prefix,
                uav=a.uav, rover=a.rover, pki=a.pki)


def add_node_commands(sub) -> None:
    """Register ``play``, ``frontend``, ``backend``, ``station`` and ``up`` on an argparse subparsers object
    (``nvbm`` and ``python -m nvbm.distributed`` share them)."""
    from .nodes import DEFAULT_LOCAL, cmd_backend, cmd_frontend, cmd_play, cmd_station
    from .scheduling import UP_REALTIME, UP_SMOOTHER_BELOW, prioritised
    from .up import cmd_up, parse_nice

    p = sub.add_parser("play", help="replay a recording over Zenoh at real time x rate (UAV sensor source)")
    p.add_argument("recording", type=Path)
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1)")
    p.add_argument("--rig", type=Path, default=None, help="rig.toml (default: the recording's)")
    p.add_argument("--local", default=DEFAULT_LOCAL, help=f"the front end's local bus endpoint ({DEFAULT_LOCAL})")
    p.add_argument("--role", choices=("uav", "rover"), default="uav",
                   help="uav: the UAV's sensors (events, IMU on the local bus; truth on the link); rover: only the "
                        "rover's own IMU, on the rover's bus (run it on the rover: a UAV never publishes rover keys)")
    p.add_argument("--wait-for", default=None,
                   help="roles to wait for before starting (comma list; default: frontend, with --role rover backend)")
    p.add_argument("--wait-s", type=float, default=180.0,
                   help="seconds to wait for them, then start anyway (default 180: a front end's first start "
                        "compiles its kernels, about a minute; `nvbm compile` does it beforehand)")
    p.add_argument("--events-topic", default=None, help="ROS bags: the dvs_msgs/EventArray topic (default: by type)")
    p.add_argument("--imu-topic", default=None, help="ROS bags: the sensor_msgs/Imu topic (default: by type)")
    p.add_argument("--rover-imu-topic", default=None, help="with --role rover: " + ROVER_IMU_TOPIC_HELP)
    p.add_argument("--clock-offset-s", type=float, default=0.0, metavar="S",
                   help="with --role rover: shift the rover IMU's times and stamps by S (a rover clock S ahead of "
                        "the UAV's; a test/demo hook for the back end's clock sync: give it the same flag)")
    p.add_argument("--loop", action="store_true",
                   help="replay the recording again and again with continuous time (each pass shifted by the "
                        "recording's span plus one IMU interval: no node sees a restart), until stopped")
    p.add_argument("--loop-s", type=float, default=None, metavar="S",
                   help="loop for S seconds of replayed time, then stop (implies --loop)")
    _link_args(p)
    p.set_defaults(func=prioritised(lambda a: cmd_play(a.recording, rate=a.rate, local=a.local, rig=a.rig,
                                                  wait_for=a.wait_for, wait_s=a.wait_s, events_topic=a.events_topic,
                                                  imu_topic=a.imu_topic, loop=a.loop, loop_s=a.loop_s,
                                                  role=a.role, rover_imu_topic=a.rover_imu_topic,
                                                  clock_offset_s=a.clock_offset_s, **_link_kw(a))))

    p = sub.add_parser("frontend", help="UAV front end: events -> NVBMs and LTKF tracks, to the rover")
    p.add_argument("--rig", type=Path, required=True)
    p.add_argument("--local", default=DEFAULT_LOCAL, help=f"local bus endpoint to listen on ({DEFAULT_LOCAL})")
    p.add_argument("--stale-s", type=float, default=0.25,
                   help="back-end estimates older than this are not used: gyro-only LTKF (default 0.25 s)")
    p.add_argument("--sync-s", type=float, default=0.01,
                   help="wait this long for the back end's answer to the previous IMU sample (default 0.01 s)")
    p.add_argument("--roi", action="store_true", help=ROI_HELP)
    p.add_argument("--no-roi", action="store_true", help=NO_ROI_HELP)
    p.add_argument("--shed", action="store_true",
                   help="shed load (events outside the regions of interest, then whole windows, then whole event "
                        "packets) when events come faster than they can be processed, so as never to fall behind "
                        "real time; counted and shown at the station (off: fall behind instead; the inbox is "
                        "measured and reported either way)")
    p.add_argument("--source", default=None, metavar="dv[:SERIAL]|dvnet://HOST:PORT[?imu=PORT]",
                   help="read a live source in a child process instead of the local bus's player: a DV camera "
                        "(DVXplorer/DAVIS; its IMU too) or DV network streams (events on PORT, IMU on ?imu=PORT); "
                        "reconnected with back-off, its state in the status (source.*)")
    p.add_argument("--record", type=Path, default=None, metavar="DIR",
                   help="with --source: keep the raw events and IMU on this host, ECD recording folders "
                        "DIR/part-NNN (one per connection and per 10 s; nvbm play reads each)")
    _link_args(p)
    p.set_defaults(func=prioritised(lambda a: cmd_frontend(rig=a.rig, local=a.local, stale_s=a.stale_s,
                                                            sync_s=a.sync_s, roi=not a.no_roi, source=a.source,
                                                            record=a.record, shed=a.shed, **_link_kw(a))))

    p = sub.add_parser("backend", help="rover back end: PnP/Madgwick/TDKF and the fixed-lag smoother")
    p.add_argument("--rig", type=Path, required=True)
    p.add_argument("--estimators", default="tdkf,smoother", help="comma list (default tdkf,smoother)")
    p.add_argument("--calibration", default=None, metavar="fixed|online", help=CALIBRATION_HELP)
    p.add_argument("--name", default=None, help="node name in its liveliness token (default: the rover's)")
    p.add_argument("--rover-model", default=None, metavar="static|constant-velocity|imu", help=LIVE_ROVER_MODEL_HELP)
    p.add_argument("--clock-offset-s", type=float, default=0.0, metavar="S",
                   help="this node's clock S ahead of the host's for the clock sync (a test/demo hook: with nvbm "
                        "play --role rover --clock-offset-s S, a rover computer whose clock disagrees with the UAV's)")
    _link_args(p)
    p.set_defaults(func=prioritised(lambda a: cmd_backend(rig=a.rig, estimators=a.estimators, name=a.name,
                                                           calibration=a.calibration, rover_model=a.rover_model,
                                                           clock_offset_s=a.clock_offset_s, **_link_kw(a))))

    p = sub.add_parser("station", help="ground station: live view, MCAP recording, TUM files and report")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--view", choices=("auto", "tty", "log", "none"), default="auto")
    p.add_argument("--no-record", action="store_true", help="no MCAP recording")
    p.add_argument("--rig", type=Path, default=None,
                   help="rig.toml of the vehicle pair: the LEDs and the camera of the Foxglove scene (recorded, and "
                        "live with --foxglove); without it the scene has neither")
    p.add_argument("--foxglove", default=None, metavar="[HOST:]PORT",
                   help="serve the live view over Foxglove's WebSocket protocol on HOST:PORT (HOST default 127.0.0.1; "
                        "0.0.0.0 for every address; needs --rig); open ws://HOST:PORT in Foxglove, with "
                        "deploy/foxglove/nvbm-layout.json")
    p.add_argument("--name", default="ground", help="node name in its liveliness token and certificate (default ground)")
    _link_args(p)
    p.set_defaults(func=prioritised(lambda a: cmd_station(a.out, view=a.view, record=not a.no_record,
                                                           name=a.name, rig=a.rig, foxglove=a.foxglove,
                                                           **_link_kw(a))))

    p = sub.add_parser("up", help="play + frontend + backend + station as processes on localhost; compare")
    p.add_argument("recording", help="recording folder or scenario name")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--rate", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0, help="scenario seed")
    p.add_argument("--duration", type=float, default=None, help="scenario seconds")
    p.add_argument("--estimators", default="tdkf,smoother")
    p.add_argument("--calibration", default=None, metavar="fixed|online", help=CALIBRATION_HELP)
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
    p.add_argument("--secure", action="store_true",
                   help="TLS links with mutual authentication and the rover's access control, with a throwaway "
                        "PKI in OUT/pki (0700; never in the recordings)")
    p.add_argument("--rover-model", default=None, metavar="static|constant-velocity|imu", help=LIVE_ROVER_MODEL_HELP
                   + "; with a rover IMU in the recording, nvbm up also starts the rover-side player (nvbm play "
                   "--role rover)")
    p.add_argument("--force", action="store_true", help=FORCE_HELP)
    p.set_defaults(func=lambda a: cmd_up(a.recording, a.out, rate=a.rate, seed=a.seed, duration_s=a.duration,
                                         estimators=a.estimators, offline=not a.no_offline, live=a.live,
                                         realtime=a.realtime, smoother_realtime=a.smoother_realtime,
                                         nice=parse_nice(a.nice), loop_s=a.loop_s,
                                         calibration=a.calibration, force=a.force, secure=a.secure,
                                         rover_model=a.rover_model))


def add_pki_commands(sub) -> None:
    """``nvbm pki init DIR | issue DIR --role R --name N [--host H ...] [--days N] | list DIR`` (:mod:`nvbm.pki`)."""
    from . import pki

    p = sub.add_parser("pki", help="a deployment's CA and per-vehicle certificates for secure links (--pki)")
    ps = p.add_subparsers(dest="pki_command", metavar="ACTION", required=True)
    a = ps.add_parser("init", help="make a CA in DIR (created 0700; ca.key 0600 stays there, ca.crt goes to every node)")
    a.add_argument("dir", type=Path)
    a.add_argument("--days", type=int, default=pki.MAX_DAYS, help=f"CA validity (default {pki.MAX_DAYS})")
    a.set_defaults(func=lambda a: print(f"wrote {pki.init(a.dir, days=a.days)} (key: {a.dir / pki.CA_KEY}, 0600)") or 0)
    a = ps.add_parser("issue", help="a key (0600) and a certificate with common name ROLE/NAME, signed by DIR's CA")
    a.add_argument("dir", type=Path)
    a.add_argument("--role", required=True, help="uav (play, frontend), rover (backend, smoother) or ground (station)")
    a.add_argument("--name", required=True, help="the vehicle's name: --uav of a UAV's nodes, --name of a rover's "
                   "back end (default the rover's) or a station")
    a.add_argument("--host", action="append", default=[], metavar="DNS_OR_IP",
                   help="a subject alternative name (repeatable): the addresses others connect to (a rover's)")
    a.add_argument("--days", type=int, default=pki.DEFAULT_DAYS, help=f"validity (default {pki.DEFAULT_DAYS})")
    a.set_defaults(func=lambda a: print(f"wrote {pki.issue(a.dir, a.role, a.name, hosts=a.host, days=a.days)} "
                                        f"and its key (0600)") or 0)
    a = ps.add_parser("list", help="the certificates in DIR: common name, expiry, hosts (never a key)")
    a.add_argument("dir", type=Path)
    a.set_defaults(func=lambda a: print(pki.list_text(a.dir)) or 0)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="nvbm", description="Neuromorphic vision-based measurements: UAV-to-rover "
                                "relative localization from flickering LEDs, an event camera and an IMU.")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    p.add_argument("-q", "--quiet", action="store_true", help="errors only, no progress bars")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    s = sub.add_parser("sim", help="simulate a recording (flickering LEDs, event camera, IMU, ground truth)")
    s.add_argument("scenario", nargs="?", help="scenario name (see --list)")
    s.add_argument("--out", type=Path, help="output recording folder")
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    s.add_argument("--duration", type=float, default=None, help="seconds (default: the scenario's)")
    s.add_argument("--format", choices=("txt", "npz"), default="txt", help="events file format (default txt)")
    s.add_argument("--list", action="store_true", help="list the scenarios")
    s.add_argument("--miscalibrate", action="store_true",
                   help="write rig.toml with seeded calibration errors drawn from the declared [uncertainty] (or a "
                        "real calibration's: focal 0.3 %%, principal point 0.5 px, mount 0.15 deg, lever arm 3 mm, "
                        "clock 1 ms, LEDs 3 mm) and the truth as rig_true.toml; the errors go into scenario.json")
    s.add_argument("--calibration-seed", type=int, default=None, metavar="N",
                   help="seed of the calibration errors (default: --seed)")
    s.add_argument("--calibration-scale", type=float, default=None, metavar="S",
                   help="multiply every calibration error by S (default 1; 0: the exact rig with [uncertainty])")
    s.add_argument("--texture-rate", type=float, default=None, metavar="MEVS",
                   help="a textured ground under the rover making MEVS Mev/s of events on average (0: none; default: "
                        "the scenario's); scenario.json's texture.achieved_mevs says what it made")
    s.add_argument("--force", action="store_true", help=FORCE_HELP)

    r = sub.add_parser("run", help="run the pipeline offline over a recording")
    r.add_argument("recording", type=Path,
                   help="recording: ECD folder, events.npz, .h5/.hdf5, .aedat4, ROS 1 .bag or ROS 2 bag folder")
    r.add_argument("--out", type=Path, required=True, help="output folder")
    r.add_argument("--rig", type=Path, default=None, help="rig.toml (default: the recording's)")
    r.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    r.add_argument("--events-topic", default=None, help="ROS bags: the dvs_msgs/EventArray topic (default: found by type)")
    r.add_argument("--imu-topic", default=None, help="ROS bags: the sensor_msgs/Imu topic (default: found by type)")
    r.add_argument("--rover-imu-topic", default=None, help=ROVER_IMU_TOPIC_HELP)
    r.add_argument("--estimators", default=None,
                   help="comma list of estimators, or 'none' for the front end alone (default: all available)")
    r.add_argument("--calibration", default=None, metavar="fixed|online", help=CALIBRATION_HELP)
    r.add_argument("--rover-model", default=None, metavar="static|constant-velocity|imu",
                   help="how the TDKF and the front end model the rover: static (L inertial, the paper's), imu (its "
                        "own IMU: relative rate, gravity in L, relative acceleration), constant-velocity (no rover IMU: its "
                        "rate from PnP and the UAV gyro, held constant). "
                        "Default: imu when the recording has a rover IMU and the rig [rover_imu], else static")
    r.add_argument("--roi", action="store_true", help=ROI_HELP)
    r.add_argument("--no-roi", action="store_true", help=NO_ROI_HELP)
    r.add_argument("--force", action="store_true", help=FORCE_HELP)
    r.add_argument("--allow-gaps", action="store_true",
                   help="accept gaps over 60 s between events or IMU samples (default: an error saying where)")

    cb = sub.add_parser("calibrate", help="estimate the rig's calibration over a short flight; write the refined "
                        "rig.toml and a report")
    cb.add_argument("recording", type=Path, help="recording (any format `nvbm run` reads)")
    cb.add_argument("--rig", type=Path, required=True,
                    help="the rig.toml to refine; its [uncertainty] table says what to estimate and how far")
    cb.add_argument("--out", type=Path, required=True,
                    help="output folder: rig.toml (refined), report.json, report.md, calibration.png")
    cb.add_argument("--start-s", type=float, default=None, help="start this many seconds after the first event")
    cb.add_argument("--duration-s", type=float, default=None, help="use this many seconds (default: to the end)")
    cb.add_argument("--no-plots", action="store_true", help="skip calibration.png")
    cb.add_argument("--events-topic", default=None, help="ROS bags: the dvs_msgs/EventArray topic")
    cb.add_argument("--imu-topic", default=None, help="ROS bags: the sensor_msgs/Imu topic")
    cb.add_argument("--force", action="store_true", help=FORCE_HELP)
    cb.add_argument("--allow-gaps", action="store_true", help="accept gaps over 60 s between events or IMU samples")

    c = sub.add_parser("convert", help="convert a recording to an ECD folder, events.npz folder or HDF5 file")
    c.add_argument("input", type=Path, help="any readable recording (see `nvbm run --help`)")
    c.add_argument("output", type=Path, help="output folder (ecd, npz) or .h5 file")
    c.add_argument("--format", choices=("ecd", "npz", "h5"), default="ecd", help="output format (default ecd)")
    c.add_argument("--rig", type=Path, default=None, help="rig.toml (default: beside the input)")
    c.add_argument("--events-topic", default=None)
    c.add_argument("--imu-topic", default=None)
    c.add_argument("--rover-imu-topic", default=None, help=ROVER_IMU_TOPIC_HELP)
    c.add_argument("--force", "--overwrite", dest="force", action="store_true",
                   help=FORCE_HELP + "; --overwrite is an alias. An input is never written over")

    add_node_commands(sub)  # play, frontend, backend, station, up (Zenoh nodes)
    add_pki_commands(sub)  # pki init | issue | list (secure links)

    sub.add_parser("deploy-dir", help="print the folder of the packaged Zenoh configs, systemd units and netns "
                   "script (deploy/ of a checkout, nvbm/deploy of an install)")

    k = sub.add_parser("compile", help="compile the front end's kernels into numba's cache (make install runs it)")
    k.add_argument("--rig", type=Path, default=None, help="rig.toml (default: the paper-square scenario's)")

    d = sub.add_parser("demo", help="simulate paper-square, run it, print the results")
    d.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--duration", type=float, default=None, help="seconds (default: the scenario's)")
    d.add_argument("--force", action="store_true", help=FORCE_HELP)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.ERROR if args.quiet else (logging.WARNING, logging.INFO, logging.DEBUG)[min(args.verbose, 2)]
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    progress = not args.quiet
    try:
        if args.command == "sim":
            return cmd_sim(args.scenario, args.out, seed=args.seed, duration_s=args.duration, fmt=args.format,
                           list_only=args.list, overwrite=args.force, progress=progress,
                           miscalibrate=args.miscalibrate, calibration_seed=args.calibration_seed,
                           calibration_scale=args.calibration_scale, texture_rate_mevs=args.texture_rate)
        if args.command == "run":
            return cmd_run(args.recording, args.out, rig=args.rig, estimators=args.estimators,
                           plots=not args.no_plots, events_topic=args.events_topic, imu_topic=args.imu_topic,
                           progress=progress, force=args.force, allow_gaps=args.allow_gaps,
                           calibration=args.calibration, rover_imu_topic=args.rover_imu_topic,
                           rover_model=args.rover_model, roi=not args.no_roi)
        if args.command == "calibrate":
            return cmd_calibrate(args.recording, args.out, rig=args.rig, start_s=args.start_s,
                                 duration_s=args.duration_s, plots=not args.no_plots, events_topic=args.events_topic,
                                 imu_topic=args.imu_topic, progress=progress, force=args.force,
                                 allow_gaps=args.allow_gaps)
        if args.command == "convert":
            return cmd_convert(args.input, args.output, fmt=args.format, rig=args.rig, events_topic=args.events_topic,
                               imu_topic=args.imu_topic, overwrite=args.force, progress=progress,
                               rover_imu_topic=args.rover_imu_topic)
        if args.command == "compile":
            return cmd_compile(args.rig)
        if args.command == "deploy-dir":
            from .nodes import DEPLOY

            print(DEPLOY)
            return 0
        if args.command == "demo":
            return cmd_demo(args.out, seed=args.seed, duration_s=args.duration, progress=progress, force=args.force)
        if getattr(args, "func", None) is not None:
            from .nodes import run_command

            return run_command(args, argv)
        parser.print_help()
        return 0 if args.command is None else 2
    except NvbmError as exc:
        print(f"nvbm: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:  # a run says where its partial output is (report.json: "interrupted")
        print(f"nvbm: interrupted{f'; {exc}' if str(exc) else ''}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
