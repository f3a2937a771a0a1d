"""``nvbm up --out``: the output-folder rule of the other commands (messages/outdir.py), applied before
anything is simulated, probed or started -- a non-empty folder is refused without ``--force``, and
``--force`` replaces only an earlier ``nvbm up`` folder (marker kind ``"up"``). No process is started."""

from __future__ import annotations

import json

import pytest

import nvbm.up
from nvbm.cli import main
from nvbm.messages.errors import NvbmError
from nvbm.messages.outdir import MARKER, nvbm_kind, prepare_dir


class Reached(NvbmError):
    """Raised where nvbm up would start its work: the test's stop sign."""


@pytest.fixture
def stop_at_work(monkeypatch):
    """Fail the test if a process is started or SCHED_RR probed before the folder checks; stop (one
    ``nvbm: error:`` line, exit 2) where the recording would be resolved, recording what ``--out``
    held at that moment."""
    seen: dict = {}

    def forbidden(*_a, **_k):
        raise AssertionError("nvbm up started a process")

    def reached(spec, out, **_k):
        seen["out"] = sorted(p.name for p in out.iterdir())
        seen["kind"] = nvbm_kind(out)
        raise Reached("reached the recording")

    monkeypatch.setattr(nvbm.up, "realtime_permitted", lambda _p: False)
    monkeypatch.setattr(nvbm.up, "resolve_recording", reached)
    monkeypatch.setattr(nvbm.up.subprocess, "Popen", forbidden)
    return seen


def _an_earlier_up(out):
    """What an earlier nvbm up leaves: its marker, logs, the station's folder and the comparison."""
    prepare_dir(out, kind="up")
    (out / "logs").mkdir()
    (out / "logs" / "station.log").write_text("old\n")
    (out / "live").mkdir()
    (out / "live" / "report.json").write_text("{}")
    (out / "comparison.md").write_text("old table\n")


def _error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("nvbm: error: "), err
    return err[0]


def _files(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_used_folder_is_refused_without_force_and_kept(tmp_path, capsys, stop_at_work):
    out = tmp_path / "up"
    _an_earlier_up(out)
    before = _files(out)
    assert main(["up", "tiny", "--out", str(out)]) == 2
    err = _error(capsys)
    assert str(out) in err and "not empty" in err and "earlier nvbm up" in err and "--force" in err, err
    assert _files(out) == before and not stop_at_work  # refused before the recording was resolved


def test_a_users_folder_is_refused_with_and_without_force(tmp_path, capsys, stop_at_work):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me\n")
    for extra in ([], ["--force"]):
        assert main(["up", "tiny", "--out", str(out), *extra]) == 2
        err = _error(capsys)
        assert str(out) in err and ("not an nvbm output" in err or "replaces only a folder nvbm wrote" in err), err
        assert (out / "notes.txt").read_text() == "keep me\n" and sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    assert not stop_at_work


def test_force_replaces_an_earlier_up_before_the_run(tmp_path, capsys, stop_at_work):
    out = tmp_path / "up"
    _an_earlier_up(out)
    assert main(["up", "tiny", "--out", str(out), "--force"]) == 2
    assert _error(capsys) == "nvbm: error: reached the recording"
    # by the time the run would start, the earlier output is gone and the folder is marked as up's
    assert stop_at_work == {"out": [MARKER], "kind": "up"}
    assert json.loads((out / MARKER).read_text())["kind"] == "up"


def test_a_new_folder_is_created_and_marked(tmp_path, capsys, stop_at_work):
    out = tmp_path / "a" / "new"
    assert main(["up", "tiny", "--out", str(out)]) == 2
    assert _error(capsys) == "nvbm: error: reached the recording"
    assert stop_at_work == {"out": [MARKER], "kind": "up"}


def test_force_never_clears_a_folder_holding_the_recording(tmp_path, capsys, stop_at_work):
    out = tmp_path / "up"
    _an_earlier_up(out)
    rec = out / "recording"
    rec.mkdir()
    (rec / "rig.toml").write_text("# the recording's rig\n")
    assert main(["up", str(rec), "--out", str(out), "--force"]) == 2
    err = _error(capsys)
    assert "holds the input" in err and str(rec) in err, err
    assert (rec / "rig.toml").is_file() and (out / "comparison.md").is_file() and not stop_at_work
