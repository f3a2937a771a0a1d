"""The live source's parts without hardware: --source parsing, the camera check, DV units, the merge
order, the per-connection recorder, and the child-process supervision with fake children."""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from nvbm.frontend.livesource import (EXIT_NO_CAMERA, SEQ_STRIDE, LiveRecorder, Merger, SourceError, SourceSpec,
                                      SourceSupervisor, check_camera, check_record_dir, child_argv, clock_note,
                                      events_from_dv, imu_from_dv, imu_to_dv_units, parse_source)
from nvbm.messages.errors import NvbmError
from nvbm.messages.events import make_events, make_imu
from nvbm.messages.formats.aedat4 import DV_G_MS2
from nvbm.messages.outdir import OutputError

REPO = Path(__file__).resolve().parents[2]


# ----------------------------------------------------------------------------- --source


@pytest.mark.parametrize("text, spec", [
    ("dv", SourceSpec("dv")),
    ("dv:DXA00093", SourceSpec("dv", serial="DXA00093")),
    ("dvnet://127.0.0.1:7777", SourceSpec("dvnet", host="127.0.0.1", port=7777)),
    ("dvnet://127.0.0.1:7777?imu=7778", SourceSpec("dvnet", host="127.0.0.1", port=7777, imu_port=7778)),
    ("dvnet://uav-cam.local:1/", SourceSpec("dvnet", host="uav-cam.local", port=1)),
    ("dvnet://[::1]:7777?imu=7778", SourceSpec("dvnet", host="::1", port=7777, imu_port=7778)),
])
def test_parse_source_accepts_the_forms(text, spec):
    got = parse_source(text)
    assert got == spec
    assert parse_source(got.text()) == got  # what the child is given means the same
    assert got.has_imu == (spec.kind == "dv" or spec.imu_port is not None)


@pytest.mark.parametrize("text, says", [
    ("", "empty"),
    ("usb", "unknown source"),
    ("dv:", "serial"),
    ("dv:a b", "serial"),
    ("dvnet://:7777", "no host"),
    ("dvnet://host", "no port"),
    ("dvnet://host:0", "not a port"),
    ("dvnet://host:70000", "not a port"),
    ("dvnet://host:x", "not a port"),
    ("dvnet://host:7777?imu=", "the imu port"),
    ("dvnet://host:7777?imu=7777", "a port of its own"),
    ("dvnet://host:7777?imu=1&imu=2", "2 times"),
    ("dvnet://host:7777?frames=3", "unknown query"),
    ("dvnet://host:7777/path", "unexpected path"),
])
def test_parse_source_refuses_with_one_clear_error(text, says):
    with pytest.raises(SourceError) as e:
        parse_source(text)
    msg = str(e.value)
    assert says in msg and msg.startswith("--source"), msg
    assert isinstance(e.value, NvbmError)


def test_check_camera_names_what_it_looked_for():
    with pytest.raises(SourceError, match=r"no camera found; looked for an iniVation USB camera \(DVXplorer"):
        check_camera(SourceSpec("dv"), discover=lambda: [])
    cams = [SimpleNamespace(serialNumber="DXA001", cameraModel="DVXplorer"),
            SimpleNamespace(serialNumber="00000499", cameraModel="DAVIS346")]
    assert check_camera(SourceSpec("dv"), discover=lambda: cams) == "DXA001"
    assert check_camera(SourceSpec("dv", serial="00000499"), discover=lambda: cams) == "00000499"
    with pytest.raises(SourceError, match="no camera with serial 'X'.*found DVXplorer DXA001, DAVIS346 00000499"):
        check_camera(SourceSpec("dv", serial="X"), discover=lambda: cams)


def test_check_camera_through_dv_processing_finds_none_here():
    """This host has no DV camera: dv-processing's own discover() gives the clear error."""
    import dv_processing as dv

    if dv.io.camera.discover():
        pytest.skip("a DV camera is connected to this host")
    with pytest.raises(SourceError, match="no camera found"):
        check_camera(SourceSpec("dv"))


