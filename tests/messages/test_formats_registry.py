"""The format registry (detect / open_any: mislabelled files, rigs) and ``nvbm.convert``."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from formats_samples import assert_same_nvbm, front_end_nvbm, sim_rec, write_aedat4, write_h5, write_rosbag1, write_rosbag2  # noqa: F401,E501
from nvbm.messages.errors import RecordingError
from nvbm.messages.formats import FORMATS, RecordingSource, detect, open_any
from nvbm.messages.outdir import OutputError
from nvbm.messages.recording import Recording, open_recording
from nvbm.convert import convert


def test_detect_every_kind(tmp_path, sim_rec):
    assert detect(sim_rec.folder) == "ecd"
    assert detect(sim_rec.folder / "events.txt") == "ecd"
    assert detect(write_h5(tmp_path / "a.hdf5", sim_rec)) == "hdf5"
    assert detect(write_aedat4(tmp_path / "a.aedat4", sim_rec, imu=False)) == "aedat4"
    assert detect(write_rosbag1(tmp_path / "a.bag", sim_rec, imu=False)) == "rosbag1"
    bag2 = write_rosbag2(tmp_path / "b", sim_rec, storage="mcap", imu=False)
    assert detect(bag2) == "rosbag2"
    assert detect(next(bag2.glob("*.mcap"))) == "rosbag2"
    assert set(FORMATS) == {"ecd", "hdf5", "aedat4", "rosbag1", "rosbag2"}


def test_ecd_through_the_registry_is_the_recording(sim_rec):
    rec = open_any(sim_rec.folder)
    assert isinstance(rec, Recording) and isinstance(rec, RecordingSource)
    with pytest.raises(RecordingError, match="an ECD recording has no topics"):
        open_any(sim_rec.folder, events_topic="/dvs/events")


def test_mislabelled_files_say_what_they_are(tmp_path, sim_rec):
    h5 = write_h5(tmp_path / "a.h5", sim_rec, imu=False)
    fake_bag = tmp_path / "really_h5.bag"
    shutil.copy(h5, fake_bag)
    with pytest.raises(RecordingError, match=r"really_h5\.bag: not a ROS 1 bag \(it looks like an HDF5 file\); "
                                             r"expected a file starting with b'#ROSBAG V2.0'"):
        open_any(fake_bag, sim_rec.rig)
    fake_aedat = tmp_path / "text.aedat4"
    shutil.copy(sim_rec.folder / "imu.txt", fake_aedat)
    with pytest.raises(RecordingError, match=r"text\.aedat4: not an AEDAT4 file \(its first bytes match no known format\)"):
        open_any(fake_aedat, sim_rec.rig)
    bag = write_rosbag1(tmp_path / "a.bag", sim_rec, imu=False)
    fake_h5 = tmp_path / "bag.h5"
    shutil.copy(bag, fake_h5)
    with pytest.raises(RecordingError, match=r"bag\.h5: not an HDF5 file \(it looks like a ROS 1 bag\)"):
        open_any(fake_h5, sim_rec.rig)
    odd = tmp_path / "rec.dat"
    shutil.copy(bag, odd)
    with pytest.raises(RecordingError, match=r"unknown recording format '\.dat' \(its content looks like a ROS 1 bag: rename it\)"):
        open_any(odd, sim_rec.rig)
    empty = tmp_path / "empty.aedat4"
    empty.write_bytes(b"")
    with pytest.raises(RecordingError, match="is it empty or truncated"):
        open_any(empty, sim_rec.rig)


def test_rig_beside_the_file_or_given(tmp_path, sim_rec):
    path = write_h5(tmp_path / "a.h5", sim_rec, imu=False)
    with pytest.raises(RecordingError, match=r"a\.h5: no rig for this HDF5 file; expected --rig RIG\.toml, or a rig\.toml beside it"):
        open_any(path)
    shutil.copy(sim_rec.folder / "rig.toml", tmp_path / "rig.toml")
    assert open_any(path).rig.to_toml() == sim_rec.rig.to_toml()
    with pytest.raises(RecordingError, match="no such recording"):
        open_any(tmp_path / "missing.bag")


@pytest.mark.parametrize("fmt", ["ecd", "npz", "h5"])
def test_convert_bag_to_each_output(fmt, tmp_path, sim_rec):
    bag = write_rosbag1(tmp_path / "in.bag", sim_rec)
    seen = []
    out = convert(bag, tmp_path / ("out.h5" if fmt == "h5" else "out"), fmt=fmt, rig=sim_rec.folder / "rig.toml",
                  progress=lambda done, total: seen.append(done / total))
    assert seen and seen[-1] == pytest.approx(1.0)
    rec = open_any(out)  # the rig was written with it
    got = np.concatenate(list(rec.events()))
    ref = sim_rec.events_us if fmt == "h5" else sim_rec.events
    np.testing.assert_allclose(got["t"], ref["t"], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(got["x"], ref["x"])
    np.testing.assert_allclose(rec.imu()["ax"], sim_rec.imu["ax"], rtol=0, atol=0)
    assert_same_nvbm(front_end_nvbm(rec, tmp_path / "run"), sim_rec.nvbm_us if fmt == "h5" else sim_rec.nvbm)
    with pytest.raises(OutputError, match="already exists|not empty"):
        convert(bag, out, fmt=fmt, rig=sim_rec.folder / "rig.toml")


def test_convert_ecd_to_h5_keeps_groundtruth(tmp_path, sim_rec):
    out = convert(sim_rec.folder, tmp_path / "x" / "rec.h5", fmt="h5")
    rec = open_any(out)
    gt = rec.groundtruth()
    np.testing.assert_allclose(gt["px"], sim_rec.groundtruth["px"], rtol=0, atol=0)
    back = convert(out, tmp_path / "back", fmt="ecd")
    np.testing.assert_allclose(open_recording(back).groundtruth()["t"], sim_rec.groundtruth["t"], atol=1e-9)
    with pytest.raises(ValueError, match="fmt must be one of"):
        convert(sim_rec.folder, tmp_path / "y", fmt="csv")
