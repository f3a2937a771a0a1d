"""HDF5 reader: files written with plain h5py (DSEC-like layout) from a simulated recording."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from formats_samples import assert_same_nvbm, front_end_nvbm, sim_rec, write_h5  # noqa: F401
from nvbm.messages.errors import RecordingError
from nvbm.messages.formats import open_any
from nvbm.messages.formats.hdf5 import write_hdf5


def test_h5_roundtrip_events_imu_and_nvbm(tmp_path, sim_rec):
    path = write_h5(tmp_path / "rec.h5", sim_rec)
    rec = open_any(path, sim_rec.folder / "rig.toml")
    got = np.concatenate(list(rec.events(batch_events=30_000)))
    ref = sim_rec.events
    assert got.shape == ref.shape
    np.testing.assert_allclose(got["t"], ref["t"], rtol=0, atol=0.5e-6 + 1e-12)  # rounded to whole µs
    for k in ("x", "y", "p"):
        np.testing.assert_array_equal(got[k], ref[k])
    imu = rec.imu()
    np.testing.assert_allclose(imu["t"], sim_rec.imu["t"], rtol=0, atol=1e-6)
    for k in ("ax", "ay", "az", "gx", "gy", "gz"):
        np.testing.assert_array_equal(imu[k], sim_rec.imu[k])
    assert rec.groundtruth() is None
    assert rec.duration_s() == pytest.approx((ref["t"][0], ref["t"][-1]), abs=1e-6)
    assert_same_nvbm(front_end_nvbm(rec, tmp_path / "out"), sim_rec.nvbm_us)


def test_t_offset_is_added(tmp_path, sim_rec):
    off = 1_700_000_000_000_000  # µs: UNIX time, as DSEC stores it
    rec = open_any(write_h5(tmp_path / "rec.h5", sim_rec, t_offset_us=off), sim_rec.folder / "rig.toml")
    first = next(rec.events(batch_events=1000))
    np.testing.assert_allclose(first["t"] - off * 1e-6, sim_rec.events["t"][:1000], rtol=0, atol=1e-6)
    assert rec.imu()["t"][0] == pytest.approx(off * 1e-6 + sim_rec.imu["t"][0], abs=1e-6)


def test_writer_roundtrip_with_groundtruth(tmp_path, sim_rec):
    path = write_hdf5(tmp_path / "w.h5", iter(np.array_split(sim_rec.events, 7)), sim_rec.imu, sim_rec.groundtruth)
    rec = open_any(path, sim_rec.rig)
    got = np.concatenate(list(rec.events()))
    np.testing.assert_array_equal(got["t"], sim_rec.events_us["t"])
    gt = rec.groundtruth()
    np.testing.assert_allclose(gt["t"], sim_rec.groundtruth["t"], atol=1e-6)
    np.testing.assert_allclose(gt["qw"], sim_rec.groundtruth["qw"], atol=1e-12)


def test_truncated_h5_is_one_clear_error(tmp_path, sim_rec):
    path = write_h5(tmp_path / "rec.h5", sim_rec)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordingError, match=r"rec\.h5: not a readable HDF5 file \(the file is truncated\)"):
        open_any(path, sim_rec.rig)


def test_unequal_lengths_read_the_complete_part_with_a_warning(tmp_path, sim_rec):
    path = write_h5(tmp_path / "rec.h5", sim_rec)
    with h5py.File(path, "a") as f:  # as if the writer died between appending x and t
        t = f["events/t"][:1000]
        del f["events/t"]
        f["events/t"] = t
    with pytest.warns(UserWarning, match=r"differ in length \(x=163945.* t=1000\); reading the first 1000"):
        rec = open_any(path, sim_rec.rig)
    with pytest.warns(UserWarning, match="differ in length"):
        got = np.concatenate(list(rec.events()))
    assert got.shape == (1000,)


def test_bad_layouts(tmp_path, sim_rec):
    path = tmp_path / "bad.h5"
    with h5py.File(path, "w") as f:
        for k in ("x", "y", "p"):
            f[f"events/{k}"] = np.zeros(3, np.uint16)
    with pytest.raises(RecordingError, match=r"bad\.h5 \[events/t\]: missing; expected a 1-D dataset of integer microseconds"):
        open_any(path, sim_rec.rig)
    with h5py.File(path, "a") as f:
        f["events/t"] = np.zeros(3, np.float64)
    with pytest.raises(RecordingError, match=r"\[events/t\]: float64 .*expected a 1-D dataset of integer microseconds"):
        open_any(path, sim_rec.rig)
    with h5py.File(path, "w") as f:
        f["events/x"] = np.array([0, 400], np.uint16)  # outside the 320x240 sensor
        f["events/y"] = f["events/p"] = np.zeros(2, np.uint8)
        f["events/t"] = np.array([0, 1], np.int64)
    rec = open_any(path, sim_rec.rig)
    with pytest.raises(RecordingError, match=r"bad\.h5 \[event 1\]: x = 400 is outside the 320x240 sensor"):
        list(rec.events())
    with pytest.raises(RecordingError, match="no 'events' group"):
        with h5py.File(path, "w") as f:
            f["other"] = 1
        open_any(path, sim_rec.rig)
