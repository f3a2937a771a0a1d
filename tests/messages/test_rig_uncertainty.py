"""The rig's ``[uncertainty]`` table and ``gravity_direction_L`` (DESIGN "Calibration"), and the
:class:`Calibration` value that carries an estimate of them."""

import dataclasses
import json
import math

import numpy as np
import pytest

from nvbm.messages.calibration import Calibration
from nvbm.messages.errors import NvbmError, RigError
from nvbm.messages.rig import Uncertainty, load_rig
from nvbm.sim.scenarios import get_scenario

UNC = """
[uncertainty]
focal_rel = 0.003
principal_px = 0.5
distortion = [0.01, 0.002, 0.0005, 0.0005, 0.0]
R_CB_deg = 0.15
t_CB_m = [0.003, 0.003, 0.005]
time_offset_s = 0.001
gravity_tilt_deg = 10.0
"""


def _write(tmp_path, text):
    p = tmp_path / "rig.toml"
    p.write_text(text)
    return p


def test_absent_table_is_todays_rig_bit_for_bit(tmp_path):
    rig = get_scenario("paper-square").rig
    text = rig.to_toml()
    assert "[uncertainty]" not in text and "gravity_direction_L" not in text
    loaded = load_rig(_write(tmp_path, text))
    assert not loaded.uncertainty.declared
    assert loaded.imu.level and loaded.imu.tilt_deg == 0.0
    assert loaded.imu.gravity_L.tolist() == [0.0, 0.0, -9.81]  # exactly, not g * a unit vector


def test_table_parses_scalars_and_vectors_and_round_trips(tmp_path):
    rig = get_scenario("paper-square").rig
    loaded = load_rig(_write(tmp_path, rig.to_toml() + UNC))
    u = loaded.uncertainty
    assert u.declared and u.focal_rel == 0.003 and u.principal_px == 0.5
    assert u.R_CB_deg.tolist() == [0.15] * 3  # a scalar is every axis
    assert u.t_CB_m.tolist() == [0.003, 0.003, 0.005]
    assert u.distortion == (0.01, 0.002, 0.0005, 0.0005, 0.0)
    again = load_rig(_write(tmp_path, loaded.to_toml()))
    assert again.uncertainty == u


def test_gravity_direction_is_normalised_and_gives_the_tilt(tmp_path):
    rig = get_scenario("paper-square").rig
    a = math.radians(8.0)
    text = rig.to_toml().replace("gravity = 9.81", f"gravity = 9.81\ngravity_direction_L = [{math.sin(a)}, 0.0, {-math.cos(a)}]")
    loaded = load_rig(_write(tmp_path, text))
    assert loaded.imu.tilt_deg == pytest.approx(8.0, abs=1e-9)
    assert np.linalg.norm(loaded.imu.gravity_L) == pytest.approx(9.81, rel=1e-12)
    assert load_rig(_write(tmp_path, loaded.to_toml())).imu.gravity_direction_L == loaded.imu.gravity_direction_L


@pytest.mark.parametrize(
    "extra, key",
    [
        ("[uncertainty]\nfocal = 0.1\n", "uncertainty.focal"),
        ("[uncertainty]\nfocal_rel = -0.1\n", "uncertainty.focal_rel"),
        ("[uncertainty]\nfocal_rel = 0.5\n", "uncertainty.focal_rel"),
        ("[uncertainty]\nt_CB_m = [0.1, 0.2]\n", "uncertainty.t_CB_m"),
        ("[uncertainty]\nR_CB_deg = [0.1, -0.2, 0.1]\n", "uncertainty.R_CB_deg"),
        ("[uncertainty]\ndistortion = [0.1, 0.2, 0.1, 0.0]\n", "uncertainty.distortion"),
        ("[uncertainty]\ntime_offset_s = 'x'\n", "uncertainty.time_offset_s"),
    ],
)
def test_bad_uncertainty_names_line_and_key(tmp_path, extra, key):
    rig = get_scenario("tiny").rig
    text = rig.to_toml() + extra
    with pytest.raises(RigError) as exc:
        load_rig(_write(tmp_path, text))
    line = text.count("\n", 0, text.index(extra)) + 2  # the key's line, after the table header
    assert f"rig.toml:{line} [{key}]" in str(exc.value)


@pytest.mark.parametrize("vec, what", [("[0.0, 0.0, -2.0]", "unit vector"), ("[0.0, 0.0, 1.0]", "60 deg")])
def test_bad_gravity_direction(tmp_path, vec, what):
    text = get_scenario("tiny").rig.to_toml().replace("gravity = 9.81", f"gravity = 9.81\ngravity_direction_L = {vec}")
    with pytest.raises(RigError, match=what) as exc:
        load_rig(_write(tmp_path, text))
    assert "[imu.gravity_direction_L]" in str(exc.value)


def test_calibration_from_rig_apply_is_identity_and_json_round_trips():
    rig = get_scenario("mars-far").rig
    rig = dataclasses.replace(rig, uncertainty=Uncertainty(focal_rel=0.003, R_CB_deg=0.1, gravity_tilt_deg=5.0))
    cal = Calibration.from_rig(rig)
    assert cal.apply(rig).to_toml() == rig.to_toml()
    back = Calibration.from_dict(json.loads(json.dumps(cal.to_dict())))
    assert back.apply(rig).to_toml() == rig.to_toml()
    assert back.sigma == rig.uncertainty


def test_calibration_apply_changes_values_by_landmark_id():
    rig = get_scenario("paper-square").rig
    cal = Calibration.from_rig(rig)
    pos = cal.landmark_positions.copy()
    pos[2] += [0.002, -0.001, 0.003]
    cam = dataclasses.replace(rig.camera, fx=rig.camera.fx * 1.003)
    new = dataclasses.replace(cal, version=3, camera=cam, landmark_positions=pos,
                              landmark_sigma_m=np.full((len(pos), 3), 4e-4)).apply(rig)
    assert new.camera.fx == pytest.approx(rig.camera.fx * 1.003)
    lid = int(cal.landmark_ids[2])
    assert np.allclose(new.landmark(lid).position - rig.landmark(lid).position, [0.002, -0.001, 0.003])
    assert new.landmark(lid).position_sigma_m == 4e-4


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda d: d.update(schema="nvbm.calibration/0"), "schema"),
        (lambda d: d.update(version=-1), "version"),
        (lambda d: d["camera"].update(fx=float("nan")), "camera.fx"),
        (lambda d: d.update(R_CB=[[2, 0, 0], [0, 1, 0], [0, 0, 1]]), "R_CB"),
        (lambda d: d.update(gravity_direction_L=[0, 0, -2]), "gravity_direction_L"),
        (lambda d: d["landmarks"].update(positions=[[0, 0, 0]]), "landmarks.positions"),
        (lambda d: d.update(sigma={"bogus": 1.0}), "sigma"),
        (lambda d: d.pop("t_CB"), "t_CB"),
    ],
)
def test_calibration_from_dict_rejects_with_the_field(mutate, field):
    d = Calibration.from_rig(get_scenario("tiny").rig).to_dict()
    mutate(d)
    with pytest.raises(NvbmError, match=rf"\[{field}\]"):
        Calibration.from_dict(d)
