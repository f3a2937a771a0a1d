"""``messages.outdir``: what counts as an nvbm output, the overlap check, staged folders and
atomic files (all on small hand-made folders)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from nvbm.messages.outdir import (MARKER, OutputError, StagedDir, atomic_write, check_disjoint, check_out_dir,
                                  nvbm_kind, partial_path, prepare_dir, write_marker)


def _files(folder: Path, *names: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for n in names:
        (folder / n).write_text(n)
    return folder


def test_what_counts_as_an_nvbm_output(tmp_path):
    marked = _files(tmp_path / "m", "anything.txt")
    write_marker(marked, "run")
    assert nvbm_kind(marked) == "run"
    assert json.loads((marked / MARKER).read_text())["version"]
    run = _files(tmp_path / "run", "report.json", "nvbm.csv", "tracks.csv", "tdkf.tum", "trajectory.png")
    assert nvbm_kind(run) == "run"
    sim = _files(tmp_path / "sim", "rig.toml", "events.npz", "imu.txt", "scenario.json", "truth_projections.npz")
    assert nvbm_kind(sim) == "recording"
    st = _files(tmp_path / "st", "report.json", "recording.mcap", "tdkf.tum")
    assert nvbm_kind(st) == "station"
    demo = tmp_path / "demo"
    _files(demo / "recording", "rig.toml", "events.txt", "scenario.json")
    _files(demo / "run", "report.json", "nvbm.csv")
    assert nvbm_kind(demo) == "demo"
    # not ours: a foreign file beside ours, a recording without the simulator's files, a broken marker
    assert nvbm_kind(_files(tmp_path / "run2", "report.json", "nvbm.csv", "notes.txt")) is None
    assert nvbm_kind(_files(tmp_path / "conv", "rig.toml", "events.txt", "imu.txt")) is None
    bad = _files(tmp_path / "bad", "x")
    (bad / MARKER).write_text("{not json")
    assert nvbm_kind(bad) is None
    assert nvbm_kind(tmp_path / "missing") is None


def test_check_out_dir_says_why(tmp_path):
    assert check_out_dir(tmp_path / "new") is None
    assert check_out_dir(_files(tmp_path / "empty")) is None
    f = tmp_path / "f"
    f.write_text("x")
    with pytest.raises(OutputError, match="is a file"):
        check_out_dir(f)
    run = _files(tmp_path / "run", "report.json", "nvbm.csv")
    with pytest.raises(OutputError, match="not empty .*earlier nvbm run: pass --force"):
        check_out_dir(run)
    assert check_out_dir(run, force=True) == "run"
    mine = _files(tmp_path / "mine", "a.txt")
    with pytest.raises(OutputError, match="not an nvbm output, so --force would not"):
        check_out_dir(mine)
    with pytest.raises(OutputError, match="--force replaces only a folder nvbm wrote"):
        check_out_dir(mine, force=True)


def test_check_out_dir_refuses_the_working_directory(tmp_path, monkeypatch):
    d = _files(tmp_path / "d" / "inner")
    write_marker(d.parent, "run")
    monkeypatch.chdir(d)
    for folder in (Path("."), Path("..")):
        with pytest.raises(OutputError, match="working directory"):
            check_out_dir(folder, force=True)


def test_check_disjoint_resolves_links_and_dots(tmp_path):
    rec = _files(tmp_path / "rec", "events.txt")
    os.symlink(rec, tmp_path / "link")
    os.link(rec / "events.txt", tmp_path / "hard.txt")
    (tmp_path / "x").mkdir()
    for out, why in ((tmp_path / "x" / ".." / "rec", "is the input"), (tmp_path / "link", "is the input"),
                     (tmp_path, "holds the input"), (rec / "sub", "lies inside the input"),
                     (tmp_path / "link" / "sub", "lies inside the input")):
        with pytest.raises(OutputError, match=why):
            check_disjoint([rec], [out])
    with pytest.raises(OutputError, match="is the input"):
        check_disjoint([rec / "events.txt"], [tmp_path / "hard.txt"])
    check_disjoint([rec, None], [tmp_path / "other", tmp_path / "recx"])  # a common prefix is not overlap


def test_staged_dir_replaces_whole_or_not_at_all(tmp_path):
    out = tmp_path / "o"
    with StagedDir(out, kind="run") as st:
        (st.path / "a.txt").write_text("1")
        assert not out.exists()
        st.commit()
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "a.txt"]
    assert (out.stat().st_mode & 0o777) == (0o777 & ~_umask())  # a folder like mkdir's, not mkdtemp's 0700
    with pytest.raises(RuntimeError):
        with StagedDir(out, kind="run", force=True) as st:
            (st.path / "b.txt").write_text("2")
            raise RuntimeError("half-way")
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "a.txt"]  # the earlier output, whole
    with StagedDir(out, kind="run", force=True) as st:
        (st.path / "b.txt").write_text("2")
        st.commit()
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "b.txt"]
    assert [p.name for p in tmp_path.iterdir()] == ["o"]  # no temporary folders left
    with pytest.raises(OutputError, match="not empty"):
        StagedDir(out, kind="run")
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(OutputError, match="cannot be created: .*file is a file"):
        StagedDir(f / "sub", kind="run")


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


def test_prepare_dir_clears_only_nvbm_output(tmp_path):
    d = prepare_dir(tmp_path / "demo", kind="demo")
    (d / "old.txt").write_text("x")
    prepare_dir(d, kind="demo", force=True)
    assert [p.name for p in d.iterdir()] == [MARKER]
    mine = _files(tmp_path / "mine", "a.txt")
    with pytest.raises(OutputError):
        prepare_dir(mine, kind="demo", force=True)
    assert (mine / "a.txt").is_file()


def test_atomic_write_keeps_the_old_file_on_failure(tmp_path):
    p = tmp_path / "r.json"
    p.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_write(p) as fh:
            fh.write("new, half")
            raise RuntimeError
    assert p.read_text() == "old"
    with atomic_write(p) as fh:
        fh.write("new")
    assert p.read_text() == "new" and [x.name for x in tmp_path.iterdir()] == ["r.json"]
    with pytest.raises(OutputError, match="is a folder"):
        with atomic_write(tmp_path):
            pass


def test_partial_path_moves_an_earlier_partial_aside(tmp_path):
    p = tmp_path / "recording.mcap"
    part = partial_path(p)
    assert part.name == "recording.mcap.partial"
    part.write_text("first")
    assert partial_path(p) == part and not part.exists()
    part.write_text("second")
    partial_path(p)
    assert (tmp_path / "recording.1.mcap.partial").read_text() == "first"
    assert (tmp_path / "recording.2.mcap.partial").read_text() == "second"


def test_staged_dir_removes_what_killed_writers_left(tmp_path):
    import subprocess
    import sys

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    left = tmp_path / f".o.partial-{int(dead.stdout)}-abcdef"
    _files(left, "events.txt")
    alive = _files(tmp_path / f".o.partial-{os.getpid()}-123456", "events.txt")  # this process's: kept
    other = _files(tmp_path / ".other.partial-1-abcdef", "x")  # another output's: kept
    with StagedDir(tmp_path / "o", kind="run") as st:
        st.commit()
    assert not left.exists() and alive.is_dir() and other.is_dir()
