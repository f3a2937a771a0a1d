"""The station shows the live front end's overload sheds (issue 19, item 3): its view and report.json."""

from __future__ import annotations

import json
import queue

from nvbm.frontend.node import FrontendNode
from nvbm.messages.keys import Keys
from nvbm.messages.wire import Status
from nvbm.sim.scenarios import get_scenario
from nvbm.station.live import StationState, render


class _IO:
    def __init__(self):
        self.inbox = queue.Queue()

    def publisher(self, *a, **k):
        return lambda msg: 0

    def subscribe(self, *a, **k):
        pass

    def watch_alive(self, cb):
        pass


def _status(counters: dict) -> Status:
    return Status(1, 0, "frontend", "uav", "running", 1.0, {k: float(v) for k, v in counters.items()})


def test_the_front_ends_sheds_reach_the_view_and_the_report():
    node = FrontendNode(get_scenario("paper-square").rig, Keys(), _IO(), _IO())
    st = StationState()
    try:
        st.on_status(_status(node.counters()))  # a node that never shed: listed, the view unchanged
        assert st.report()["shed"]["frontend/uav"]["level_max"] == 0
        assert "shed" not in render(st.snapshot())
        node.shed.level = node.shed.level_max = 3
        node.stats.shed_packets, node.stats.shed_events = 12, 34_000
        node.stats.inbox_age_ms, node.stats.inbox_age_ms_max, node.stats.inbox_depth = 96.0, 480.0, 5
        st.on_status(_status(node.counters()))
        line = [ln for ln in render(st.snapshot()).splitlines() if ln.startswith("shed")]
        assert line == ["shed frontend/uav: level 3 (max 3)  events 34000  packets 12  windows 0  "
                        "inbox 96 ms (max 480) 5 queued"]
        rep = json.loads(json.dumps(st.report()))
        sh = rep["shed"]["frontend/uav"]
        assert (sh["level"], sh["events"], sh["packets"], sh["inbox_age_ms_max"]) == (3, 34000, 12, 480.0)
        assert set(sh["time_s"]) == {"0", "1", "2", "3"}
        assert rep["nodes"]["frontend/uav"]["shed.events"] == 34000  # the raw counters stay where they were
    finally:
        st.close()


def test_nodes_without_shed_counters_are_not_listed():
    st = StationState()
    try:
        st.on_status(Status(1, 0, "backend", "rover", "running", 1.0, {"tdkf": 5.0}))
        assert st.report()["shed"] == {} and st.snapshot()["shed"] == {}
    finally:
        st.close()
