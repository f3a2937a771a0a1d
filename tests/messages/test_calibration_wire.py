"""The calibration message (``nvbm/<rover>/calibration``): round trip, bad payloads, the tracks' version field."""

from __future__ import annotations

import json
from dataclasses import replace

import msgspec
import numpy as np
import pytest

from nvbm.messages.calibration import Calibration
from nvbm.messages.events import NVBM_DTYPE, TRACK_DTYPE
from nvbm.messages.keys import CALIBRATION_ROLES, Keys
from nvbm.messages.rig import Uncertainty
from nvbm.messages.wire import (CalibrationMsg, NvbmBatch, TrackSet, WireError, WireLimits, calibration_msg, decode,
                                encode, nvbm_batch, track_set)
from nvbm.sim.scenarios import get_scenario


@pytest.fixture(scope="module")
def cal() -> Calibration:
    rig = get_scenario("paper-hover").rig
    c = Calibration.from_rig(rig)
    return replace(c, version=7, t_s=3.25, camera=replace(c.camera, fx=c.camera.fx * 1.003),
                   gravity_direction_L=np.array([0.0, np.sin(0.05), -np.cos(0.05)]),
                   sigma=Uncertainty(focal_rel=0.001, t_CB_m=np.array([0.001, 0.002, 0.003])), observed=("focal",))


def test_round_trip(cal):
    payload = encode(calibration_msg(cal, seq=3, stamp_ns=123))
    msg = decode(payload, CalibrationMsg)
    assert (msg.seq, msg.stamp_ns, msg.version) == (3, 123, 7)
    back = msg.calibration()
    assert back.to_dict() == cal.to_dict()
    assert back.camera.fx == cal.camera.fx and back.version == 7
    assert np.array_equal(back.gravity_direction_L, cal.gravity_direction_L)


def _with(cal, **edit) -> bytes:
    d = cal.to_dict()
    for path, v in edit.items():
        obj = d
        keys = path.split("__")
        for k in keys[:-1]:
            obj = obj[k]
        obj[keys[-1]] = v
    return encode(CalibrationMsg(1, 0, d["version"], json.dumps(d)))


@pytest.mark.parametrize("edit, match", [
    ({"schema": "nvbm.calibration/9"}, r"schema\]"),
    ({"camera__fx": -1.0}, r"camera\.fx"),
    ({"R_CB": [[2.0, 0, 0], [0, 1, 0], [0, 0, 1]]}, r"R_CB\].*rotation"),
    ({"gravity_direction_L": [0.0, 0.0, -2.0]}, r"gravity_direction_L.*unit"),
    ({"landmarks__positions": [[0.0, 0.0, 0.0]]}, r"landmarks\.positions"),
    ({"sigma": {"focal_rel": -0.1}}, r"sigma\.focal_rel"),
    ({"time_offset_s": None}, r"time_offset_s"),
])
def test_bad_calibration_bodies_are_rejected_naming_the_field(cal, edit, match):
    with pytest.raises(WireError, match=r"nvbm\.Calibration v1: data \[" + match):
        decode(_with(cal, **edit))


def test_other_bad_payloads(cal):
    good = calibration_msg(cal, 1, 0)
    with pytest.raises(WireError, match="not JSON"):
        decode(encode(CalibrationMsg(1, 0, 7, "{not json")))
    with pytest.raises(WireError, match=r"version 8 but data \[version\] 7"):
        decode(encode(CalibrationMsg(1, 0, 8, good.data)))
    with pytest.raises(WireError, match="malformed body"):
        decode(encode(CalibrationMsg(1, 0, -1, good.data)))
    with pytest.raises(WireError, match="malformed body"):
        decode(msgspec.msgpack.encode(["nvbm.Calibration", 1, [1, 0, 7]]))  # data missing
    with pytest.raises(WireError, match="unknown version 2"):
        decode(msgspec.msgpack.encode(["nvbm.Calibration", 2, [1, 0, 7, good.data]]))
    with pytest.raises(WireError, match="7 landmarks: over the limit of 5"):
        decode(encode(good), limits=WireLimits(rows=5))
    with pytest.raises(WireError, match="unexpected schema"):
        decode(encode(good), TrackSet)


def test_tracks_and_nvbms_carry_the_calibration_version_compatibly():
    rows = np.zeros(2, TRACK_DTYPE)
    rows["landmark_id"] = [1, 2]
    ts = decode(encode(track_set(rows, 1.0, 5, 0, calibration_version=4)), TrackSet)
    assert ts.calibration_version == 4
    # a sender that predates the field: its tracks read as version 0 (the rig file)
    old = msgspec.msgpack.encode(["nvbm.TrackSet", 1, [5, 0, 1.0, [1], [1.0], [2.0], [0.1], False]])
    assert decode(old, TrackSet).calibration_version == 0
    nv = np.zeros(1, NVBM_DTYPE)
    assert decode(encode(nvbm_batch(nv, 1, 0, calibration_version=2)), NvbmBatch).calibration_version == 2
    old = msgspec.msgpack.encode(["nvbm.NvbmBatch", 1, [1, 0, 1.0, 0.02, [1], [500.0], [1.0], [2.0], [30]]])
    assert decode(old, NvbmBatch).calibration_version == 0


def test_the_calibration_key_and_its_roles():
    k = Keys(prefix="p", uav="u", rover="r")
    assert k.calibration == "p/r/calibration"
    assert k.link_streams()["calibration"] == k.calibration and k.stream_of(k.calibration) == "calibration"
    assert CALIBRATION_ROLES == {"put": ("backend",), "take": ("frontend", "backend", "station")}
