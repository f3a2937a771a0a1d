"""The rover's own IMU in every format that can hold one: ECD ``rover_imu.txt`` (events.txt or
events.npz folders), HDF5 ``rover_imu/``, ROS bags with ``rover_imu_topic``; AEDAT4 cannot (an error
when asked); ``nvbm convert`` carries it; a recorded rover IMU needs the rig's ``[rover_imu]``."""

from __future__ import annotations

import math
import shutil
from dataclasses import replace

import numpy as np
import pytest

from nvbm.messages.errors import RecordingError
from nvbm.messages.events import IMU_DTYPE, ROVER_IMU_DTYPE, make_events, make_imu
from nvbm.messages.formats import open_any
from nvbm.messages.formats.hdf5 import write_hdf5
from nvbm.messages.formats.rosbag import EVENT_ARRAY, IMU_MSG, typestore
from nvbm.messages.recording import open_recording, write_recording
from nvbm.messages.rig import RoverImu

ROVER = RoverImu(R_LR=np.eye(3), t_LR=[0.2, 0.0, 0.3], rate_hz=100.0, gyro_noise_density=2e-4,
                 accel_noise_density=1e-3, gyro_random_walk=2e-5, accel_random_walk=2e-4, time_offset_s=0.002)


def _samples(n: int, rate: float, seed: int, t0: float = 0.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = t0 + np.arange(n) / rate
    return make_imu(t, rng.normal([0, 0, 9.81], 0.5, (n, 3)), rng.normal(0, 0.3, (n, 3)))


@pytest.fixture
def rig(paper_rig):
    return replace(paper_rig, rover_imu=ROVER)


@pytest.fixture
def streams(rig):
    rng = np.random.default_rng(0)
    n = 400
    t = np.sort(rng.uniform(0.0, 0.5, n))
    ev = make_events(t, rng.integers(0, rig.camera.width, n), rng.integers(0, rig.camera.height, n),
                     rng.integers(0, 2, n))
    return ev, _samples(100, 200.0, 1), _samples(50, 100.0, 2, t0=0.0013)


def _assert_same(got, ref, atol=0.0):
    assert got is not None and got.dtype == ROVER_IMU_DTYPE and got.shape == ref.shape
    np.testing.assert_allclose(got["t"], ref["t"], rtol=0, atol=atol)
    for k in IMU_DTYPE.names[1:]:
        np.testing.assert_array_equal(got[k], ref[k])


@pytest.mark.parametrize("fmt", ["txt", "npz"])
def test_ecd_folder_round_trip(tmp_path, rig, streams, fmt):
    ev, imu, rover = streams
    folder = write_recording(tmp_path / "rec", rig, ev, imu, None, fmt=fmt, rover_imu=rover)
    assert (folder / "rover_imu.txt").is_file()
    rec = open_recording(folder)
    assert rec.rig.rover_imu == ROVER
    _assert_same(rec.rover_imu(), rover, atol=5e-10)  # t written to the nanosecond
    _assert_same(open_any(folder).rover_imu(), rover, atol=5e-10)
    np.testing.assert_array_equal(rec.imu()["gx"], imu["gx"])  # the UAV's own IMU untouched


def test_without_rover_imu_the_rover_is_static(tmp_path, paper_rig, streams):
    ev, imu, _ = streams
    folder = write_recording(tmp_path / "rec", paper_rig, ev, imu, None)
    assert open_recording(folder).rover_imu() is None
    assert not (folder / "rover_imu.txt").exists()
    # a rig with [rover_imu] but no recorded samples (the live rover IMU comes over the bus) opens
    folder2 = write_recording(tmp_path / "rec2", replace(paper_rig, rover_imu=ROVER), ev, imu, None)
    assert open_recording(folder2).rover_imu() is None


def test_overwrite_removes_a_stale_rover_imu(tmp_path, rig, streams):
    ev, imu, rover = streams
    folder = write_recording(tmp_path / "rec", rig, ev, imu, None, rover_imu=rover)
    write_recording(folder, rig, ev, imu, None, overwrite=True)
    assert not (folder / "rover_imu.txt").exists()


def test_recorded_rover_imu_needs_the_rig_table(tmp_path, paper_rig, rig, streams):
    ev, imu, rover = streams
    folder = write_recording(tmp_path / "rec", rig, ev, imu, None, rover_imu=rover)
    with pytest.raises(RecordingError, match=r"rover_imu\.txt: the rover's IMU is recorded but the rig .* has no "
                                             r"\[rover_imu\] table; expected its mount R_LR/t_LR"):
        open_recording(folder, paper_rig)


@pytest.mark.parametrize(
    "edit, line, message",
    [
        (lambda ls: ls[:3] + [ls[4], ls[3]] + ls[5:], 5, "strictly increasing"),
        (lambda ls: ls[:6] + ["0.5 1 2 nan 4 5 6"] + ls[7:], 7, "finite"),
        (lambda ls: ls[:2] + ["0.02 1 2 3 4 5"] + ls[3:], 3, "expected 7 columns 't ax ay az gx gy gz'"),
        (lambda ls: ["# rover IMU, frame R", ""] + ls[:1] + ["0.0 1 2 3 4 x 6"] + ls[2:], 4, "column 6 (gy)"),
    ],
)
def test_bad_rover_imu_txt_names_its_line(tmp_path, rig, streams, edit, line, message):
    ev, imu, rover = streams
    folder = write_recording(tmp_path / "rec", rig, ev, imu, None, rover_imu=rover)
    path = folder / "rover_imu.txt"
    path.write_text("\n".join(edit(path.read_text().splitlines())) + "\n")
    with pytest.raises(RecordingError) as exc:
        open_recording(folder).rover_imu()
    assert str(exc.value).startswith(f"{path}:{line}: "), str(exc.value)
    assert message in str(exc.value)


def test_rover_imu_txt_with_a_bom_reads(tmp_path, rig, streams):
    ev, imu, rover = streams
    folder = write_recording(tmp_path / "rec", rig, ev, imu, None, rover_imu=rover)
    path = folder / "rover_imu.txt"
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    _assert_same(open_recording(folder).rover_imu(), rover, atol=5e-10)


def test_ecd_takes_no_rover_imu_topic(tmp_path, rig, streams):
    ev, imu, rover = streams
    folder = write_recording(tmp_path / "rec", rig, ev, imu, None, rover_imu=rover)
    with pytest.raises(RecordingError, match="the rover's IMU is its rover_imu.txt.*expected no --rover-imu-topic"):
        open_any(folder, rover_imu_topic="/rover/imu")


# ---------------------------------------------------------------------------------------------
# HDF5


def test_hdf5_round_trip_and_checks(tmp_path, rig, paper_rig, streams):
    ev, imu, rover = streams
    rig.save(tmp_path / "rig.toml")
    h5 = write_hdf5(tmp_path / "rec.h5", ev, imu, None, rover_imu=rover)
    rec = open_any(h5)
    _assert_same(rec.rover_imu(), rover, atol=0.5e-6)  # integer microseconds
    paper_rig.save(tmp_path / "static.toml")
    with pytest.raises(RecordingError, match=r"rec\.h5 \[rover_imu\]: the rover's IMU is recorded but the rig"):
        open_any(h5, tmp_path / "static.toml")
    plain = write_hdf5(tmp_path / "plain.h5", ev, imu, None)
    assert open_any(plain).rover_imu() is None
    with pytest.raises(RecordingError, match="no rover IMU group '/r'"):
        open_any(plain, rover_imu_topic="/r")


def test_convert_carries_the_rover_imu_both_ways(tmp_path, rig, streams):
    from nvbm.convert import convert

    ev, imu, rover = streams
    folder = write_recording(tmp_path / "rec", rig, ev, imu, None, rover_imu=rover)
    h5 = convert(folder, tmp_path / "h5" / "rec.h5", fmt="h5")
    _assert_same(open_any(h5).rover_imu(), rover, atol=0.5e-6)
    back = convert(h5, tmp_path / "back", fmt="ecd")
    rec = open_recording(back)
    assert rec.rig.rover_imu == ROVER
    _assert_same(rec.rover_imu(), rover, atol=0.5e-6)


# ---------------------------------------------------------------------------------------------
# ROS bags: the rover IMU only from the topic given

UAV_TOPIC, ROVER_TOPIC, EV_TOPIC = "/uav/imu", "/a_rover/imu", "/dvs/events"  # the rover's sorts first


def _stamp(store, t):
    sec = int(math.floor(t))
    return store.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9)))


