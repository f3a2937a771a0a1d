"""Sample recordings for the format readers' tests, written by each format's own library.

A small simulated recording (``sim.generate.run_sim("tiny", ..., duration_s=0.5)``, an ECD folder)
is written as AEDAT4 with dv-processing's ``MonoCameraWriter``, as ROS 1 / ROS 2 bags with the
``rosbags`` writers (``serialize_ros1`` / ``serialize_cdr``), and as HDF5 with plain ``h5py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from nvbm.messages.formats.aedat4 import DV_G_MS2
from nvbm.messages.formats.rosbag import EVENT_ARRAY, IMU_MSG, typestore
from nvbm.messages.outputs import read_nvbm_csv
from nvbm.messages.recording import open_recording, write_recording
from nvbm.messages.rig import Rig

EVENTS_TOPIC = "/dvs/events"
IMU_TOPIC = "/dvs/imu"
#: Events per EventArray message (a driver publishes a few ms of events at a time).
MSG_SECONDS = 0.005


@dataclass
class SimRec:
    folder: Path
    rig: Rig
    events: np.ndarray
    imu: np.ndarray
    groundtruth: np.ndarray
    nvbm: np.ndarray  # the front end's NVBMs on the ECD folder
    folder_us: Path  # the same recording with event times rounded to whole microseconds
    events_us: np.ndarray
    nvbm_us: np.ndarray  # the front end's NVBMs on folder_us (the reference for µs formats)


def front_end_nvbm(rec, out: Path) -> np.ndarray:
    from nvbm.runner import run_offline

    run_offline(rec, out, estimators=())
    return read_nvbm_csv(out / "nvbm.csv")


@pytest.fixture(scope="session")
def sim_rec(tmp_path_factory) -> SimRec:
    from nvbm.sim.generate import run_sim

    root = tmp_path_factory.mktemp("formats")
    folder = run_sim("tiny", root / "rec", seed=1, duration_s=0.5, progress=False)
    rec = open_recording(folder)
    events = np.concatenate(list(rec.events()))
    # AEDAT4 and HDF5 store integer microseconds; their reference is the µs-rounded original.
    events_us = events.copy()
    events_us["t"] = np.rint(events["t"] * 1e6) / 1e6
    folder_us = write_recording(root / "rec_us", rec.rig, events_us, rec.imu(), rec.groundtruth())
    return SimRec(folder, rec.rig, events, rec.imu(), rec.groundtruth(), front_end_nvbm(rec, root / "out_ecd"),
                  folder_us, events_us, front_end_nvbm(open_recording(folder_us), root / "out_ecd_us"))


def _chunks(events: np.ndarray):
    """Split events into consecutive MSG_SECONDS pieces (as a driver's messages)."""
    k = np.floor(events["t"] / MSG_SECONDS).astype(np.int64)
    cuts = np.flatnonzero(np.diff(k)) + 1
    return np.split(events, cuts)


# ---------------------------------------------------------------------------------------------
# AEDAT4: dv-processing's writer


def write_aedat4(path: Path, sim: SimRec, *, imu: bool = True) -> Path:
    import dv_processing as dv

    cam = sim.rig.camera
    cfg = dv.io.MonoCameraWriter.DVSConfig("DVXplorer_nvbm", (cam.width, cam.height))
    writer = dv.io.MonoCameraWriter(str(path), cfg)
    for chunk in _chunks(sim.events):
        store = dv.EventStore()
        t_us = np.rint(chunk["t"] * 1e6).astype(np.int64)
        for t, x, y, p in zip(t_us.tolist(), chunk["x"].tolist(), chunk["y"].tolist(), chunk["p"].tolist()):
            store.push_back(t, x, y, bool(p))
        writer.writeEvents(store)
    if imu:
        for s in sim.imu:
            writer.writeImu(dv.IMU(int(round(s["t"] * 1e6)), 25.0,
                                   s["ax"] / DV_G_MS2, s["ay"] / DV_G_MS2, s["az"] / DV_G_MS2,
                                   math.degrees(s["gx"]), math.degrees(s["gy"]), math.degrees(s["gz"]),
                                   0.0, 0.0, 0.0))
    del writer  # dv-processing finalises the file (index, header) when the writer is destroyed
    return path


# ---------------------------------------------------------------------------------------------
# ROS bags: the rosbags writers


def _stamp(store, t: float):
    sec = int(math.floor(t))
    return store.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9)))


