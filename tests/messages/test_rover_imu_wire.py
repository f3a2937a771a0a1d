"""The rover IMU's key and codec: ``<rover>/rover_imu``, put by a rover-side process; ImuBatch with the
rover IMU's own limits."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from nvbm.messages.events import make_imu
from nvbm.messages.keys import ROVER_IMU_ROLES, Keys
from nvbm.messages.rig import RoverImu
from nvbm.messages.wire import ImuBatch, WireError, WireLimits, decode, encode, rover_imu_batch


def test_the_key_is_on_the_rover_and_put_on_the_rover():
    k = Keys("nvbm", "uav1", "rover1")
    assert k.rover_imu == "nvbm/rover1/rover_imu"
    assert k.stream_of(k.rover_imu) == "rover_imu"
    assert not k.rover_imu.startswith("nvbm/uav1/")
    assert ROVER_IMU_ROLES["put"] == ("rover_play",) and "backend" in ROVER_IMU_ROLES["take"]
    from nvbm.messages.keys import LINK_PUTS, VEHICLE_ROLES

    assert "rover_play" in VEHICLE_ROLES["rover"] and "rover_play" not in VEHICLE_ROLES["uav"]
    assert all("rover_imu" not in LINK_PUTS[r] for r in VEHICLE_ROLES["uav"])
    assert "frontend" not in ROVER_IMU_ROLES["put"] and "play" not in ROVER_IMU_ROLES["put"]


def test_codec_round_trip_and_limits(paper_rig):
    rng = np.random.default_rng(0)
    imu = make_imu(np.arange(5) * 0.01, rng.normal(size=(5, 3)), rng.normal(size=(5, 3)))
    msg = decode(encode(rover_imu_batch(imu, 7, 123)), ImuBatch)
    assert (msg.seq, msg.stamp_ns) == (7, 123)
    for k in imu.dtype.names:
        np.testing.assert_array_equal(msg.samples()[k], imu[k])
    rov = RoverImu(np.eye(3), np.zeros(3), 50.0, 1e-4, 1e-3, 1e-5, 1e-4)
    lim = WireLimits.for_rover_imu(replace(paper_rig, rover_imu=rov))
    assert lim.imu_samples == 51  # 1 s at the rover IMU's 50 Hz
    assert WireLimits.for_rover_imu(paper_rig) == WireLimits()  # no table: the default limits
    big = make_imu(np.arange(52) * 0.02, np.zeros((52, 3)), np.zeros((52, 3)))
    with pytest.raises(WireError, match="over the limit"):
        decode(encode(rover_imu_batch(big, 1, 0)), ImuBatch, lim)
