"""``nvbm play --role rover``: the rover's own IMU on ``<rover>/rover_imu``, paced like the UAV's player;
the UAV's player never publishes a rover key; on loopback a subscriber receives every sample in order."""

from __future__ import annotations

import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from nvbm.messages.events import make_events, make_imu
from nvbm.messages.keys import Keys
from nvbm.messages.recording import open_recording, write_recording
from nvbm.messages.rig import RoverImu
from nvbm.messages.wire import ImuBatch, WireLimits, decode, encode
from nvbm.play import PlayOptions, play, play_rover, play_start_time

ROVER = RoverImu(R_LR=np.eye(3), t_LR=[0.2, 0.0, 0.3], rate_hz=100.0, gyro_noise_density=2e-4,
                 accel_noise_density=1e-3, gyro_random_walk=2e-5, accel_random_walk=2e-4, time_offset_s=0.004)


class _Capture:
    """The parts of NodeIO the players use; every message decoded back from its bytes, by key."""

    def __init__(self):
        self.sent: dict[str, list] = {}
        self.keys: dict[str, str] = {}
        self.matching: dict = {}
        self.beats: list[tuple[str, float, dict]] = []

    def publisher(self, stream, key, *, express=True, drop=False, priority=None):
        self.sent[stream], self.keys[stream] = [], key
        self.matching[stream] = lambda: True
        return lambda msg: self.sent[stream].append((time.perf_counter(), decode(encode(msg))))

    def heartbeat(self, state, t, counters):
        self.beats.append((state, t, counters))


@pytest.fixture
def rover_rec(tmp_path):
    """0.3 s: UAV IMU 200 Hz from 0, events from 0.01 s, the rover IMU at 100 Hz from 0.002 s (its clock)."""
    from nvbm.sim.scenarios import get_scenario

    rig = replace(get_scenario("tiny").rig, rover_imu=ROVER)
    rng = np.random.default_rng(5)
    t_ev = np.sort(rng.uniform(0.01, 0.3, 300))
    ev = make_events(t_ev, rng.integers(0, 320, 300), rng.integers(0, 240, 300), rng.integers(0, 2, 300))
    imu = make_imu(np.arange(61) * 0.005, rng.normal(size=(61, 3)), rng.normal(size=(61, 3)))
    rover = make_imu(0.002 + np.arange(30) * 0.01, rng.normal(size=(30, 3)), rng.normal(size=(30, 3)))
    return open_recording(write_recording(tmp_path / "rec", rig, ev, imu, None, rover_imu=rover))


def test_rover_player_publishes_only_the_rover_imu_in_order_and_paced(rover_rec):
    io = _Capture()
    keys = Keys("nvbm", "uav1", "rover1")
    rate = 2.0
    started: list[float] = []
    res = play_rover(rover_rec, io, keys, PlayOptions(rate=rate, wait_for=()), threading.Event(), {},
                     on_start=lambda: started.append(time.perf_counter()))
    assert list(io.keys.items()) == [("rover_imu", "nvbm/rover1/rover_imu")]  # nothing else
    rover = rover_rec.rover_imu()
    assert res.rover_imu == rover.shape[0] == len(io.sent["rover_imu"])
    got = np.concatenate([m.samples() for _w, m in io.sent["rover_imu"]])
    np.testing.assert_array_equal(got["t"], rover["t"])  # the rover IMU's own clock, in order
    np.testing.assert_array_equal(got["gz"], rover["gz"])
    assert [m.seq for _w, m in io.sent["rover_imu"]] == list(range(1, rover.shape[0] + 1))
    # paced on the camera clock (t + time_offset_s) from the UAV player's start time, at `rate`
    t_start = play_start_time(rover_rec)
    wall = np.array([w for w, _m in io.sent["rover_imu"]])
    due = (rover["t"] + ROVER.time_offset_s - t_start) / rate
    assert np.all(wall - started[0] >= due - 1e-4)  # never early (a loaded host may be late)
    assert io.beats[-1][0] == "done" and io.beats[-1][2]["rover_imu"] == rover.shape[0]
    assert io.beats[-1][1] == pytest.approx(rover["t"][-1] + ROVER.time_offset_s)


