"""The calibration message through Zenoh on loopback (issue 16, item 4).

One process, two sessions (a router and a client on 127.0.0.1, no shared memory): the publishing
back end (its calibration source a stand-in for the smoother's ``calibration()``) puts a new
version; a TDKF-only back end and a front end on the other session take it. The TDKF's PnP then
solves with the new camera (fx and fy 2 % larger: a pose ~2 % closer than with the rig's), the
front end's LTKF switches its camera and its tracks say the new version. Waits are for
conditions (matching subscribers, a counter), never a fixed sleep.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest

from nvbm.backend.geometry import look_at_R_LB
from nvbm.backend.node import BackendNode, BackendNodeOptions
from nvbm.backend.pnp import PnpSolver
from nvbm.frontend.node import FrontendNode
from nvbm.messages.calibration import Calibration
from nvbm.messages.events import make_imu
from nvbm.messages.keys import Keys
from nvbm.messages.transport import NodeIO, Received, SessionOptions, make_config, open_session
from nvbm.messages.wire import TrackSet, decode, imu_batch
from nvbm.sim.scenarios import get_scenario
from nvbm.up import free_port

WAIT_S = 30.0  # a loaded 2-core host: conditions usually hold in milliseconds


class Source:
    """A duck-typed calibration source: what the smoother's ``calibration()`` gives."""

    def __init__(self, cal: Calibration):
        self.cal = cal

    def calibration(self) -> Calibration:
        return self.cal


def wait_until(cond, what: str, timeout_s: float = WAIT_S) -> None:
    t_end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > t_end:
            pytest.fail(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(0.005)


@pytest.fixture(scope="module")
def sessions():
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(make_config(None, SessionOptions(mode="router", listen=(ep,), shared_memory=False))) as hub:
        with open_session(make_config(None, SessionOptions(mode="client", connect=(ep,), shared_memory=False))) as cl:
            yield hub, cl


def scaled(rig, version: int, k: float = 1.02) -> Calibration:
    cal = Calibration.from_rig(rig, version=version, t_s=1.0)
    return replace(cal, camera=replace(cal.camera, fx=cal.camera.fx * k, fy=cal.camera.fy * k))


def test_a_new_calibration_reaches_the_tdkf_and_the_front_end(sessions):
    hub, cl = sessions
    rig = get_scenario("paper-hover").rig
    keys = Keys(prefix=f"caltest{free_port()}")  # this test's own keys
    online = BackendNodeOptions(estimators=("tdkf",), calibration="online")
    src = Source(Calibration.from_rig(rig))
    pub_io = NodeIO(hub, keys, "backend", "smoother")
    publisher = BackendNode(rig, keys, pub_io, online, calibration_source=src)
    tdkf_io = NodeIO(cl, keys, "backend", "rover")
    tdkf = BackendNode(rig, keys, tdkf_io, online)
    fe_io = NodeIO(cl, keys, "frontend", "uav")
    fe_local = NodeIO(cl, keys, "frontend", "uav", bus="local")  # its sensor bus (nothing arrives on it here)
    fe = FrontendNode(rig, keys, fe_local, fe_io)
    tracks: list[TrackSet] = []
    sub = hub.declare_subscriber(keys.tracks, lambda s: tracks.append(decode(s.payload.to_bytes(), TrackSet)))
    try:
        wait_until(lambda: pub_io.matching["calibration"](), "the calibration subscribers")
        # version 0 (the rig file) at start: published, taken by nobody
        publisher.step_calibration(0.0)
        wait_until(lambda: fe.stats.calibration_rx >= 1 and tdkf.counters["calibration_rx"] >= 1, "version 0")
        assert tdkf.be.calibration_version == 0 and fe.fe.calibration_version == 0
        publisher.step_calibration(0.5)  # same version, within the period: not re-published
        assert publisher.counters["calibration_published"] == 1

        src.cal = scaled(rig, version=3)
        publisher.step_calibration(0.6)  # a new version goes out at once
        wait_until(lambda: tdkf.be.calibration_version == 3, "the TDKF to take version 3")
        wait_until(lambda: fe.stats.calibration_rx >= 2, "the front end to receive version 3")
        assert publisher.be.calibration_version == 3  # the publisher's own TDKF too

        # the TDKF's PnP solves with the new camera: pixels seen by the 2 % longer lens give the true pose
        eye = np.array([-5.0, 0.2, 1.5])
        R = look_at_R_LB(eye, np.array([0.0, 0.0, 1.0]))
        ids = rig.landmark_ids
        uv = PnpSolver(src.cal.apply(rig)).project(ids, R, eye)
        new = tdkf.be.pnp.solve(ids, uv)
        old = PnpSolver(rig).solve(ids, uv)
        assert np.linalg.norm(new.t_LB - eye) < 1e-6
        d_old = np.linalg.norm(old.t_LB - eye)
        assert 0.05 < d_old < 0.2  # the rig's lens puts the UAV ~2 % (10 cm at 5 m) closer to the landmarks

        # the front end switches at its next IMU sample; its tracks say version 3
        t = 0.0
        s = make_imu(np.array([t]), np.array([[0.0, 0.0, 9.81]]), np.zeros((1, 3)))
        msg = imu_batch(s, 1, time.time_ns())
        fe._imu_sample(Received("imu", msg, time.time_ns(), 0), s)
        assert fe.fe.calibration_version == 3 and fe.fe.ltkf.camera.fx == src.cal.camera.fx
        assert fe.counters()["calibration_changes"] == 1
        wait_until(lambda: len(tracks) >= 1, "the front end's tracks")
        assert tracks[-1].calibration_version == 3

        # an older version arriving late is ignored by both
        src.cal = scaled(rig, version=2, k=1.5)
        publisher.step_calibration(0.7)
        wait_until(lambda: fe.stats.calibration_rx >= 3 and tdkf.counters["calibration_rx"] >= 3, "version 2")
        fe._take_calibration()
        assert tdkf.be.calibration_version == 3 and fe.fe.calibration_version == 3
    finally:
        sub.undeclare()
        for io in (pub_io, tdkf_io, fe_io, fe_local):
            io.close()


def test_a_bad_calibration_payload_is_counted_and_dropped(sessions):
    hub, cl = sessions
    rig = get_scenario("paper-hover").rig
    keys = Keys(prefix=f"caltest{free_port()}")
    io = NodeIO(cl, keys, "backend", "rover")
    node = BackendNode(rig, keys, io, BackendNodeOptions(estimators=("tdkf",), calibration="online"))
    import msgspec

    pub = hub.declare_publisher(keys.calibration)
    try:
        wait_until(lambda: bool(pub.matching_status.matching), "the back end's calibration subscriber")
        bad = Calibration.from_rig(rig, version=5).to_dict()
        bad["camera"]["fx"] = -1.0
        import json

        pub.put(msgspec.msgpack.encode(["nvbm.Calibration", 1, [1, 0, 5, json.dumps(bad)]]))
        wait_until(lambda: io.stats["calibration"].rx_errors >= 1, "the rejection")
        assert node.be.calibration_version == 0 and node.counters["calibration_rx"] == 0
    finally:
        pub.undeclare()
        io.close()