def _messages(store, sim: SimRec, ros1: bool):
    """(topic, t_ns, msg) in time order: EventArray per MSG_SECONDS, one Imu per sample."""
    T = store.types
    Event, EventArray, Header = T["dvs_msgs/msg/Event"], T[EVENT_ARRAY], T["std_msgs/msg/Header"]
    Imu, Vec3, Quat = T[IMU_MSG], T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    hdr = (lambda t, i: Header(seq=i, stamp=_stamp(store, t), frame_id="dvs")) if ros1 else \
          (lambda t, i: Header(stamp=_stamp(store, t), frame_id="dvs"))
    out = []
    cam = sim.rig.camera
    for i, chunk in enumerate(_chunks(sim.events)):
        evs = [Event(x=x, y=y, ts=_stamp(store, t), polarity=bool(p))
               for t, x, y, p in zip(chunk["t"].tolist(), chunk["x"].tolist(), chunk["y"].tolist(), chunk["p"].tolist())]
        t_last = float(chunk["t"][-1])
        out.append((EVENTS_TOPIC, t_last, EventArray(header=hdr(t_last, i), height=cam.height, width=cam.width,
                                                     events=evs)))
    cov = np.zeros(9)
    for i, s in enumerate(sim.imu):
        t = float(s["t"])
        out.append((IMU_TOPIC, t, Imu(header=hdr(t, i), orientation=Quat(x=0.0, y=0.0, z=0.0, w=1.0),
                                      orientation_covariance=cov,
                                      angular_velocity=Vec3(x=float(s["gx"]), y=float(s["gy"]), z=float(s["gz"])),
                                      angular_velocity_covariance=cov,
                                      linear_acceleration=Vec3(x=float(s["ax"]), y=float(s["ay"]), z=float(s["az"])),
                                      linear_acceleration_covariance=cov)))
    out.sort(key=lambda m: m[1])
    return out


def write_rosbag1(path: Path, sim: SimRec, *, imu: bool = True, chunk_bytes: int | None = None,
                  compression: str = "none") -> Path:
    """``chunk_bytes``: the writer's chunk threshold (rosbags: 1 MiB); ``compression``: none, bz2 or lz4."""
    from rosbags.rosbag1 import Writer

    store = typestore(ros1=True)
    w = Writer(path)
    if chunk_bytes is not None:
        w.chunk_threshold = chunk_bytes
    if compression != "none":
        w.set_compression(Writer.CompressionFormat[compression.upper()])
    with w:
        conns = {EVENTS_TOPIC: w.add_connection(EVENTS_TOPIC, EVENT_ARRAY, typestore=store)}
        if imu:
            conns[IMU_TOPIC] = w.add_connection(IMU_TOPIC, IMU_MSG, typestore=store)
        for topic, t, msg in _messages(store, sim, ros1=True):
            if topic in conns:
                w.write(conns[topic], int(round(t * 1e9)), store.serialize_ros1(msg, conns[topic].msgtype))
    return path


def write_rosbag2(path: Path, sim: SimRec, *, storage: str = "sqlite3", imu: bool = True) -> Path:
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = typestore(ros1=False)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {EVENTS_TOPIC: w.add_connection(EVENTS_TOPIC, EVENT_ARRAY, typestore=store)}
        if imu:
            conns[IMU_TOPIC] = w.add_connection(IMU_TOPIC, IMU_MSG, typestore=store)
        for topic, t, msg in _messages(store, sim, ros1=False):
            if topic in conns:
                w.write(conns[topic], int(round(t * 1e9)), store.serialize_cdr(msg, conns[topic].msgtype))
    return path


# ---------------------------------------------------------------------------------------------
# HDF5: plain h5py, DSEC-like (uint32 µs relative to a t_offset)


def write_h5(path: Path, sim: SimRec, *, t_offset_us: int = 0, imu: bool = True) -> Path:
    import h5py

    ev = sim.events
    t_us = np.rint(ev["t"] * 1e6).astype(np.int64)
    with h5py.File(path, "w") as f:
        g = f.create_group("events")
        g.create_dataset("x", data=ev["x"], chunks=True)
        g.create_dataset("y", data=ev["y"], chunks=True)
        g.create_dataset("p", data=ev["p"], chunks=True)
        g.create_dataset("t", data=(t_us - 0).astype(np.uint32), chunks=True)
        f.create_dataset("t_offset", data=np.int64(t_offset_us))
        if imu:
            gi = f.create_group("imu")
            gi.create_dataset("t", data=np.rint(sim.imu["t"] * 1e6).astype(np.int64))
            for k in ("ax", "ay", "az", "gx", "gy", "gz"):
                gi.create_dataset(k, data=sim.imu[k])
    return path


def assert_same_nvbm(got: np.ndarray, ref: np.ndarray, tol_px: float = 0.01) -> None:
    """Same rows (t, landmark id, n_transitions), pixels within ``tol_px``, frequency within 0.5 Hz."""
    assert got.shape == ref.shape, (got.shape, ref.shape)
    assert got.shape[0] > 20
    np.testing.assert_allclose(got["t"], ref["t"], atol=1e-6)
    np.testing.assert_array_equal(got["landmark_id"], ref["landmark_id"])
    np.testing.assert_allclose(got["u_px"], ref["u_px"], atol=tol_px)
    np.testing.assert_allclose(got["v_px"], ref["v_px"], atol=tol_px)
    np.testing.assert_allclose(got["freq_hz"], ref["freq_hz"], atol=0.5)
