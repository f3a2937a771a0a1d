"""``nvbm frontend --source dvnet://...`` end to end without hardware: dv-processing's network writers
on loopback stream a simulated recording (events and IMU, DV's units) into the front end's reader
child; a back end and a station run as for ``nvbm play``.

- the estimates match ``nvbm play`` of the same recording: >= 95 % of its TDKF estimates, position
  errors (mean and 95th percentile against the recording's truth) within 1.5x;
- the stream stopped and restarted twice (the DV server process ended, data lost meanwhile, a new
  one started on the same ports): no process dies, the front end's status counts 2 reconnects and
  its ``source`` lines say reconnecting / connected, the estimates resume after each restart;
- ``--record DIR`` keeps the raw input: one readable ECD part per connection.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from . import inject_bad
from .conftest import Cluster, free_port, position_errors

pytestmark = pytest.mark.slow

STREAM = Path(__file__).with_name("dv_stream.py")
#: Both sources are paced at real time x RATE: 1, as a camera streams. A DV server drops a client that falls
#: too far behind, so on a host too loaded to read, order and process ~0.5 Mev/s live, NVBM_DV_RATE=0.25
#: runs the same checks slower.
RATE = os.environ.get("NVBM_DV_RATE", "1.0")
#: IMU samples that may be lost at a stream's end (in flight when the DV server process ends).
TAIL_LOSS = 0.02


def _start_nodes(cluster: Cluster, rec: Path, hub: str, local: str, *frontend_args: str) -> None:
    cluster.start_nodes(rec, hub, local, *frontend_args)


def _stream(cluster: Cluster, name: str, rec: Path, port: int, imu_port: int, *args: str) -> subprocess.Popen:
    f = open(cluster.out / "logs" / f"{name}.log", "a")
    cluster._files.append(f)
    p = subprocess.Popen([sys.executable, str(STREAM), str(rec), "--port", str(port), "--imu-port", str(imu_port),
                          *args], stdout=f, stderr=subprocess.STDOUT, env=cluster.env, stdin=subprocess.DEVNULL)
    cluster.procs[name] = p
    return p


def _stopped_cleanly(cluster: Cluster, names) -> None:
    for name in names:
        assert cluster.procs[name].poll() is None, f"{name} died:\n{cluster.log(name)[-3000:]}"
    for name in names:
        assert cluster.stop(name) == 0, cluster.log(name)[-3000:]


def _source_lines(cluster: Cluster) -> list[dict]:
    out = []
    for line in cluster.log("frontend").splitlines():
        if line.startswith('{"source"'):
            out.append(json.loads(line)["source"])
    return out


def _errors(station: Path, rec: Path) -> tuple[np.ndarray, np.ndarray]:
    t, e = position_errors(station, rec, "tdkf")
    assert t.size > 100, t.size
    return t, e


@pytest.fixture(scope="module")
def played(square3, tmp_path_factory):
    """The reference: ``nvbm play`` of the recording into the same nodes -> (t, error) of the TDKF."""
    c = Cluster(tmp_path_factory.mktemp("dv_played"))
    try:
        hub, local = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
        _start_nodes(c, square3, hub, local)
        c.start("play", "play", str(square3), "--rate", RATE, "--local", local, "--mode", "client", "--connect", hub,
                "--wait-for", "frontend,backend,station", "--no-shm")
        assert c.wait("play", 400) == 0, c.log("play")[-3000:]
        inject_bad.drain(hub, c.last_json("play")["play"]["imu"])
        _stopped_cleanly(c, ("frontend", "backend", "station"))
        return _errors(c.out / "station", square3)
    finally:
        c.close()


def test_dv_network_stream_matches_play(cluster, square3, played):
    hub, local = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    port, imu_port = free_port(), free_port()
    _start_nodes(cluster, square3, hub, local, "--source", f"dvnet://127.0.0.1:{port}?imu={imu_port}")
    inject_bad.sent(inject_bad.start(hub, "--rounds", "0"))  # the three nodes' tokens: all listening
    _stream(cluster, "dv", square3, port, imu_port, "--rate", RATE)
    assert cluster.wait("dv", 400) == 0, cluster.log("dv")[-3000:]
    sent = cluster.last_json("dv")["dv_stream"]
    inject_bad.drain(hub, int(sent["imu"] * (1 - TAIL_LOSS)))
    _stopped_cleanly(cluster, ("frontend", "backend", "station"))
    fe = cluster.last_json("frontend")
    assert fe["frontend"]["imu"] >= sent["imu"] * (1 - TAIL_LOSS), (fe["frontend"], sent)  # through the child
    taken = fe["frontend"]["events"] + fe["frontend"].get("shed.events", 0)  # processed + shed under load
    assert taken >= sent["events"] * (1 - TAIL_LOSS), (taken, sent)
    assert fe["source"]["reconnects"] == 0 and fe["frontend"]["source.imu"] == fe["frontend"]["imu"]
    t0, e0 = played
    t, e = _errors(cluster.out / "station", square3)
    assert t.size >= 0.95 * t0.size, (t.size, t0.size)
    assert e.mean() <= 1.5 * e0.mean(), (e.mean(), e0.mean())
    assert np.percentile(e, 95) <= 1.5 * np.percentile(e0, 95), (np.percentile(e, 95), np.percentile(e0, 95))


def test_dv_stream_stopped_and_restarted_twice(cluster, square3):
    """Three DV server processes one after the other (0.3 s of data lost at each change, the camera clock
    going on): the reader child sees each stream end, is restarted with back-off and connects again."""
    hub, local = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    port, imu_port = free_port(), free_port()
    rec_dir = cluster.out / "uav_record"
    _start_nodes(cluster, square3, hub, local, "--source", f"dvnet://127.0.0.1:{port}?imu={imu_port}",
                 "--record", str(rec_dir))
    inject_bad.sent(inject_bad.start(hub, "--rounds", "0"))
    segments = [("-inf", "1.0"), ("1.3", "2.0"), ("2.3", "inf")]
    n_imu = n_events = 0
    for k, (a, b) in enumerate(segments):
        _stream(cluster, f"dv{k}", square3, port, imu_port, f"--from-s={a}", f"--until-s={b}", "--rate", RATE)
        assert cluster.wait(f"dv{k}", 400) == 0, cluster.log(f"dv{k}")[-3000:]
        n_imu += cluster.last_json(f"dv{k}")["dv_stream"]["imu"]
        n_events += cluster.last_json(f"dv{k}")["dv_stream"]["events"]
        for name in ("frontend", "backend", "station"):
            assert cluster.procs[name].poll() is None, f"{name} died:\n{cluster.log(name)[-3000:]}"
    inject_bad.drain(hub, int(n_imu * (1 - TAIL_LOSS)))
    _stopped_cleanly(cluster, ("frontend", "backend", "station"))
    fe = cluster.last_json("frontend")
    assert fe["source"]["reconnects"] == 2 and fe["frontend"]["source.reconnects"] == 2, fe["source"]
    assert fe["frontend"]["imu"] >= n_imu * (1 - TAIL_LOSS) and fe["frontend"]["source.imu"] == fe["frontend"]["imu"]
    states = [s["state"] for s in _source_lines(cluster)]
    assert states.count("connected") == 3 and states.count("reconnecting") >= 2, states
    t, e = _errors(cluster.out / "station", square3)
    for restart in (1.3, 2.3):  # estimates resume after each restart (0.3 s of data lost), and re-converge
        after = t[(t > restart) & (t < restart + 0.7)]
        assert after.size > 50, (restart, after.size)
        settled = e[(t > restart + 0.5) & (t < restart + 0.7)]  # (an estimate just after the gap: up to ~0.13 m)
        assert settled.size > 10 and np.max(settled) < 0.03, (restart, settled)
    # the raw input stayed on the UAV: one readable ECD part per connection, together what was sent
    from nvbm.messages.recording import open_recording

    parts = sorted(p.name for p in rec_dir.iterdir() if p.name.startswith("part-"))
    assert parts == ["part-000", "part-001", "part-002"], parts
    recs = [open_recording(rec_dir / p) for p in parts]
    assert sum(r.imu().shape[0] for r in recs) == fe["frontend"]["imu"]  # what the reader took in
    taken = fe["frontend"]["events"] + fe["frontend"].get("shed.events", 0)  # processed + shed under load
    assert sum(b.shape[0] for r in recs for b in r.events()) == taken
