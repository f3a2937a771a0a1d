"""ROS 1 / ROS 2 bag reader: bags written by the rosbags writers from a simulated recording."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from formats_samples import (EVENTS_TOPIC, IMU_TOPIC, assert_same_nvbm, front_end_nvbm, sim_rec,  # noqa: F401
                             write_rosbag1, write_rosbag2)
from nvbm.messages.errors import RecordingError
from nvbm.messages.formats import open_any
from nvbm.messages.formats.rosbag import EVENT_ARRAY, decode_event_array, typestore

KINDS = ("ros1", "ros2-sqlite3", "ros2-mcap")


def _write(kind, tmp_path, sim, **kw):
    if kind == "ros1":
        return write_rosbag1(tmp_path / "rec.bag", sim, **kw)
    return write_rosbag2(tmp_path / "bag", sim, storage=kind.split("-")[1], **kw)


@pytest.mark.parametrize("kind", KINDS)
def test_bag_roundtrip_events_imu_and_nvbm(kind, tmp_path, sim_rec):
    bag = _write(kind, tmp_path, sim_rec)
    rec = open_any(bag, sim_rec.folder / "rig.toml")
    assert (rec.events_topic, rec.imu_topic) == (EVENTS_TOPIC, IMU_TOPIC)  # found by message type
    got = np.concatenate(list(rec.events(batch_events=20_000)))
    ref = sim_rec.events
    assert got.shape == ref.shape
    np.testing.assert_allclose(got["t"], ref["t"], rtol=0, atol=1e-9)  # ns stamps: exact to 1 ns
    for k in ("x", "y", "p"):
        np.testing.assert_array_equal(got[k], ref[k])
    imu = rec.imu()
    np.testing.assert_allclose(imu["t"], sim_rec.imu["t"], rtol=0, atol=1e-9)
    for k in ("ax", "ay", "az", "gx", "gy", "gz"):
        np.testing.assert_array_equal(imu[k], sim_rec.imu[k])  # float64 in the message: exact
    assert rec.duration_s() == pytest.approx((ref["t"][0], ref["t"][-1]), abs=1e-9)
    assert_same_nvbm(front_end_nvbm(rec, tmp_path / "out"), sim_rec.nvbm)


@pytest.mark.parametrize("ros1", [True, False])
@pytest.mark.parametrize("frame_id", ["", "a", "dvs", "camera"])
def test_numpy_decoder_matches_rosbags_deserializer(ros1, frame_id):
    store = typestore(ros1=ros1)
    T = store.types
    rng = np.random.default_rng(3)
    n = 7
    evs = [T["dvs_msgs/msg/Event"](x=int(rng.integers(0, 640)), y=int(rng.integers(0, 480)),
                                   ts=T["builtin_interfaces/msg/Time"](sec=int(rng.integers(0, 2**31)),
                                                                       nanosec=int(rng.integers(0, 10**9))),
                                   polarity=bool(rng.integers(0, 2))) for _ in range(n)]
    kw = {"seq": 3} if ros1 else {}
    hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=2), frame_id=frame_id, **kw)
    msg = T[EVENT_ARRAY](header=hdr, height=480, width=640, events=evs)
    raw = store.serialize_ros1(msg, EVENT_ARRAY) if ros1 else store.serialize_cdr(msg, EVENT_ARRAY)
    ev, width, height = decode_event_array(raw, cdr=not ros1)
    back = store.deserialize_ros1(raw, EVENT_ARRAY) if ros1 else store.deserialize_cdr(raw, EVENT_ARRAY)
    assert (width, height) == (640, 480)
    assert ev["x"].tolist() == [e.x for e in back.events]
    assert ev["y"].tolist() == [e.y for e in back.events]
    assert ev["sec"].tolist() == [e.ts.sec for e in back.events]
    assert ev["nsec"].tolist() == [e.ts.nanosec for e in back.events]
    assert ev["p"].astype(bool).tolist() == [e.polarity for e in back.events]
    with pytest.raises(ValueError, match="shorter"):
        decode_event_array(bytes(raw)[:-3], cdr=not ros1)


def test_topics_given_and_wrong_topic(tmp_path, sim_rec):
    bag = write_rosbag1(tmp_path / "rec.bag", sim_rec)
    rig = sim_rec.folder / "rig.toml"
    rec = open_any(bag, rig, events_topic=EVENTS_TOPIC, imu_topic=IMU_TOPIC)
    assert rec.imu().shape == sim_rec.imu.shape
    with pytest.raises(RecordingError, match=r"no topic '/camera/events'; topics are /dvs/events \(dvs_msgs/msg/EventArray\)"):
        open_any(bag, rig, events_topic="/camera/events")
    with pytest.raises(RecordingError, match="topic '/dvs/imu' is sensor_msgs/msg/Imu; expected dvs_msgs/msg/EventArray"):
        open_any(bag, rig, events_topic=IMU_TOPIC)


def test_bag_without_imu_and_without_rig(tmp_path, sim_rec):
    bag = write_rosbag2(tmp_path / "bag", sim_rec, imu=False)
    with pytest.raises(RecordingError, match="no rig for this bag; expected --rig RIG.toml"):
        open_any(bag)
    shutil.copy(sim_rec.folder / "rig.toml", bag / "rig.toml")  # a rig.toml inside the bag folder
    rec = open_any(bag)
    assert rec.imu_topic is None and rec.imu().shape == (0,)


def test_truncated_ros1_bag_inside_its_first_chunk_is_one_clear_error(tmp_path, sim_rec):
    bag = write_rosbag1(tmp_path / "rec.bag", sim_rec)  # 1 MiB chunks: a cut at 25 % is inside the first
    data = bag.read_bytes()
    bag.write_bytes(data[: len(data) // 4])
    with pytest.raises(RecordingError, match=r"rec\.bag: not a readable ROS 1 bag .*truncated\? \(no complete chunk"):
        open_any(bag, sim_rec.folder / "rig.toml")


def test_not_a_bag_is_one_clear_error(tmp_path, sim_rec):
    bag = tmp_path / "rec.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n" + bytes(1000))  # the right magic, then nothing a record can be
    with pytest.raises(RecordingError, match=r"rec\.bag: not a readable ROS 1 bag"):
        open_any(bag, sim_rec.folder / "rig.toml")


def _check_complete_part(rec, sim_rec):
    """``rec``'s events and IMU are a prefix of the original, 35-65 % of it (a cut at 60 % of the bytes,
    less the chunk it falls in), and the front end runs on it."""
    assert (rec.events_topic, rec.imu_topic) == (EVENTS_TOPIC, IMU_TOPIC)
    got = np.concatenate(list(rec.events(batch_events=20_000)))
    ref = sim_rec.events
    n = got.shape[0]
    assert 0.35 * ref.shape[0] < n < 0.65 * ref.shape[0], (n, ref.shape[0])
    np.testing.assert_allclose(got["t"], ref["t"][:n], rtol=0, atol=1e-9)  # a prefix, exact to the 1 ns stamps
    for k in ("x", "y", "p"):
        np.testing.assert_array_equal(got[k], ref[k][:n])
    imu = rec.imu()
    m = imu.shape[0]
    assert 0 < m < sim_rec.imu.shape[0]
    np.testing.assert_allclose(imu["t"], sim_rec.imu["t"][:m], rtol=0, atol=1e-9)
    for k in ("ax", "ay", "az", "gx", "gy", "gz"):
        np.testing.assert_array_equal(imu[k], sim_rec.imu[k][:m])
    # messages are written in time order, so IMU and events both end in the last complete chunk
    assert abs(imu["t"][-1] - got["t"][-1]) < 0.01
    assert rec.duration_s() == pytest.approx((ref["t"][0], got["t"][-1]), abs=1e-9)
    return got


@pytest.mark.parametrize("compression", ["none", "bz2", "lz4"])
def test_truncated_ros1_bag_gives_its_complete_chunks_with_a_warning(compression, tmp_path, sim_rec):
    bag = write_rosbag1(tmp_path / "rec.bag", sim_rec, chunk_bytes=64 << 10, compression=compression)
    data = bag.read_bytes()
    bag.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.warns(UserWarning, match=r"rec\.bag: not a readable ROS 1 bag .*complete part sequentially: \d+ "
                                         r"messages in \d+ chunks"):
        rec = open_any(bag, sim_rec.folder / "rig.toml")
    got = _check_complete_part(rec, sim_rec)
    if compression == "none":
        nvbm = front_end_nvbm(rec, tmp_path / "out")
        assert nvbm.shape[0] < sim_rec.nvbm.shape[0]
        # the front end is causal: the NVBMs of windows that closed before the cut are those of the full recording
        cut = got["t"][-1] - 0.05
        assert_same_nvbm(nvbm[nvbm["t"] <= cut], sim_rec.nvbm[sim_rec.nvbm["t"] <= cut])


def test_truncated_ros2_sqlite3_bag_is_one_clear_error(tmp_path, sim_rec):
    bag = write_rosbag2(tmp_path / "bag", sim_rec, storage="sqlite3")
    (f,) = bag.glob("*.db3")
    data = f.read_bytes()
    f.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.raises(RecordingError, match=r"bag: not a readable ROS 2 bag folder .*is it truncated\?"):
        open_any(bag, sim_rec.folder / "rig.toml")


def test_truncated_ros2_mcap_bag_gives_its_complete_chunks_with_a_warning(tmp_path, sim_rec):
    bag = write_rosbag2(tmp_path / "bag", sim_rec, storage="mcap")  # rosbags' fixed 1 MiB chunks
    (f,) = bag.glob("*.mcap")
    data = f.read_bytes()
    f.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.warns(UserWarning, match=r"bag: not a readable ROS 2 bag folder .*complete part sequentially"):
        rec = open_any(bag, sim_rec.folder / "rig.toml")
    _check_complete_part(rec, sim_rec)
    f.write_bytes(data[: len(data) // 4])  # inside the first chunk: nothing complete
    with pytest.raises(RecordingError, match=r"bag: not a readable ROS 2 bag folder .*no complete chunk"):
        open_any(bag, sim_rec.folder / "rig.toml")
