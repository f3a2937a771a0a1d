"""The live front end at several times its capacity (issue 19, item 3): separate processes on loopback.

The back end (TDKF), the station and the front end run as in ``nvbm up``; the sensor source is
``bench/overload.py flood``: paper-square plus uniformly random background events, paced at
real time by the IMU, the background set to 3x the front end's capacity as the flood's process
measures it on the same packets just before (a calibration phase on this host, whatever its
load: the overload is a multiple of what the front end takes, never an absolute rate). Every
bound is a count: the inbox's deepest queue against what arrives, sheds reported at the station,
IMU samples, tracks and estimates against those sent.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from .conftest import REPO, free_port

FLOOD_S = 6.0
X = 3.0


class _Heartbeats:
    """The front end's status counters as its heartbeats bring them (a client session on the hub)."""

    def __init__(self, hub: str):
        self.hub = hub
        self.counters: dict = {}

    def __enter__(self):
        from nvbm.messages.keys import Keys
        from nvbm.messages.transport import SessionOptions, make_config, open_session
        from nvbm.messages.wire import decode

        self._cm = open_session(make_config(None, SessionOptions(mode="client", connect=(self.hub,),
                                                                 shared_memory=False)))
        s = self._cm.__enter__()

        def on(sample):
            m = decode(sample.payload.to_bytes())
            if m.role == "frontend":
                self.counters = dict(m.counters)

        self._sub = s.declare_subscriber(Keys().all_status, on)
        return self

    def wait(self, cond, what: str, timeout_s: float = 60.0) -> None:
        t_end = time.monotonic() + timeout_s
        while not cond(self.counters):
            if time.monotonic() > t_end:
                pytest.fail(f"timed out after {timeout_s:.0f} s waiting for {what}: {self.counters}")
            time.sleep(0.05)

    def __exit__(self, *exc):
        self._sub.undeclare()
        self._cm.__exit__(None, None, None)


def test_at_three_times_the_capacity_the_inbox_stays_bounded_and_estimates_keep_coming(cluster, square3):
    hub, local = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    # ungated (--no-roi, the flood calibrated on the same): the gated front end drops the flood's uniform
    # background at the gate for little cost, so that the publisher, not the front end, is what the flood
    # overloads (a 3x flood of a gated node's capacity is ~80 Mev/s, more than one publisher sends here)
    cluster.start_nodes(square3, hub, local, "--no-roi", "--shed")
    f = open(cluster.out / "logs" / "flood.log", "w")
    cluster._files.append(f)
    cluster.procs["flood"] = subprocess.Popen(
        [sys.executable, str(REPO / "bench" / "overload.py"), "flood", "--local", local, "--rec", str(square3),
         "--x", str(X), "--seconds", str(FLOOD_S), "--no-roi"], stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        cwd=str(REPO))
    with _Heartbeats(hub) as hb:
        assert cluster.wait("flood", 400) == 0, cluster.log("flood")[-3000:]
        flood = cluster.last_json("flood")["flood"]
        # the front end catches up with what is queued (it sheds what is old), then everything stops
        hb.wait(lambda c: c.get("imu", 0) >= flood["sent_imu"], "the front end to take every IMU sample")
    for name in ("frontend", "station", "backend"):
        assert cluster.stop(name) == 0, cluster.log(name)[-3000:]
    fe = cluster.last_json("frontend")["frontend"]
    rep = json.loads((cluster.out / "station" / "report.json").read_text())
    n_imu = flood["sent_imu"]
    print(json.dumps({"flood": flood, "frontend": {k: v for k, v in fe.items() if k.startswith(("shed", "inbox"))},
                      "events": fe["events"], "imu": fe["imu"], "tdkf": rep["estimates"].get("tdkf")}))
    # the overload was real: the front end took only part of what was offered, and shed the rest, counted
    assert fe["shed.packets"] > 0 and fe["shed.events"] > 0 and fe["shed.level_max"] >= 1
    assert fe["events"] + fe["shed.events"] >= 0.99 * flood["sent_events"]
    assert fe["shed.events"] >= 0.2 * flood["sent_events"]  # (a loaded host's flood can fall behind its pace)
    # no growing queue: the deepest it got is a quarter of what was sent (2 messages a sample; on an idle
    # host ~1/10: 0.5 s of them), where a queue growing at 2/3 of the arrivals would hold ~2/3 of the
    # packets and the samples waiting behind them by the end. (The bound is loose for a host so loaded
    # that the IMU path alone falls behind for a while: IMU samples are never shed.)
    assert fe["inbox.depth_max"] <= 0.25 * 2 * n_imu
    # the station shows the sheds (its report's shed section and the raw heartbeat counters)
    sh = rep["shed"]["frontend/uav"]
    assert sh["packets"] > 0 and sh["events"] > 0 and sh["level_max"] >= 1
    # the IMU and the tracks kept flowing: (nearly) every sample processed and relayed ...
    assert fe["imu"] >= 0.95 * n_imu and fe["tracks"] == fe["imu"]
    # ... and the back end's estimates kept coming, one per sample it took
    assert rep["estimates"]["tdkf"]["received"] >= 0.8 * n_imu
