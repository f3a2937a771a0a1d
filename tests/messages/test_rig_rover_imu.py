"""The rig's ``[rover_imu]`` table: parsed, validated with file:line [key], written back identically."""

from __future__ import annotations

import numpy as np
import pytest

from nvbm.messages.errors import RigError
from nvbm.messages.rig import RoverImu, load_rig
from tests.messages.test_rig import DESIGN_RIG, write

ROVER_TABLE = """
[rover_imu]
R_LR = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
t_LR = [0.1, -0.05, 0.2]
time_offset_s = 0.004
rate_hz = 200.0
gyro_noise_density = 2.0e-4
accel_noise_density = 1.0e-3
gyro_random_walk = 2.0e-5
accel_random_walk = 2.0e-4
"""
#: DESIGN_RIG has 45 lines with the trailing newline: the table starts at line 47.
RIG_WITH_ROVER = DESIGN_RIG + ROVER_TABLE



def test_absent_table_is_a_static_rover_and_the_text_unchanged(tmp_path, paper_rig):
    rig = load_rig(write(tmp_path, DESIGN_RIG))
    assert rig.rover_imu is None
    assert "rover_imu" not in paper_rig.to_toml()


def test_table_loads(tmp_path):
    rig = load_rig(write(tmp_path, RIG_WITH_ROVER))
    r = rig.rover_imu
    assert isinstance(r, RoverImu)
    np.testing.assert_array_equal(r.R_LR, np.eye(3))
    np.testing.assert_array_equal(r.t_LR, [0.1, -0.05, 0.2])
    assert (r.time_offset_s, r.rate_hz, r.gyro_noise_density, r.accel_random_walk) == (0.004, 200.0, 2e-4, 2e-4)
    np.testing.assert_array_equal(r.T_LR[:3, 3], r.t_LR)


def test_time_offset_defaults_to_zero(tmp_path):
    rig = load_rig(write(tmp_path, RIG_WITH_ROVER.replace("time_offset_s = 0.004\n", "")))
    assert rig.rover_imu.time_offset_s == 0.0


def test_round_trip_through_toml(tmp_path, paper_rig):
    from dataclasses import replace

    c, s = np.cos(0.3), np.sin(0.3)
    rov = RoverImu(R_LR=[[c, -s, 0], [s, c, 0], [0, 0, 1]], t_LR=[0.3, 0.0, 0.25], rate_hz=100.0,
                   gyro_noise_density=3e-4, accel_noise_density=2e-3, gyro_random_walk=4e-5,
                   accel_random_walk=5e-4, time_offset_s=-0.0125)
    rig = replace(paper_rig, rover_imu=rov)
    rig.save(tmp_path / "rig.toml")
    back = load_rig(tmp_path / "rig.toml")
    assert back.rover_imu == rov
    assert back.to_toml() == rig.to_toml()
    # a rig without the table writes today's text: adding and removing it is the identity
    assert replace(back, rover_imu=None).to_toml() == paper_rig.to_toml()


_LINE = RIG_WITH_ROVER.split("\n").index("[rover_imu]") + 1


@pytest.mark.parametrize(
    "old, new, key, dline, message",
    [
        ("rate_hz = 200.0\ngyro_noise_density = 2.0e-4", "rate_hz = 0.0\ngyro_noise_density = 2.0e-4",
         "rover_imu.rate_hz", 4, "> 0"),
        ("R_LR = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]", "R_LR = [[1, 0, 0], [0, 1, 0], [0, 0, 2]]",
         "rover_imu.R_LR", 1, "orthonormal"),
        ("R_LR = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]", "R_LR = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]",
         "rover_imu.R_LR", 1, "det"),
        ("t_LR = [0.1, -0.05, 0.2]", "t_LR = [0.1, -0.05]", "rover_imu.t_LR", 2, "shape"),
        ("t_LR = [0.1, -0.05, 0.2]", "t_LR = [100.0, 0.0, 2000.0]", "rover_imu.t_LR", 2, "metres"),
        ("time_offset_s = 0.004", "time_offset_s = 4.0", "rover_imu.time_offset_s", 3, "seconds"),
        ("time_offset_s = 0.004", "time_offset_s = nan", "rover_imu.time_offset_s", 3, "finite"),
        ("accel_random_walk = 2.0e-4", "accel_random_walk = -2.0e-4", "rover_imu.accel_random_walk", 8, "> 0"),
        ("accel_random_walk = 2.0e-4", "acel_random_walk = 2.0e-4", "rover_imu.acel_random_walk", 8, "unknown key"),
        ("gyro_noise_density = 2.0e-4\n", "", "rover_imu.gyro_noise_density", 0, "missing required key"),
    ],
)
def test_errors_name_file_line_and_key(tmp_path, old, new, key, dline, message):
    text = DESIGN_RIG + ROVER_TABLE.replace(old, new, 1)
    assert text != RIG_WITH_ROVER
    p = write(tmp_path, text)
    with pytest.raises(RigError) as exc:
        load_rig(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}:{_LINE + dline} [{key}]: "), msg
    assert message in msg