def _imu_msgs(store, topic, imu, ros1):
    T = store.types
    cov = np.zeros(9)
    V = T["geometry_msgs/msg/Vector3"]
    kw = (lambda i: {"seq": i}) if ros1 else (lambda i: {})
    for i, s in enumerate(imu):
        t = float(s["t"])
        hdr = T["std_msgs/msg/Header"](stamp=_stamp(store, t), frame_id="imu", **kw(i))
        yield topic, t, T[IMU_MSG](header=hdr, orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                                   orientation_covariance=cov, angular_velocity=V(x=s["gx"], y=s["gy"], z=s["gz"]),
                                   angular_velocity_covariance=cov,
                                   linear_acceleration=V(x=s["ax"], y=s["ay"], z=s["az"]),
                                   linear_acceleration_covariance=cov)


def _bag(tmp_path, kind, ev, imu, rover):
    T_ros1 = kind == "ros1"
    store = typestore(ros1=T_ros1)
    T = store.types
    kw = {"seq": 0} if T_ros1 else {}
    evs = [T["dvs_msgs/msg/Event"](x=int(e["x"]), y=int(e["y"]), ts=_stamp(store, float(e["t"])), polarity=bool(e["p"]))
           for e in ev]
    hdr = T["std_msgs/msg/Header"](stamp=_stamp(store, float(ev["t"][-1])), frame_id="dvs", **kw)
    msgs = [(EV_TOPIC, float(ev["t"][-1]), T[EVENT_ARRAY](header=hdr, height=0, width=0, events=evs))]
    msgs += list(_imu_msgs(store, UAV_TOPIC, imu, T_ros1)) + list(_imu_msgs(store, ROVER_TOPIC, rover, T_ros1))
    msgs.sort(key=lambda m: m[1])
    if T_ros1:
        from rosbags.rosbag1 import Writer

        path, ser = tmp_path / "rec.bag", store.serialize_ros1
        w = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        path, ser = tmp_path / "bag", store.serialize_cdr
        w = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    with w:
        conns = {EV_TOPIC: w.add_connection(EV_TOPIC, EVENT_ARRAY, typestore=store),
                 UAV_TOPIC: w.add_connection(UAV_TOPIC, IMU_MSG, typestore=store),
                 ROVER_TOPIC: w.add_connection(ROVER_TOPIC, IMU_MSG, typestore=store)}
        for topic, t, msg in msgs:
            w.write(conns[topic], int(round(t * 1e9)), ser(msg, conns[topic].msgtype))
    return path


