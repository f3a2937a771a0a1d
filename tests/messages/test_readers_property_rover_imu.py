"""Property: the rover IMU's readers, given anything, return valid samples or raise one NvbmError.

``rover_imu.txt`` (alone and in a recording folder), the rig's ``[rover_imu]`` table and an HDF5
``rover_imu/`` group are fed arbitrary bytes and the mutations of tests/messages/test_readers_property.py
(lines swapped, dropped, duplicated; NaN, inf, huge or malformed numbers; columns added or removed;
a byte-order mark; truncation; odd bytes). Examples: the "ci" profile of tests/conftest.py.
"""

from __future__ import annotations

import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from nvbm.messages.events import ROVER_IMU_DTYPE
from nvbm.messages.formats.ecd import read_rover_imu
from nvbm.messages.recording import open_recording
from nvbm.messages.rig import Rig, RoverImu, load_rig
from tests.messages.test_readers_property import (
    RIG,
    _with_file,
    assert_valid_table,
    imu_text,
    mutate_rig,
    outcome,
    rig_mutations,
    text_input,
)

pytestmark = pytest.mark.property

ROVER = RoverImu(R_LR=np.eye(3), t_LR=[0.2, 0.0, 0.3], rate_hz=100.0, gyro_noise_density=2e-4,
                 accel_noise_density=1e-3, gyro_random_walk=2e-5, accel_random_walk=2e-4, time_offset_s=0.002)
RIG_ROVER = replace(RIG, rover_imu=ROVER)
RIG_ROVER_TEXT = RIG_ROVER.to_toml().encode()
#: The lines of the ``[rover_imu]`` table: mutations aimed there as well as anywhere.
_TABLE_FIRST = RIG_ROVER_TEXT.split(b"\n").index(b"[rover_imu]")


@given(data=text_input(imu_text()))
def test_rover_imu_txt_gives_samples_or_one_error(data):
    imu = _with_file("rover_imu.txt", data, lambda p: outcome(lambda: read_rover_imu(p)))
    if imu is not None:
        assert_valid_table(imu, ROVER_IMU_DTYPE, quat=False)


@given(rover=text_input(imu_text()))
def test_recording_with_a_rover_imu_gives_samples_or_one_error(rover):
    with tempfile.TemporaryDirectory() as d:
        folder = Path(d)
        (folder / "events.txt").write_bytes(b"0.0 1 2 1\n0.001 3 4 0\n")
        (folder / "rover_imu.txt").write_bytes(rover)
        got = outcome(lambda: open_recording(folder, RIG_ROVER).rover_imu())
    if got is not None:
        assert_valid_table(got, ROVER_IMU_DTYPE, quat=False)


def _near_table(ops):
    """Point the mutations' line indices into the [rover_imu] table (9 lines) half of the time."""
    return [(name, _TABLE_FIRST + a % 9 if b % 2 else a, b, tok) for name, a, b, tok in ops]


@given(data=st.one_of(rig_mutations.map(lambda ops: mutate_rig(RIG_ROVER_TEXT, _near_table(ops))),
                      st.binary(max_size=300).map(lambda b: RIG.to_toml().encode() + b"\n[rover_imu]\n" + b)))
def test_rig_rover_imu_table_gives_a_rig_or_one_error(data):
    rig = _with_file("rig.toml", data, lambda p: outcome(lambda: load_rig(p)))
    if rig is not None:
        assert isinstance(rig, Rig)
        r = rig.rover_imu
        if r is not None:
            np.testing.assert_allclose(r.R_LR @ r.R_LR.T, np.eye(3), atol=1e-6)
            assert np.linalg.det(r.R_LR) > 0 and np.all(np.isfinite(r.t_LR)) and abs(r.time_offset_s) <= 1.0
            assert min(r.rate_hz, r.gyro_noise_density, r.accel_noise_density, r.gyro_random_walk,
                       r.accel_random_walk) > 0
            back = _with_file("rig.toml", rig.to_toml().encode(), load_rig)
            assert back.rover_imu == r


@st.composite
def _columns(draw):
    """Equal-length columns (datasets of different lengths are read to the shortest with a warning,
    as for ``imu/``: documented in messages/formats/hdf5.py)."""
    n = draw(st.integers(0, 12))
    t = draw(st.lists(st.integers(-2**40, 2**40), min_size=n, max_size=n))
    vals = draw(st.lists(st.sampled_from([0.0, 1.5, -9.81, np.nan, np.inf, 1e308]), min_size=n, max_size=n))
    return t, vals


@given(cols=_columns(), drop=st.sampled_from([None, "t", "gz"]), float_t=st.booleans())
def test_hdf5_rover_imu_group_gives_samples_or_one_error(cols, drop, float_t):
    import h5py

    from nvbm.messages.formats.hdf5 import open_hdf5

    t, vals = cols
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "rec.h5"
        with h5py.File(path, "w") as f:
            g = f.create_group("events")
            for k, v in (("x", [1, 2]), ("y", [3, 4]), ("p", [0, 1]), ("t", [0, 1000])):
                g.create_dataset(k, data=np.array(v, np.int64))
            r = f.create_group("rover_imu")
            for k in ROVER_IMU_DTYPE.names:
                if k == drop:
                    continue
                if k == "t":
                    r.create_dataset("t", data=np.array(t, np.float64 if float_t else np.int64))
                else:
                    r.create_dataset(k, data=np.array(vals, np.float64))
        got = outcome(lambda: open_hdf5(path, RIG_ROVER).rover_imu())
    if got is not None:
        assert_valid_table(got, ROVER_IMU_DTYPE, quat=False)
