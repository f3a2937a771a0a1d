"""The station records the calibration messages: an MCAP channel on the key, a series of the versions in report.json."""

from __future__ import annotations

import json
import queue
from dataclasses import replace

from mcap.reader import make_reader

from nvbm.messages.calibration import Calibration
from nvbm.messages.keys import Keys
from nvbm.messages.transport import Received
from nvbm.messages.wire import CalibrationMsg, calibration_msg
from nvbm.sim.scenarios import get_scenario
from nvbm.station.node import StationNode


class FakeIO:
    """The station's NodeIO surface, without Zenoh: records what it subscribes."""

    def __init__(self):
        self.subs, self.stats, self.inbox = {}, {}, queue.Queue()

    def subscribe(self, stream, key, expect=None, callback=None, limits=None):
        self.subs[stream] = (key, expect)

    def watch_alive(self, callback):
        pass


def test_calibration_messages_are_recorded_and_reported(tmp_path):
    keys = Keys()
    io = FakeIO()
    node = StationNode(keys, io, tmp_path / "st")
    assert io.subs["calibration"] == (keys.calibration, CalibrationMsg)
    rig = get_scenario("tiny").rig
    c0 = Calibration.from_rig(rig)
    c4 = replace(c0, version=4, t_s=2.5, camera=replace(c0.camera, fx=c0.camera.fx + 1.0))
    for k, cal in enumerate((c0, c0, c4, c0)):  # a repeat and a late older version add no row
        msg = calibration_msg(cal, k + 1, 1000 + k)
        node.handle(Received("calibration", msg, 2000 + k, 0))
    rep = node.finish()
    cal = rep["calibration"]
    assert cal["received"] == 4
    assert [r["version"] for r in cal["series"]] == [0, 4]
    assert cal["series"][1]["fx"] == c4.camera.fx and cal["series"][1]["t_s"] == 2.5
    assert Calibration.from_dict(cal["last"]).version == 4
    on_disk = json.loads((tmp_path / "st" / "report.json").read_text())
    assert on_disk["calibration"]["series"] == cal["series"]
    with open(rep["files"]["mcap"], "rb") as f:
        msgs = [(ch.topic, json.loads(m.data)) for _s, ch, m in make_reader(f).iter_messages()]
    got = [d for topic, d in msgs if topic == keys.calibration]
    assert [d["version"] for d in got] == [0, 0, 4, 0]
    assert Calibration.from_dict(json.loads(got[2]["data"])).camera.fx == c4.camera.fx
