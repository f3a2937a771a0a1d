"""Rig loading and validation: every rule gives one clear error naming file and key."""

from __future__ import annotations

import re

import numpy as np
import pytest

from nvbm.messages.errors import RigError
from nvbm.messages.rig import load_calib_txt, load_rig

DESIGN_RIG = """\
[camera]
width = 640
height = 480
fx = 772.5
fy = 772.5
cx = 320.0
cy = 240.0
distortion = [0.0, 0.0, 0.0, 0.0, 0.0]   # OpenCV k1 k2 p1 p2 k3

[camera_imu]
R_CB = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
t_CB = [0.0, 0.0, 0.0]
time_offset_s = 0.0032

[imu]
rate_hz = 200.0
gyro_noise_density = 1.2e-4     # rad/s/sqrt(Hz)
accel_noise_density = 5.9e-4    # m/s^2/sqrt(Hz)
gyro_random_walk = 1.0e-5
accel_random_walk = 1.0e-4
gravity = 9.81                  # 3.71 on Mars

[[landmark]]
id = 1
frequency_hz = 200.0
position = [0.0, 0.0, 0.5]      # metres, in L

[[landmark]]
id = 2
frequency_hz = 250.0
position = [0.0, 1.0, 1.0]
"""


def write(tmp_path, text, name="rig.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_design_example_loads(tmp_path):
    rig = load_rig(write(tmp_path, DESIGN_RIG))
    assert rig.camera.width == 640 and rig.camera.fx == 772.5
    assert rig.camera.hfov_deg == pytest.approx(45.0, abs=0.01)
    np.testing.assert_array_equal(rig.camera_imu.R_CB, [[0, -1, 0], [0, 0, -1], [1, 0, 0]])
    assert rig.camera_imu.time_offset_s == 0.0032
    assert rig.imu.gravity == 9.81
    np.testing.assert_array_equal(rig.landmark_ids, [1, 2])
    np.testing.assert_array_equal(rig.frequencies_hz, [200.0, 250.0])
    np.testing.assert_array_equal(rig.landmark_positions[1], [0.0, 1.0, 1.0])
    # body_P_sensor is the inverse of T_CB
    np.testing.assert_allclose(rig.camera_imu.T_BC @ rig.camera_imu.T_CB, np.eye(4), atol=1e-12)


def test_round_trip_through_toml(tmp_path, paper_rig):
    p = tmp_path / "rig.toml"
    paper_rig.save(p)
    back = load_rig(p)
    assert back.camera == paper_rig.camera
    np.testing.assert_array_equal(back.camera_imu.R_CB, paper_rig.camera_imu.R_CB)
    np.testing.assert_array_equal(back.landmark_positions, paper_rig.landmark_positions)
    np.testing.assert_array_equal(back.frequencies_hz, paper_rig.frequencies_hz)
    assert back.imu == paper_rig.imu


@pytest.mark.parametrize(
    "old, new, key, line, message",
    [
        ("fx = 772.5", "fx = 772.5\nfocal = 3", "camera.focal", 5, "unknown key"),
        ("gravity = 9.81", "gravty = 9.81", "imu.gravty", 21, "unknown key"),
        ("fy = 772.5\n", "", "camera.fy", 1, "missing required key"),
        ("rate_hz = 200.0", "rate_hz = -200.0", "imu.rate_hz", 16, "> 0"),
        ("fx = 772.5", "fx = nan", "camera.fx", 4, "finite"),
        ("fx = 772.5", 'fx = "wide"', "camera.fx", 4, "expected a number"),
        ("R_CB = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]", "R_CB = [[0, -1, 0], [0, 0, -1], [1, 0, 0.5]]", "camera_imu.R_CB", 11, "orthonormal"),
        ("R_CB = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]", "R_CB = [[0, 1, 0], [0, 0, -1], [1, 0, 0]]", "camera_imu.R_CB", 11, "det"),
        ("R_CB = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]", "R_CB = [[0, -1], [0, 0]]", "camera_imu.R_CB", 11, "shape"),
        ("t_CB = [0.0, 0.0, 0.0]", "t_CB = [0.0, 0.0]", "camera_imu.t_CB", 12, "shape"),
        ("time_offset_s = 0.0032", "time_offset_s = 3.2", "camera_imu.time_offset_s", 13, "seconds"),
        ("id = 2", "id = 1", "landmark[1].id", 29, "duplicate landmark id 1"),
        ("frequency_hz = 250.0", "frequency_hz = 200.0", "landmark[1].frequency_hz", 30, "duplicate frequency"),
        ("frequency_hz = 250.0", "frequency_hz = 150.0", "landmark[1].frequency_hz", 30, "under 2 x f_d"),
        ("position = [0.0, 1.0, 1.0]", "position = [0.0, 1.0]", "landmark[1].position", 31, "shape"),
        ("cx = 320.0", "cx = 900.0", "camera.cx", 6, "outside"),
        ("width = 640", "width = 640.5", "camera.width", 2, "integer"),
    ],
)
def test_validation_errors_name_file_line_and_key(tmp_path, old, new, key, line, message):
    """tomllib gives no lines: the key's line (the table's, for a missing key) is found in the text."""
    assert old in DESIGN_RIG
    p = write(tmp_path, DESIGN_RIG.replace(old, new, 1))
    with pytest.raises(RigError) as exc:
        load_rig(p)
    text = str(exc.value)
    assert text.startswith(f"{p}:{line} [{key}]: "), text
    assert message in text


def test_missing_table_and_unknown_table(tmp_path):
    p = write(tmp_path, DESIGN_RIG.split("[imu]")[0])
    with pytest.raises(RigError, match=re.escape("[imu]") + ".*missing required table"):
        load_rig(p)
    p = write(tmp_path, DESIGN_RIG + "\n[lens]\nf = 1\n")
    with pytest.raises(RigError, match=re.escape("[lens]") + ".*unknown table"):
        load_rig(p)


def test_not_toml_and_missing_file(tmp_path):
    with pytest.raises(RigError, match="not valid TOML"):
        load_rig(write(tmp_path, "[camera\nwidth=1"))
    with pytest.raises(RigError, match="cannot read rig"):
        load_rig(tmp_path / "nope.toml")


def test_calib_txt_fallback_when_rig_has_no_camera(tmp_path, shared_data):
    no_cam = DESIGN_RIG.split("[camera_imu]")[1]
    p = write(tmp_path, "[camera_imu]" + no_cam)
    with pytest.raises(RigError, match=re.escape("[camera]") + ".*no calib.txt"):
        load_rig(p)
    (tmp_path / "calib.txt").write_text((shared_data / "ecd-shapes-rotation" / "calib.txt").read_text())
    rig = load_rig(p)
    assert (rig.camera.width, rig.camera.height) == (240, 180)  # DAVIS240C, inferred from the principal point
    assert rig.camera.fx == pytest.approx(199.092366542)
    assert rig.camera.distortion[0] == pytest.approx(-0.368436311798)


def test_calib_txt_errors(tmp_path):
    p = write(tmp_path, "199 198 132\n", "calib.txt")
    with pytest.raises(RigError, match=r"calib.txt:1: expected 4, 8 or 9"):
        load_calib_txt(p)
    p = write(tmp_path, "199 198 x 110\n", "calib.txt")
    with pytest.raises(RigError, match=r"calib.txt:1: expected numbers"):
        load_calib_txt(p)
    cam = load_calib_txt(write(tmp_path, "500 500 320 240\n", "calib.txt"), 640, 480)
    assert cam.distortion == (0.0,) * 5 and cam.width == 640


def test_missing_key_of_a_landmark_names_its_table_line(tmp_path):
    p = write(tmp_path, DESIGN_RIG.replace("position = [0.0, 1.0, 1.0]\n", ""))
    with pytest.raises(RigError, match=rf"^{re.escape(str(p))}:28 \[landmark\[1\]\.position\]: missing required key"):
        load_rig(p)


def test_a_matrix_over_several_lines_keeps_the_lines_after_it(tmp_path):
    text = DESIGN_RIG.replace("R_CB = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]",
                              "R_CB = [\n  [0, -1, 0],  # x\n  [0, 0, -1],\n  [1, 0, 0],\n]")
    p = write(tmp_path, text.replace("t_CB = [0.0, 0.0, 0.0]", "t_CB = [0.0, 0.0]"))
    with pytest.raises(RigError, match=rf"^{re.escape(str(p))}:16 \[camera_imu\.t_CB\]: expected numbers of shape"):
        load_rig(p)


def test_toml_syntax_error_gives_file_and_line(tmp_path):
    p = write(tmp_path, DESIGN_RIG.replace("cy = 240.0", "cy = = 240.0"))
    with pytest.raises(RigError, match=rf"^{re.escape(str(p))}:7: not valid TOML: .*\(column \d+\)$"):
        load_rig(p)


def test_utf8_bom_is_accepted(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_bytes(b"\xef\xbb\xbf" + DESIGN_RIG.encode())
    assert load_rig(p).camera.width == 640
    (tmp_path / "calib.txt").write_bytes(b"\xef\xbb\xbf500 500 320 240\n")
    assert load_calib_txt(tmp_path / "calib.txt", 640, 480).fx == 500.0


@pytest.mark.parametrize(
    "data, line",
    [
        (b"\xff\xfe\x00\x01binary\x00", 1),  # a binary file
        (DESIGN_RIG.replace("# 3.71 on Mars", "# 3.71 sur Mars, d\xe9j\xe0").encode("latin-1"), 21),  # Latin-1
    ],
)
def test_binary_or_latin1_rig_is_a_rig_error_with_its_line(tmp_path, data, line):
    p = tmp_path / "rig.toml"
    p.write_bytes(data)
    with pytest.raises(RigError, match=rf"^{re.escape(str(p))}:{line}: byte 0x[0-9a-f]{{2}} is not UTF-8 text"):
        load_rig(p)
    (tmp_path / "calib.txt").write_bytes(b"500 500 320 240 # \xe9\n")
    with pytest.raises(RigError, match=r"calib\.txt:1: byte 0xe9 is not UTF-8"):
        load_calib_txt(tmp_path / "calib.txt", 640, 480)


@pytest.mark.parametrize("key, value", [("width", 100_000_000), ("height", 4097), ("width", 0)])
def test_sensor_size_is_bounded(tmp_path, key, value):
    """A sensor side over MAX_SENSOR_PX was a ValueError from the transition detector (or, under
    65536 px, gigabytes of per-pixel state): a rig error naming the key and the bound."""
    p = write(tmp_path, DESIGN_RIG.replace(f"{key} = {640 if key == 'width' else 480}", f"{key} = {value}"))
    want = "expected an integer > 0" if value == 0 else r"expected a sensor size in 1\.\.4096 px"
    with pytest.raises(RigError, match=rf"^{re.escape(str(p))}:{2 if key == 'width' else 3} \[camera\.{key}\]: {want}"):
        load_rig(p)
    with pytest.raises(RigError, match="expected an integer in 1..4096 px"):
        load_calib_txt(write(tmp_path, "500 500 320 240\n", "calib.txt"), 8192, 480)
