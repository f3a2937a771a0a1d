"""AEDAT4 reader: files written by dv-processing's MonoCameraWriter from a simulated recording."""

from __future__ import annotations

import numpy as np
import pytest

from formats_samples import assert_same_nvbm, front_end_nvbm, sim_rec, write_aedat4  # noqa: F401
from nvbm.messages.errors import RecordingError
from nvbm.messages.formats import open_any


def test_aedat4_roundtrip_events_imu_and_nvbm(tmp_path, sim_rec):
    path = write_aedat4(tmp_path / "rec.aedat4", sim_rec)
    rec = open_any(path, sim_rec.folder / "rig.toml")
    got = np.concatenate(list(rec.events(batch_events=25_000)))
    ref = sim_rec.events_us
    assert got.shape == ref.shape
    np.testing.assert_array_equal(got["t"], ref["t"])  # whole µs, read as exact decimals
    np.testing.assert_allclose(got["t"], sim_rec.events["t"], rtol=0, atol=0.5e-6 + 1e-12)
    for k in ("x", "y", "p"):
        np.testing.assert_array_equal(got[k], ref[k])
    imu = rec.imu()
    np.testing.assert_allclose(imu["t"], sim_rec.imu["t"], rtol=0, atol=1e-6)
    for k in ("ax", "ay", "az"):  # DV stores float32 g: relative error <= 2^-24
        np.testing.assert_allclose(imu[k], sim_rec.imu[k], rtol=1e-6, atol=1e-6)
    for k in ("gx", "gy", "gz"):  # float32 deg/s
        np.testing.assert_allclose(imu[k], sim_rec.imu[k], rtol=1e-6, atol=1e-7)
    assert rec.duration_s() == (ref["t"][0], ref["t"][-1])
    assert_same_nvbm(front_end_nvbm(rec, tmp_path / "out"), sim_rec.nvbm_us)


def test_truncated_aedat4_keeps_complete_packets_with_a_warning(tmp_path, sim_rec):
    path = write_aedat4(tmp_path / "rec.aedat4", sim_rec)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.6)])
    rec = open_any(path, sim_rec.rig)
    with pytest.warns(UserWarning, match=r"rec\.aedat4: unreadable after packet \d+ .*is the file truncated\?"):
        got = np.concatenate(list(rec.events()))
    n = got.shape[0]
    assert 0.3 * sim_rec.events.shape[0] < n < sim_rec.events.shape[0]
    np.testing.assert_array_equal(got, sim_rec.events_us[:n])  # a prefix of the original


def test_sensor_size_must_match_the_rig(tmp_path, sim_rec):
    path = write_aedat4(tmp_path / "rec.aedat4", sim_rec, imu=False)
    from dataclasses import replace

    rig = sim_rec.rig.with_camera(replace(sim_rec.rig.camera, width=640, height=480, cx=320.0, cy=240.0))
    with pytest.raises(RecordingError, match="event stream 0 is 320x240 but the rig's camera is 640x480"):
        open_any(path, rig)
    rec = open_any(path, sim_rec.rig)
    assert rec.imu().shape == (0,)
    with pytest.raises(RecordingError, match=r"no event stream '5'"):
        open_any(path, sim_rec.rig, events_topic="5")