@pytest.mark.parametrize("kind", ["ros1", "ros2-mcap"])
def test_bag_rover_imu_topic(tmp_path, rig, paper_rig, streams, kind):
    ev, imu, rover = streams
    rig.save(tmp_path / "rig.toml")
    paper_rig.save(tmp_path / "static.toml")
    bag = _bag(tmp_path, kind, ev, imu, rover)
    rec = open_any(bag, tmp_path / "rig.toml", rover_imu_topic=ROVER_TOPIC)
    assert (rec.imu_topic, rec.rover_imu_topic) == (UAV_TOPIC, ROVER_TOPIC)  # the UAV's: the other Imu topic
    _assert_same(rec.rover_imu(), rover, atol=1e-9)
    np.testing.assert_array_equal(rec.imu()["gz"], imu["gz"])
    # not given: no rover IMU (never found by type)
    assert open_any(bag, tmp_path / "rig.toml").rover_imu() is None
    with pytest.raises(RecordingError, match="given for both the UAV's IMU and the rover's"):
        open_any(bag, tmp_path / "rig.toml", imu_topic=ROVER_TOPIC, rover_imu_topic=ROVER_TOPIC)
    with pytest.raises(RecordingError, match="no topic '/rover/imu'; topics are"):
        open_any(bag, tmp_path / "rig.toml", rover_imu_topic="/rover/imu")
    with pytest.raises(RecordingError, match="topic '/dvs/events' is dvs_msgs/msg/EventArray; expected "
                                             "sensor_msgs/msg/Imu for the rover IMU"):
        open_any(bag, tmp_path / "rig.toml", rover_imu_topic=EV_TOPIC)
    with pytest.raises(RecordingError, match=r"a rover IMU topic but the rig .*static\.toml\) has no \[rover_imu\]"):
        open_any(bag, tmp_path / "static.toml", rover_imu_topic=ROVER_TOPIC)
    # nvbm convert carries it into rover_imu.txt
    from nvbm.convert import convert

    out = convert(bag, tmp_path / "ecd", rig=tmp_path / "rig.toml", rover_imu_topic=ROVER_TOPIC)
    _assert_same(open_recording(out).rover_imu(), rover, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# AEDAT4: cannot hold it


def test_aedat4_cannot_hold_a_rover_imu(tmp_path, rig, streams):
    from formats_samples import SimRec, write_aedat4

    ev, imu, _ = streams
    rig.save(tmp_path / "rig.toml")
    path = write_aedat4(tmp_path / "rec.aedat4", SimRec(tmp_path, rig, ev, imu, None, None, None, None, None))
    assert open_any(path).rover_imu() is None
    with pytest.raises(RecordingError, match=r"rec\.aedat4: an AEDAT4 file holds one camera's streams and cannot "
                                             r"hold the rover's IMU \(--rover-imu-topic '/r'\)"):
        open_any(path, rover_imu_topic="/r")


def test_run_checks_read_the_rover_imu(tmp_path, rig, streams):
    from nvbm.messages.validate import check_for_run

    ev, imu, rover = streams
    folder = write_recording(tmp_path / "rec", rig, ev, imu, None, rover_imu=rover)
    check_for_run(open_recording(folder), ("tdkf",))  # a good one passes
    path = folder / "rover_imu.txt"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:5] + [lines[4]] + lines[5:]) + "\n")  # a repeated time
    with pytest.raises(RecordingError, match=rf"{path}:6: .*strictly increasing"):
        check_for_run(open_recording(folder), ("tdkf",))
    late = rover.copy()
    late["t"] += 100.0
    folder2 = write_recording(tmp_path / "rec2", rig, ev, imu, None, rover_imu=late)
    with pytest.raises(RecordingError, match="rover_imu.txt: the rover IMU samples .* do not overlap"):
        check_for_run(open_recording(folder2), ())