def test_frontend_source_dv_without_a_camera_is_one_cli_error(tmp_path):
    import dv_processing as dv

    if dv.io.camera.discover():
        pytest.skip("a DV camera is connected to this host")
    rig = _rig_file(tmp_path)
    r = subprocess.run([sys.executable, "-m", "nvbm.cli", "frontend", "--rig", str(rig), "--source", "dv:DXA1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith("nvbm: error: --source dv:DXA1: no camera found; looked for an iniVation"), r.stderr
    r = subprocess.run([sys.executable, "-m", "nvbm.cli", "frontend", "--rig", str(rig), "--record", str(tmp_path / "r")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--record: only with --source" in r.stderr, r.stderr
    r = subprocess.run([sys.executable, "-m", "nvbm.cli", "frontend", "--rig", str(rig), "--source", "dvnet://h:1?imu=1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "a port of its own" in r.stderr, r.stderr


def _rig_file(tmp_path: Path) -> Path:
    from nvbm.sim.scenarios import get_scenario

    path = tmp_path / "rig.toml"
    get_scenario("tiny").rig.save(path)
    return path


def test_clock_note_only_for_the_cameras_own_imu():
    assert clock_note(SourceSpec("dv"), 0.0) is None
    assert clock_note(SourceSpec("dv"), 0.003) is None  # a calibrated latency
    assert "camera's own IMU" in clock_note(SourceSpec("dv"), 0.05)
    assert clock_note(SourceSpec("dvnet", host="h", port=1, imu_port=2), 0.05) is None  # maybe an external IMU


# ----------------------------------------------------------------------------- units


def test_events_from_dv_keep_the_camera_clock_in_seconds():
    arr = np.zeros(3, dtype=[("timestamp", "<i8"), ("x", "<i2"), ("y", "<i2"), ("polarity", "i1")])
    arr["timestamp"] = [1_766_000_000_000_001, 1_766_000_000_000_002, 1_766_000_000_500_000]  # epoch us (DV cameras)
    arr["x"], arr["y"], arr["polarity"] = [0, 639, 5], [0, 479, 7], [1, 0, 1]
    ev = events_from_dv(arr)
    assert ev["t"][2] - ev["t"][0] == pytest.approx(0.499999, abs=1e-6)
    assert np.all(np.diff(ev["t"]) > 0)  # 1 us apart stays apart at epoch times
    assert ev["x"].tolist() == [0, 639, 5] and ev["y"].tolist() == [0, 479, 7] and ev["p"].tolist() == [1, 0, 1]


def test_imu_units_g_and_deg_s_to_si_and_back():
    rng = np.random.default_rng(3)
    n = 20
    imu = make_imu(np.arange(n) * 0.005 + 12.0, rng.normal(0, 5, (n, 3)) + [0, 0, 9.81], rng.normal(0, 2, (n, 3)))
    dvu = imu_to_dv_units(imu)
    assert dvu[0, 3] == pytest.approx((imu["az"][0]) / DV_G_MS2)  # g
    assert dvu[0, 4] == pytest.approx(math.degrees(imu["gx"][0]))  # deg/s
    samples = [SimpleNamespace(timestamp=int(r[0]), accelerometerX=r[1], accelerometerY=r[2], accelerometerZ=r[3],
                               gyroscopeX=r[4], gyroscopeY=r[5], gyroscopeZ=r[6]) for r in dvu]
    back = imu_from_dv(samples)
    assert np.allclose(back["t"], imu["t"], atol=1e-9)
    for k in ("ax", "ay", "az", "gx", "gy", "gz"):
        assert np.allclose(back[k], imu[k], rtol=1e-12, atol=1e-12), k


def test_imu_from_dv_processing_objects():
    import dv_processing as dv

    s = dv.IMU(5_000, 25.0, 0.0, 0.0, 1.0, 90.0, 0.0, -180.0, 0.0, 0.0, 0.0)
    out = imu_from_dv([s])
    assert out["t"][0] == pytest.approx(0.005)
    assert out["az"][0] == pytest.approx(DV_G_MS2, rel=1e-6)
    assert out["gx"][0] == pytest.approx(math.pi / 2, rel=1e-6) and out["gz"][0] == pytest.approx(-math.pi, rel=1e-6)
    # dv-processing's own conversion agrees (its accelerations are m/s^2)
    assert np.allclose(np.asarray(s.getAccelerations()).ravel(), [out["ax"][0], out["ay"][0], out["az"][0]], rtol=1e-5)


# ----------------------------------------------------------------------------- merge order


def _ev(ts):
    ts = np.asarray(ts, dtype=float)
    return make_events(ts, np.zeros(ts.size), np.zeros(ts.size), np.ones(ts.size))


def _imu(ts):
    ts = np.asarray(ts, dtype=float)
    return make_imu(ts, np.tile([0, 0, 9.81], (ts.size, 1)), np.zeros((ts.size, 3)))


def test_merger_puts_events_before_the_sample_that_covers_them():
    m = Merger(offset_s=0.5, hold_s=0.03)  # (times exact in binary)
    m.push_imu(_imu([0.25, 0.5]), now=0.0)  # camera times 0.75, 1.0
    assert m.pop(now=0.001) == []  # no events yet: the samples wait (hold)
    m.push_events(_ev([0.125, 0.5, 0.75, 0.875]))
    out = m.pop(now=0.002)
    assert [k for k, _ in out] == ["events", "imu"]  # 1.0 still waits for its events
    assert out[0][1]["t"].tolist() == [0.125, 0.5, 0.75] and out[1][1]["t"].tolist() == [0.25]
    m.push_events(_ev([1.0, 1.125]))
    out = m.pop(now=0.003)
    assert [k for k, _ in out] == ["events", "imu"] and out[0][1]["t"].tolist() == [0.875, 1.0]
    assert m.held_out == 0


def test_merger_releases_a_sample_after_hold_when_events_lag():
    m = Merger(offset_s=0.0, hold_s=0.03)
    m.push_events(_ev([0.001]))
    m.push_imu(_imu([0.005]), now=10.0)
    assert m.pop(now=10.02) == []
    out = m.pop(now=10.031)
    assert [k for k, _ in out] == ["events", "imu"] and m.held_out == 1
    m.push_events(_ev([0.004]))  # late: it goes out with the next sample
    m.push_imu(_imu([0.010]), now=10.04)
    m.push_events(_ev([0.011]))
    out = m.pop(now=10.041)
    assert out[0][1]["t"].tolist() == [0.004] and out[1][0] == "imu"


def test_merger_without_imu_and_with_a_stalled_imu():
    m = Merger(offset_s=0.0, with_imu=False)
    m.push_events(_ev([0.1, 0.2]))
    out = m.pop(now=0.0)
    assert len(out) == 1 and out[0][1]["t"].tolist() == [0.1, 0.2]
    m = Merger(offset_s=0.0, max_buffer_s=0.5)  # an IMU stream that stalled: events do not pile up
    m.push_events(_ev([0.1, 0.2, 0.9]))
    out = m.pop(now=0.0)
    assert len(out) == 1 and out[0][1]["t"].tolist() == [0.1, 0.2]


# ----------------------------------------------------------------------------- recording


def test_live_recorder_writes_ecd_parts_per_connection_and_per_part_s(tmp_path):
    from nvbm.messages.recording import open_recording
    from nvbm.sim.scenarios import get_scenario

    rig = get_scenario("tiny").rig
    out = check_record_dir(tmp_path / "flight")
    r = LiveRecorder(out, rig, part_s=1.0)
    assert r.path.name == "part-000.partial"
    r.write_events(_ev([0.001, 0.002]))
    r.write_events(_ev([0.0015, 0.003]))  # 0.0015 went back: dropped, counted
    r.write_imu(_imu([0.005, 0.010]))
    r.write_imu(_imu([0.010, 0.015]))  # a repeated time: dropped
    assert r.dropped == 2
    assert (r.path / "imu.txt").read_text().count("\n") == 3  # flushed as written
    r.write_events(_ev([1.5, 1.6]))  # a second of camera time later: part-000 is closed, part-001 opened
    r.write_imu(_imu([1.55]))
    parts = r.close()
    assert [p.name for p in parts] == ["part-000", "part-001"]
    assert sorted(p.name for p in out.iterdir()) == [".nvbm", "part-000", "part-001"]
    first, second = (open_recording(p) for p in parts)
    assert np.concatenate(list(first.events()))["t"].tolist() == [0.001, 0.002, 0.003]
    assert first.imu()["t"].tolist() == [0.005, 0.010, 0.015]
    assert np.concatenate(list(second.events()))["t"].tolist() == [1.5, 1.6] and second.imu()["t"].tolist() == [1.55]
    assert (r.events, r.imu) == (5, 4)
    r2 = LiveRecorder(check_record_dir(out), rig)  # a restarted front end adds the next part
    assert r2.final.name == "part-002"
    r2.write_events(_ev([5.0]))
    assert [p.name for p in r2.close()] == ["part-002"] and not (out / "part-002" / "imu.txt").exists()


def test_record_dir_refuses_a_folder_of_other_files(tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("x")
    with pytest.raises(OutputError, match="not empty"):
        check_record_dir(tmp_path / "mine")
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputError, match="is a file"):
        check_record_dir(tmp_path / "f")


# ----------------------------------------------------------------------------- supervision


def _fake_child(tmp_path: Path, body: str) -> Path:
    """A child script: ``body`` runs with ``gen`` (its generation) and ``say(kind, dict)``."""
    path = tmp_path / "fake_child.py"
    path.write_text(textwrap.dedent("""
        import json, sys, time
        gen = int(sys.argv[1])
        def say(kind, body):
            print(json.dumps({kind: body}), flush=True)
    """) + textwrap.dedent(body))
    return path


def _wait(cond, timeout_s: float = 60.0) -> bool:
    t_end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > t_end:
            return False
        time.sleep(0.02)
    return True


def test_supervisor_restarts_a_child_that_dies_and_counts_the_reconnects(tmp_path):
    """Children that connect, stream a little and die (a camera unplugged, or killed by a C++ abort):
    each is restarted, the state goes connected -> reconnecting -> connected, the counts add up."""
    child = _fake_child(tmp_path, """
        say("source_connected", {"source": "fake", "camera": f"Fake_{gen}"})
        say("source_stats", {"events": 100, "imu": 10})
        time.sleep(0.1)
        if gen % 2:
            import os, signal
            os.kill(os.getpid(), signal.SIGABRT)  # as a C++ abort() would
        say("source_exit", {"reason": "the stream stopped", "message": "fake"})
        sys.exit(4)
    """)
    changes = []
    sup = SourceSupervisor(lambda gen: [sys.executable, str(child), str(gen)], backoff_s=(0.05, 0.2),
                           on_change=changes.append)
    sup.start()
    try:
        assert _wait(lambda: sup.reconnects >= 3), sup.status()
    finally:
        sup.stop()
    st = sup.status()
    assert st["starts"] >= 4 and st["exits"] >= 3
    c = sup.counters()
    assert c["source.reconnects"] == st["reconnects"] >= 3
    assert c["source.events"] >= 100 * 3 and c["source.imu"] >= 10 * 3  # the ended children's counts are kept
    states = [s["state"] for s in changes]
    assert states[:3] == ["connected", "reconnecting", "connected"], states
    assert any(s["last_exit"] and s["last_exit"]["code"] == -6 for s in changes[1:]), changes


def test_supervisor_backs_off_while_the_source_is_absent_and_never_raises(tmp_path):
    """A child that never connects (no camera: exit 6) is retried with a growing delay; the state
    stays 'connecting' and the last exit says why."""
    child = _fake_child(tmp_path, f"""
        say("source_exit", {{"reason": "no camera", "message": "--source dv: no camera found"}})
        sys.exit({EXIT_NO_CAMERA})
    """)
    starts = []
    sup = SourceSupervisor(lambda gen: starts.append(time.monotonic()) or [sys.executable, str(child), str(gen)],
                           backoff_s=(0.05, 0.4))
    sup.start()
    try:
        assert _wait(lambda: len(starts) >= 6)
    finally:
        sup.stop()
    gaps = np.diff(starts)
    assert gaps[-1] > gaps[0]  # the delay grew (0.05, 0.1, 0.2, 0.4, 0.4 s plus the child's start)
    st = sup.status()
    assert st["state"] == "connecting" and st["reconnects"] == 0
    assert st["last_exit"]["reason"] == "no camera" and st["last_exit"]["code"] == EXIT_NO_CAMERA
    assert sup.counters()["source.connected"] == 0.0


def test_supervisor_stop_ends_a_child_that_hangs(tmp_path):
    child = _fake_child(tmp_path, """
        import signal
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a reader stuck in C++ ignores the request
        say("source_connected", {"source": "fake", "camera": "Hung"})
        time.sleep(600)
    """)
    sup = SourceSupervisor(lambda gen: [sys.executable, str(child), str(gen)], stop_timeout_s=1.0)
    sup.start()
    assert _wait(lambda: sup.state == "connected")
    proc = sup._proc
    sup.stop()
    assert proc.poll() is not None  # killed after the timeout
    assert not sup._thread.is_alive()


def test_supervisor_survives_a_command_that_cannot_start(tmp_path):
    sup = SourceSupervisor(lambda gen: [str(tmp_path / "no-such-program")], backoff_s=(0.02, 0.05))
    sup.start()
    try:
        assert _wait(lambda: sup.exits >= 3)
    finally:
        sup.stop()
    assert sup.status()["last_exit"]["reason"] == "could not start"


def test_child_argv_gives_each_generation_its_own_sequence_range(tmp_path):
    spec = parse_source("dvnet://127.0.0.1:5?imu=6")
    a0 = child_argv(spec, rig=tmp_path / "rig.toml", local="tcp/127.0.0.1:7448", generation=0, prefix="nvbm",
                    uav="uav", rover="rover", record=tmp_path / "rec")
    a2 = child_argv(spec, rig=tmp_path / "rig.toml", local="tcp/127.0.0.1:7448", generation=2, prefix="nvbm",
                    uav="uav", rover="rover")
    assert a0[a0.index("--seq-base") + 1] == "0" and a2[a2.index("--seq-base") + 1] == str(2 * SEQ_STRIDE)
    assert a0[a0.index("--source") + 1] == "dvnet://127.0.0.1:5?imu=6" and "--record" in a0 and "--record" not in a2
