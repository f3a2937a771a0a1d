"""``--calibration fixed|online`` on ``nvbm run``, ``nvbm backend`` and ``nvbm up``: the default (online
iff the rig declares ``[uncertainty]``), bad values before anything starts, the offline runner's
hand-over of newer versions and ``report.json``'s final calibration."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

import nvbm.messages.formats
import nvbm.messages.transport
import nvbm.nodes
import nvbm.up
from cli_checks import one_error_line
from nvbm.cli import main
from nvbm.flags import FlagError, calibration_mode, check_calibration
from nvbm.messages.calibration import Calibration
from nvbm.messages.formats import open_any
from nvbm.messages.profiling import no_profile
from nvbm.messages.rig import Uncertainty
from nvbm.runner import _Estimators, run_offline
from nvbm.sim.generate import run_sim
from nvbm.sim.scenarios import get_scenario

REC = "rec-that-is-never-read"


class Stop(Exception):
    """Raised by a patched step: the test saw what it wanted, nothing more runs."""


def declared(rig):
    return replace(rig, uncertainty=Uncertainty(focal_rel=0.003, principal_px=0.5))


def test_the_default_follows_the_rigs_uncertainty_table():
    rig = get_scenario("tiny").rig
    assert not rig.uncertainty.declared
    assert calibration_mode(None, rig) == "fixed"
    assert calibration_mode(None, declared(rig)) == "online"
    assert calibration_mode("fixed", declared(rig)) == "fixed"
    assert calibration_mode("online", rig) == "online"
    check_calibration(None)
    with pytest.raises(FlagError, match=r"--calibration 'auto': expected fixed or online"):
        check_calibration("auto")


@pytest.mark.parametrize("argv", [
    ["run", REC, "--out", "OUT", "--calibration", "Online"],
    ["backend", "--rig", "r.toml", "--calibration", "auto"],
    ["up", REC, "--out", "OUT", "--calibration", ""],
], ids=["run", "backend", "up"])
def test_a_bad_value_is_one_error_line_before_anything_starts(argv, tmp_path, capsys, nothing_may_start):
    argv = [str(tmp_path / "out") if a == "OUT" else a for a in argv]
    assert main(argv) == 2
    assert "expected fixed or online" in one_error_line(capsys, "--calibration ")
    assert not (tmp_path / "out").exists()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return Path(run_sim("tiny", tmp_path_factory.mktemp("rec") / "tiny", seed=1, duration_s=1.5, fmt="npz",
                        progress=False))


@pytest.fixture(scope="module")
def declared_rig(tiny, tmp_path_factory) -> Path:
    rig = open_any(tiny).rig
    p = tmp_path_factory.mktemp("rig") / "rig.toml"
    p.write_text(declared(rig).to_toml())
    return p


@pytest.mark.parametrize("with_table, flag, mode", [
    (False, None, "fixed"), (True, None, "online"), (True, "fixed", "fixed"), (False, "online", "online")])
def test_backend_gets_the_mode(with_table, flag, mode, tiny, declared_rig, monkeypatch):
    import nvbm.backend.node as bn

    seen = {}
    rig_path = declared_rig if with_table else tiny / "rig.toml"
    real = bn.BackendNodeOptions

    def options(**kw):
        seen.update(kw)
        return real(**kw)

    def no_session(*_a, **_k):
        raise Stop()

    monkeypatch.setattr(bn, "BackendNodeOptions", options)
    monkeypatch.setattr(nvbm.messages.transport, "open_session", no_session)
    with pytest.raises(Stop):
        nvbm.nodes.cmd_backend(rig=rig_path, calibration=flag)
    assert seen["calibration"] == mode


def test_up_passes_the_mode_to_the_back_end_and_the_smoother(tiny, declared_rig, tmp_path, monkeypatch):
    rec = tmp_path / "rec"
    rec.mkdir()
    for f in tiny.iterdir():
        (rec / f.name).symlink_to(f)
    (rec / "rig.toml").unlink()
    (rec / "rig.toml").write_text(declared_rig.read_text())
    started = []

    def popen(argv, **_k):
        started.append(argv)
        raise Stop()

    monkeypatch.setattr(nvbm.up, "resolve_recording", lambda *_a, **_k: rec)
    monkeypatch.setattr(nvbm.up, "_compile_front_end", lambda rig: None)
    monkeypatch.setattr(nvbm.up.subprocess, "Popen", popen)
    with pytest.raises(Stop):
        nvbm.up.cmd_up(str(rec), tmp_path / "out", realtime=0)
    argv = started[0]
    assert "backend" in argv and argv[argv.index("--calibration") + 1] == "online"


class DuckSmoother:
    """What the offline runner asks of a smoother for the calibration: ``calibration()`` only."""

    def __init__(self, cal: Calibration):
        self.cal = cal

    def calibration(self) -> Calibration:
        return self.cal


def test_the_runner_hands_newer_versions_to_the_tdkf_once_a_second_of_data(tiny):
    rig = open_any(tiny).rig

    class Timer:
        block = staticmethod(no_profile)

    est = _Estimators(rig, ("tdkf",), Timer(), calibration="online")
    cal = Calibration.from_rig(rig, version=2)
    cal = replace(cal, camera=replace(cal.camera, fx=cal.camera.fx * 1.01))
    est.smoother = DuckSmoother(cal)
    got = est.new_calibration(10.0)
    assert got is cal and est.tdkf.calibration_version == 2 and est.tdkf.pnp.K[0, 0] == cal.camera.fx
    est.smoother.cal = replace(cal, version=3)
    assert est.new_calibration(10.5) is None  # polled once a second of data
    assert est.new_calibration(11.0).version == 3
    assert est.new_calibration(12.0) is None  # no newer version
    rep = est.final_calibration()
    assert rep["mode"] == "online" and rep["source"] == "smoother" and rep["versions_used"] == [2, 3]
    fixed = _Estimators(rig, ("tdkf",), Timer(), calibration="fixed")
    fixed.smoother = DuckSmoother(cal)
    assert fixed.new_calibration(10.0) is None and fixed.tdkf.calibration_version == 0
    assert fixed.final_calibration()["source"] == "rig"


def test_report_json_holds_the_final_calibration_with_sigmas(tiny, declared_rig, tmp_path):
    res = run_offline(open_any(tiny, declared_rig), tmp_path / "run", estimators=("tdkf",))
    rep = json.loads((res.out_dir / "report.json").read_text())
    cal = rep["calibration"]
    assert cal["mode"] == "online"  # the rig declares [uncertainty]
    back = Calibration.from_dict(cal["final"])
    assert back.sigma.focal_rel == 0.003 and back.sigma.principal_px == 0.5
    assert back.camera == open_any(tiny, declared_rig).rig.camera
    res = run_offline(open_any(tiny), tmp_path / "run2", estimators=("tdkf",), calibration=None)
    rep = json.loads((res.out_dir / "report.json").read_text())
    assert rep["calibration"]["mode"] == "fixed" and rep["calibration"]["source"] == "rig"
    assert rep["calibration"]["final"]["sigma"] == {}
