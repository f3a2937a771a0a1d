"""Wire codec (messages/wire.py): round trips, version/schema errors, sizes, the estimate's rotation (no Zenoh)."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from nvbm.messages import wire
from nvbm.messages.calibration import Calibration
from nvbm.messages.events import ESTIMATE_DTYPE, EVENT_DTYPE, NVBM_DTYPE, POSE_DTYPE, TRACK_DTYPE, make_events, make_imu
from nvbm.sim.scenarios import get_scenario


def _rng():
    return np.random.default_rng(7)


def test_every_message_round_trips_with_schema_and_version():
    rng = _rng()
    ev = make_events(np.sort(rng.uniform(0, 1, 50)), rng.integers(0, 640, 50), rng.integers(0, 480, 50),
                     rng.integers(0, 2, 50))
    imu = make_imu(rng.uniform(0, 1, 3), rng.normal(size=(3, 3)), rng.normal(size=(3, 3)))
    nv = np.zeros(3, NVBM_DTYPE)
    nv["t"], nv["window_s"], nv["landmark_id"] = 0.5, 0.01, [1, 2, 3]
    nv["freq_hz"], nv["u_px"], nv["v_px"], nv["n_transitions"] = [200, 250, 300], [1.5, 2.5, 3.5], [4.0, 5, 6], [9, 8, 7]
    tr = np.zeros(2, TRACK_DTYPE)
    tr["t"], tr["landmark_id"], tr["u_px"], tr["v_px"], tr["var_px2"] = 0.5, [4, 5], [10.25, 11], [12, 13.5], [0.1, 0.2]
    est = np.zeros(1, ESTIMATE_DTYPE)
    est[0] = (1.25, 1, 2, 3, 0, 0, 0, 1, 0.1, 0.2, 0.3, 1e-4, 2e-4, 3e-4, 2, 7)
    gt = np.zeros(2, POSE_DTYPE)
    gt["t"], gt["px"], gt["qw"] = [0.0, 0.005], [1.0, 1.1], 1.0
    msgs = [
        wire.event_packet(ev, 1, 10),
        wire.imu_batch(imu, 2, 11, events_seq=1),
        wire.nvbm_batch(nv, 3, 12),
        wire.track_set(tr, 0.5, 4, 13, window_closed=True),
        wire.estimate_from_row(est, "tdkf", 5, 14, compute_ms=0.5, origin_stamp_ns=9, feedback=True,
                               gyro_bias_B=np.array([1e-3, 2e-3, 3e-3])),
        wire.truth_batch(gt, 6, 15),
        wire.Status(7, 16, "backend", "rover", "running", 1.0, {"imu": 3.0}),
        wire.calibration_msg(Calibration.from_rig(get_scenario("tiny").rig, version=2), 8, 17),
        wire.ClockSync(9, 18, 100, 200, 300),
        wire.estimate_from_row(est, "tdkf", 10, 19, compute_ms=0.5, origin_stamp_ns=9,
                               rover_w_L=np.array([0.0, 0.1, -0.5])),
    ]
    assert {type(m) for m in msgs} == set(wire.SCHEMAS.values())
    for m in msgs:
        data = wire.encode(m)
        head = msgspec.msgpack.decode(data)
        assert head[0] == m.SCHEMA and head[1] == m.VERSION
        back = wire.decode(data)
        assert back == m
        assert wire.decode(data, type(m)) == m
    np.testing.assert_array_equal(msgs[0].events(), ev)
    np.testing.assert_array_equal(wire.decode(wire.encode(msgs[1])).samples(), imu)
    np.testing.assert_array_equal(msgs[2].rows(), nv)
    np.testing.assert_array_equal(msgs[3].rows(), tr)
    np.testing.assert_array_equal(msgs[4].row(), est)
    np.testing.assert_array_equal(msgs[5].poses(), gt)


def test_bad_payloads_are_one_wire_error_each():
    imu = wire.imu_batch(make_imu([0.0], [[0, 0, 9.81]], [[0, 0, 0]]), 1, 1)
    good = wire.encode(imu)
    body = msgspec.msgpack.decode(good)[2]
    cases = {
        "malformed payload": b"\x00garbage",
        "unknown schema": msgspec.msgpack.encode(["nvbm.Nope", 1, []]),
        "unknown version 2": msgspec.msgpack.encode(["nvbm.ImuBatch", 2, body]),
        "malformed body": msgspec.msgpack.encode(["nvbm.ImuBatch", 1, ["x"]]),
        "unexpected schema": wire.encode(wire.Status(1, 1, "a", "b", "running", 0.0, {})),
        "truncated": good[:-5],
    }
    for what, data in cases.items():
        with pytest.raises(wire.WireError):
            wire.decode(data, wire.ImuBatch)
    with pytest.raises(wire.WireError, match="unknown version 2"):
        wire.decode(cases["unknown version 2"])
    with pytest.raises(wire.WireError, match="data bytes"):
        wire.decode(wire.encode(wire.EventPacket(1, 1, 5, b"\x00" * 13)))
    assert issubclass(wire.WireError, wire.NvbmError)


def test_event_packets_are_13_bytes_per_event():
    ev = np.zeros(1000, EVENT_DTYPE)
    assert len(wire.encode(wire.event_packet(ev, 1, 1))) < 1000 * 13 + 64


def test_estimate_rotation_matches_scipy_and_rejects_bad_quaternions():
    """``Estimate.R_LB`` (the front end's feedback path) is scipy's matrix of the normalised
    quaternion, to 1e-14, for unnormalised quaternions of both signs; zero and NaN raise."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(11)
    for q in rng.normal(size=(200, 4)) * rng.uniform(0.1, 10.0, (200, 1)):
        est = wire.Estimate(1, 1, "tdkf", 0.0, (0.0, 0.0, 0.0), tuple(q.tolist()), (0.0, 0.0, 0.0), [0.0] * 9, 2, 4,
                            0.1, 1)
        R = est.R_LB()
        np.testing.assert_allclose(R, Rotation.from_quat(q).as_matrix(), atol=1e-14)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
    for bad in ((0.0, 0.0, 0.0, 0.0), (float("nan"), 0.0, 0.0, 1.0), (float("inf"), 0.0, 0.0, 1.0)):
        est = wire.Estimate(1, 1, "tdkf", 0.0, (0.0, 0.0, 0.0), bad, (0.0, 0.0, 0.0), [0.0] * 9, 2, 4, 0.1, 1)
        with pytest.raises(ValueError, match="q_xyzw"):
            est.R_LB()
