"""Output folders through the command line: a source is never written over, a reused folder is
refused (``--force`` replaces only an earlier nvbm output), nothing partial is left under a final
name, an interrupted run says so, and each bad ``--out`` is one line ``nvbm: error: ...``, exit 2.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import pytest

from nvbm.cli import main
from nvbm.messages.outdir import MARKER
from nvbm.messages.recording import open_recording
from nvbm.runner import run_offline
from nvbm.sim.generate import run_sim

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """0.5 s of ``tiny`` as an ECD folder (events.txt) and as an events.npz folder."""
    root = tmp_path_factory.mktemp("outdir")
    txt = run_sim("tiny", root / "txt", seed=3, duration_s=0.5, fmt="txt", progress=False)
    npz = run_sim("tiny", root / "npz", seed=3, duration_s=0.5, fmt="npz", progress=False)
    return txt, npz


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def digest(folder: Path) -> dict[str, str]:
    """Name -> sha256 of every file below ``folder`` (what "unchanged" means here)."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("nvbm: error: "), err
    return err[0]


def no_partials(folder: Path) -> list[str]:
    return [p.name for p in folder.iterdir() if ".partial" in p.name]


# ----------------------------------------------------------------------------- item 1: convert onto its input


@pytest.mark.parametrize("spelling", ["same", "dotdot", "trailing-slash", "symlink", "inside", "holds"])
def test_convert_onto_its_own_input_is_refused_and_the_input_kept(recordings, tmp_path, monkeypatch, capsys, spelling):
    monkeypatch.chdir(tmp_path)
    rec = _copy(recordings[0], tmp_path / "c1")
    (tmp_path / "x").mkdir()
    before = digest(rec)
    out = {"same": "c1", "dotdot": "./x/../c1", "trailing-slash": "./x/../c1/", "inside": "c1/sub",
           "holds": "."}.get(spelling)
    if spelling == "symlink":
        os.symlink(rec, tmp_path / "link")
        out = "link"
    if spelling == "holds":  # the output folder would hold the input: ask from a folder inside it
        monkeypatch.chdir(tmp_path / "x")
        out, src = "..", "../c1"
    else:
        src = "c1"
    assert main(["-q", "convert", src, out, "--overwrite"]) == 2
    line = one_error_line(capsys)
    assert "input" in line and "--force" in line and "overwrite=" not in line
    assert digest(rec) == before
    assert not (rec / "sub").exists()


def test_convert_npz_folder_onto_itself_as_ecd_keeps_events_npz(recordings, tmp_path, capsys):
    rec = _copy(recordings[1], tmp_path / "c2")
    before = digest(rec)
    assert main(["-q", "convert", str(rec), str(tmp_path / "x" / ".." / "c2"), "--overwrite", "--format", "ecd"]) == 2
    one_error_line(capsys)
    assert digest(rec) == before and (rec / "events.npz").is_file()


def test_convert_refuses_a_used_folder_and_force_replaces_only_nvbm_output(recordings, tmp_path, capsys):
    src, out = recordings[1], tmp_path / "out"
    assert main(["-q", "convert", str(src), str(out)]) == 0
    assert json.loads((out / MARKER).read_text())["kind"] == "recording"
    assert main(["-q", "convert", str(src), str(out), "--format", "npz"]) == 2
    assert "--force" in one_error_line(capsys)
    assert (out / "events.txt").is_file() and not (out / "events.npz").exists()  # untouched
    assert main(["-q", "convert", str(src), str(out), "--format", "npz", "--force"]) == 0
    assert (out / "events.npz").is_file() and not (out / "events.txt").exists()  # no stale stream mixed in
    assert main(["-q", "convert", str(src), str(out), "--overwrite"]) == 0  # the alias
    assert (out / "events.txt").is_file() and not (out / "events.npz").exists()
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me\n")
    assert main(["-q", "convert", str(src), str(mine), "--force"]) == 2
    line = one_error_line(capsys)
    assert str(mine) in line and "nvbm wrote" in line
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
    assert no_partials(tmp_path) == []


def test_convert_h5_onto_a_directory_or_its_input_is_one_error(recordings, tmp_path, capsys):
    d = tmp_path / "d.h5"
    d.mkdir()
    (d / "keep").write_text("x")
    for extra in ([], ["--overwrite"]):
        assert main(["-q", "convert", str(recordings[0]), str(d), "--format", "h5", *extra]) == 2
        assert str(d) in one_error_line(capsys)
    assert (d / "keep").read_text() == "x"
    h5 = tmp_path / "r.h5"
    assert main(["-q", "convert", str(recordings[0]), str(h5), "--format", "h5"]) == 0
    before = h5.read_bytes()
    assert main(["-q", "convert", str(h5), str(h5), "--format", "h5", "--overwrite"]) == 2
    assert "input" in one_error_line(capsys)
    assert h5.read_bytes() == before
    assert no_partials(tmp_path) == []


# ----------------------------------------------------------------------------- item 4: reused folders


