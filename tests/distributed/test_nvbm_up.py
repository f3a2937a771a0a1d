"""``nvbm up`` end to end on loopback: separate processes, clean stop, live vs offline numbers."""

from __future__ import annotations

import json
import subprocess

import numpy as np

from nvbm.messages.outdir import nvbm_kind
from nvbm.up import cmd_up


def _tum_rows(path) -> int:
    return sum(1 for line in open(path) if line.strip() and not line.startswith("#"))


def test_up_matches_the_offline_run(square3, tmp_path):
    out = tmp_path / "up"
    rc = cmd_up(str(square3), out, rate=1.0, estimators="tdkf,smoother", offline=True, timeout_s=90)
    assert rc == 0, (out / "logs" / "station.log").read_text()[-2000:]
    live = json.loads((out / "live" / "report.json").read_text())
    off = json.loads((out / "offline" / "report.json").read_text())
    md = (out / "live" / "report.md").read_text()  # the same report as `nvbm run`, in markdown too
    assert "Table I" in md and "Received at the station" in md
    # every node gone: nothing still runs with this output folder in its command line
    ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    assert str(out) not in ps
    # >= 95 % of the estimates the back end published reached the station, and of the offline count
    tdkf = live["estimates"]["tdkf"]
    assert tdkf["ratio"] >= 0.95
    n_off = _tum_rows(out / "offline" / "tdkf.tum")
    assert tdkf["received"] >= 0.95 * n_off, (tdkf, n_off)
    # errors within 1.5x of the offline run on the same recording (ground truth: the recording's)
    e_live = live["tdkf_metrics"]["position_error_norm_mean_m"]
    e_off = off["tdkf_metrics"]["position_error_norm_mean_m"]
    assert e_live <= 1.5 * e_off, (e_live, e_off)
    assert live["smoother_metrics"]["n"] > 50
    assert live["smoother_metrics"]["position_error_norm_mean_m"] < 0.05
    assert all(v == 0 for v in live["rx_errors"].values())
    # latencies were measured for every estimate (no wall-clock assertion: figures are in the bench)
    assert live["latency_ms"]["tdkf"]["n"] == tdkf["received"]
    # raw events never reached the station (they stay on the UAV's local bus)
    assert "events" not in live["streams"] and {"imu", "tracks", "nvbm", "tdkf", "smoother", "truth"} <= set(live["streams"])
    for f in ("tdkf.tum", "smoother.tum", "report.json", "recording.mcap"):
        assert (out / "live" / f).is_file(), f
    assert (out / "comparison.md").read_text().count("|") > 10
    assert nvbm_kind(out) == "up"  # a later `nvbm up --force` may replace it


def test_station_mcap_has_json_schemas(square3, tmp_path):
    from mcap.reader import make_reader

    out = tmp_path / "up"
    assert cmd_up(str(square3), out, rate=2.0, estimators="tdkf", offline=False, timeout_s=90) == 0
    with open(out / "live" / "recording.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        schemas = {s.id: s for s in summary.schemas.values()}
        assert {"nvbm/uav/imu", "nvbm/uav/tracks", "nvbm/rover/estimate/tdkf", "/tdkf/pose", "nvbm/truth/uav"} <= set(topics)
        for c in topics.values():
            assert c.message_encoding == "json"
            assert schemas[c.schema_id].encoding == "jsonschema"
            json.loads(schemas[c.schema_id].data)
        n = 0
        for _schema, channel, message in reader.iter_messages(topics=["nvbm/rover/estimate/tdkf"]):
            d = json.loads(message.data)
            assert d["source"] == "tdkf" and len(d["q_xyzw"]) == 4 and np.isfinite(d["p_LB"]).all()
            n += 1
        assert n > 100