def test_the_uav_player_never_publishes_a_rover_key(rover_rec):
    local, link = _Capture(), _Capture()
    keys = Keys("nvbm", "uav1", "rover1")
    play(rover_rec, local, link, keys, PlayOptions(rate=1000.0, wait_for=()), threading.Event(), {})
    used = set(local.keys.values()) | set(link.keys.values())
    assert used and all(k.startswith("nvbm/uav1/") or k == keys.truth for k in used), used
    assert keys.rover_imu not in used


def test_a_recording_without_rover_imu_is_refused(tmp_path, rover_rec):
    rec = open_recording(write_recording(tmp_path / "plain", rover_rec.rig, np.concatenate(list(rover_rec.events())),
                                         rover_rec.imu(), None))
    with pytest.raises(ValueError, match="has no rover IMU"):
        play_rover(rec, _Capture(), Keys(), PlayOptions(wait_for=()), threading.Event(), {})


def test_play_role_flags(rover_rec, tmp_path, capsys):
    from nvbm.cli import main

    plain = write_recording(tmp_path / "plain", replace(rover_rec.rig, rover_imu=None),
                            np.concatenate(list(rover_rec.events())), rover_rec.imu(), None)
    assert main(["play", "--role", "rover", str(plain), "--wait-for", ""]) == 2
    assert "has no rover IMU; expected a rover_imu.txt" in capsys.readouterr().err
    assert main(["play", str(rover_rec.path), "--rover-imu-topic", "/r"]) == 2
    assert "--rover-imu-topic: only with --role rover" in capsys.readouterr().err
    assert main(["play", "--role", "rover", str(rover_rec.path), "--loop"]) == 2
    assert "not with --role rover" in capsys.readouterr().err


def test_loopback_subscriber_receives_the_rover_imu_in_order(rover_rec, cluster):
    """The player as its own process, a client of this test's router; the test announces a back end
    (the player waits for it and for the subscriber), receives every sample in order, then the player ends."""
    from nvbm.messages.transport import NodeIO, SessionOptions, make_config, open_session
    from nvbm.up import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    prefix = f"rovertest{free_port()}"
    keys = Keys(prefix, "uav", "rover")
    limits = WireLimits.for_rover_imu(rover_rec.rig)
    got: list[ImuBatch] = []
    cfg = make_config(None, SessionOptions(mode="router", listen=(ep,), shared_memory=False))
    with open_session(cfg) as hub:
        sub = hub.declare_subscriber(keys.rover_imu, lambda s: got.append(decode(s.payload.to_bytes(), ImuBatch,
                                                                                 limits)))
        io = NodeIO(hub, keys, "backend", "rover")
        io.announce()
        cluster.start("rover-play", "play", "--role", "rover", str(rover_rec.path), "--mode", "client",
                      "--connect", ep, "--no-shm", "--prefix", prefix, "--wait-for", "backend", "--wait-s", "60",
                      "--rate", "2")
        assert cluster.wait("rover-play", 120) == 0, cluster.log("rover-play")[-3000:]
        time.sleep(0.1)
        sub.undeclare()
        io.close()
    summary = cluster.last_json("rover-play")["play"]
    rover = rover_rec.rover_imu()
    assert summary["role"] == "rover" and summary["rover_imu"] == rover.shape[0]
    assert [m.seq for m in got] == list(range(1, rover.shape[0] + 1))  # every sample, in order
    samples = np.concatenate([m.samples() for m in got])
    np.testing.assert_array_equal(samples["t"], rover["t"])
    for k in ("ax", "ay", "az", "gx", "gy", "gz"):
        np.testing.assert_array_equal(samples[k], rover[k])