def test_run_into_a_used_folder_needs_force_and_leaves_no_stale_results(recordings, tmp_path, capsys):
    rec, out = str(recordings[0]), tmp_path / "o"
    assert main(["-q", "run", rec, "--out", str(out), "--estimators", "tdkf", "--no-plots"]) == 0
    assert (out / "tdkf.tum").is_file()
    assert json.loads((out / "report.json").read_text())["status"] == "complete"
    assert json.loads((out / MARKER).read_text())["kind"] == "run"
    assert main(["-q", "run", rec, "--out", str(out), "--estimators", "none", "--no-plots"]) == 2
    line = one_error_line(capsys)
    assert str(out) in line and "--force" in line
    assert (out / "tdkf.tum").is_file()  # refused: nothing touched
    assert main(["-q", "run", rec, "--out", str(out), "--estimators", "none", "--no-plots", "--force"]) == 0
    assert not (out / "tdkf.tum").exists()  # the earlier run's estimate is gone, not mixed in
    assert json.loads((out / "report.json").read_text())["estimators"] == []
    # a folder of an earlier release (no marker) is recognised by its files
    (out / MARKER).unlink()
    assert main(["-q", "run", rec, "--out", str(out), "--estimators", "none", "--no-plots", "--force"]) == 0
    # ... but an arbitrary folder never
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("x")
    assert main(["-q", "run", rec, "--out", str(mine), "--estimators", "none", "--force"]) == 2
    assert "nvbm wrote" in one_error_line(capsys)
    assert (mine / "thesis.tex").read_text() == "x"
    assert no_partials(tmp_path) == []


def test_run_out_must_not_be_or_hold_the_recording(recordings, tmp_path, capsys):
    rec = _copy(recordings[0], tmp_path / "rec")
    before = digest(rec)
    for out in (rec, tmp_path):
        assert main(["-q", "run", str(rec), "--out", str(out), "--estimators", "none", "--force"]) == 2
        assert "input" in one_error_line(capsys)
    assert digest(rec) == before


def test_run_and_station_out_on_a_file_or_below_one_is_one_error(recordings, tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    for out in (f, f / "sub"):  # below a regular file: unwritable for root too
        assert main(["-q", "run", str(recordings[0]), "--out", str(out), "--estimators", "none"]) == 2
        assert str(f) in one_error_line(capsys)
        assert main(["station", "--out", str(out), "--view", "none"]) == 2
        assert str(f) in one_error_line(capsys)
    assert f.read_text() == "x"


def test_interrupted_run_says_so_in_its_report(recordings, tmp_path, monkeypatch, capsys):
    calls = []

    def interrupt(done, total):
        calls.append(done)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_offline(open_recording(recordings[0]), tmp_path / "lib", estimators=("tdkf",), progress=interrupt,
                    batch_events=20_000)
    rep = json.loads((tmp_path / "lib" / "report.json").read_text())
    assert rep["status"] == "interrupted" and rep["events"] > 0
    assert not (tmp_path / "lib" / "report.md").exists()  # nothing that a complete run has and this one has not
    # through the command line: exit 130, into a folder with an earlier complete run (--force)
    import nvbm.cli as cli

    out = tmp_path / "cli"
    assert main(["-q", "run", str(recordings[0]), "--out", str(out), "--estimators", "tdkf", "--no-plots"]) == 0
    monkeypatch.setattr(cli, "_progress_bar", lambda desc, enabled=True: (interrupt, lambda: None))
    assert main(["run", str(recordings[0]), "--out", str(out), "--estimators", "tdkf", "--no-plots", "--force"]) == 130
    assert "interrupted" in capsys.readouterr().err
    rep = json.loads((out / "report.json").read_text())
    assert rep["status"] == "interrupted"
    assert no_partials(tmp_path) == []


def test_sim_into_a_used_folder_and_an_interrupted_sim(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["-q", "sim", "tiny", "--out", str(out), "--duration", "0.3"]) == 0
    assert json.loads((out / MARKER).read_text())["kind"] == "recording"
    before = digest(out)
    assert main(["-q", "sim", "tiny", "--out", str(out), "--duration", "0.3"]) == 2
    assert "--force" in one_error_line(capsys)

    def interrupt(frac):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sim("tiny", out, seed=9, duration_s=0.3, progress=interrupt, overwrite=True)
    assert digest(out) == before  # the earlier recording, whole; no half-written one in its place
    with pytest.raises(KeyboardInterrupt):
        run_sim("tiny", tmp_path / "new", seed=9, duration_s=0.3, progress=interrupt)
    assert not (tmp_path / "new").exists()
    assert no_partials(tmp_path) == []


def test_sim_too_short_is_one_error_and_leaves_nothing(tmp_path, capsys):
    out = tmp_path / "short"
    assert main(["-q", "sim", "tiny", "--out", str(out), "--duration", "0.001"]) == 2
    line = one_error_line(capsys)
    assert "duration" in line and "too short" in line
    assert list(tmp_path.iterdir()) == []
    assert main(["-q", "sim", "tiny", "--out", str(out), "--duration", "0.01"]) == 0  # the shortest allowed
    assert open_recording(out).imu().shape[0] >= 2


def test_demo_reruns_with_force_and_make_demo_passes_it(tmp_path, capsys):
    out = tmp_path / "demo"
    args = ["-q", "demo", "--out", str(out), "--duration", "0.6"]
    assert main(args) == 0
    assert json.loads((out / MARKER).read_text())["kind"] == "demo"
    assert json.loads((out / "run" / "report.json").read_text())["status"] == "complete"
    capsys.readouterr()
    assert main(args) == 2
    assert "--force" in one_error_line(capsys)
    (out / "run" / "stale.png").write_text("an earlier run's plot")
    assert main([*args, "--force"]) == 0
    assert not (out / "run" / "stale.png").exists()
    demo_line = [ln for ln in (REPO / "Makefile").read_text().splitlines() if "nvbm demo" in ln]
    assert demo_line and all("--force" in ln for ln in demo_line)
